#!/usr/bin/env bash
# Set up everything the tests need, then run the whole suite in a random order (the seed is
# printed: `-p randomly --randomly-seed=N` repeats it) under coverage, subprocesses included,
# with the coverage per package printed and held to its minimums.  Extra arguments go to
# pytest (then the minimums are not checked: a part of the suite covers less).
#   bash scripts/test.sh                                  # everything (CI)
#   .venv/bin/python -m pytest -m "not browser and not rt and not slow"   # the fast part, no coverage
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
rm -f .coverage .coverage.*
minimums=()
if [ $# -eq 0 ]; then
  minimums=(--cov-min control_core=90 --cov-min hardware=90 --cov-min server=88)
fi
exec .venv/bin/python -m pytest -q --cov --cov-report= "${minimums[@]}" "$@"
