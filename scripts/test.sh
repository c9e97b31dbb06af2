#!/usr/bin/env bash
# Set up everything the tests need, then run the whole suite in a random order on two workers
# (the seed is printed; SEALAB_TEST_WORKERS=0 runs it in one process, where
# `-p randomly --randomly-seed=N` repeats an order exactly).  Extra arguments go to pytest.
#   bash scripts/test.sh                      # everything (≈ 6–9 min on a 2-core machine)
#   bash scripts/test.sh --coverage           # everything under coverage, subprocesses included,
#                                             # the coverage per package printed and held to its
#                                             # minimums (≈ 20 min, in one process: the 2 kHz
#                                             # loops run traced)
#   bash scripts/test.sh --fast               # the fast part for everyday work (≈ 1 min): no
#                                             # browser, real-time or slow test, three workers
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
# the suite starts a hundred Python processes (servers, loops, recorders, CLI commands): with
# bytecode caching off (PYTHONDONTWRITEBYTECODE, set on some machines) each one compiles the
# project again, and pytest rewrites every test module's asserts again on every run
unset PYTHONDONTWRITEBYTECODE
# two worker processes (pytest-xdist): a test mostly waits for a real 2 kHz loop, a server or
# a browser, so two run in the time of one and a half.  SEALAB_TEST_WORKERS=0 runs the tests
# in this process, one after another (the random order is then exactly repeatable by its seed)
# (a module marked xdist_group runs on one worker: its costly module fixture is made once;
# the workers are handed tests in the order tests/conftest.py gives, not the biggest group first)
workers=(-n "${SEALAB_TEST_WORKERS:-2}" --dist loadgroup --no-loadscope-reorder)
if [ "${1:-}" = "--fast" ]; then
  shift
  # three workers on two cores: these tests mostly wait for a loop or a server
  exec .venv/bin/python -m pytest -q -n "${SEALAB_TEST_WORKERS:-3}" -m "not browser and not rt and not slow" "$@"
fi
if [ "${1:-}" = "--coverage" ]; then
  shift
  rm -f .coverage .coverage.*
  minimums=()
  if [ $# -eq 0 ]; then  # a part of the suite covers less: the minimums hold for the whole
    minimums=(--cov-min control_core=90 --cov-min hardware=90 --cov-min server=88)
  fi
  # in one process: traced, the 2 kHz loops, drivers and recorders of two workers' tests at once
  # are too slow for the tests' deadlines on two cores (experiments and identifications failed)
  exec .venv/bin/python -m pytest -q --cov --cov-report= "${minimums[@]}" "$@"
fi
exec .venv/bin/python -m pytest -q "${workers[@]}" "$@"
