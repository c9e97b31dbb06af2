#!/usr/bin/env bash
# Set up SEA Lab and start the dashboard on the simulator (http://127.0.0.1:8000/).
# Extra arguments go to `sealab serve` (e.g. --port 8080, --backend can-emulated).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/sealab serve "$@"
