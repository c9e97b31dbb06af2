#!/usr/bin/env bash
# Set up SEA Lab and start it on the simulator.  Extra arguments go to `sealab serve`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if .venv/bin/sealab serve --help >/dev/null 2>&1; then
  exec .venv/bin/sealab serve "$@"
fi
# Until the dashboard lands: run a paper experiment and draw its figure.
mkdir -p recordings
exec .venv/bin/sealab sim fig4b --plot recordings/fig4b.png "$@"
