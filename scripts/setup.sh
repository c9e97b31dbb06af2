#!/usr/bin/env bash
# Set up SEA Lab on a fresh Debian machine: system packages, a virtualenv with the project
# and its dependencies from the package registries.  Idempotent and quick when done before.
#   bash scripts/setup.sh          # runtime
#   bash scripts/setup.sh --test   # + test dependencies and the browser for browser tests
set -euo pipefail
cd "$(dirname "$0")/.."

want_test=0
[ "${1:-}" = "--test" ] && want_test=1

# -- system packages (Debian) ------------------------------------------------------------
apt_pkgs=(rt-tests)                       # cyclictest, for `sealab bench loop`
command -v npm >/dev/null 2>&1 || apt_pkgs+=(nodejs npm)   # the web panel's packages (uPlot)
[ $want_test = 1 ] && apt_pkgs+=(chromium) # browser tests (Playwright drives Debian's chromium)
missing=()
for p in "${apt_pkgs[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1; then
    SUDO=""; [ "$(id -u)" != 0 ] && command -v sudo >/dev/null 2>&1 && SUDO=sudo
    echo "setup: installing system packages: ${missing[*]}"
    $SUDO apt-get update -qq || true
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null \
      || echo "setup: warning: could not install ${missing[*]} (the features that need them will say so)"
  else
    echo "setup: warning: no apt-get; please install: ${missing[*]}"
  fi
fi

# -- python ------------------------------------------------------------------------------
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.sealab-installed
extras=""; [ $want_test = 1 ] && extras="[test]"
# (again when pyproject.toml changed, or the tests' extras are wanted and not installed; an
# install with them serves the runtime too)
installed=$(cat "$stamp" 2>/dev/null || true)
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || { [ $want_test = 1 ] && [ "$installed" != "extras=[test]" ]; }; then
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".$extras"
  echo "extras=$extras" > "$stamp"
fi
# -- the web panel's packages (from the npm registry; no lock file is kept) ---------------
if [ -f web/package.json ]; then
  if [ ! -d web/node_modules ] || [ web/package.json -nt web/node_modules/.sealab-installed ]; then
    (cd web && npm install --no-package-lock --no-audit --no-fund --loglevel=error) \
      && touch web/node_modules/.sealab-installed \
      || echo "setup: warning: npm install failed; the panel's plots need uPlot"
  fi
fi
# -- the tests' peers: other implementations of our formats and protocols (npm) --------------
if [ $want_test = 1 ] && [ -f tests/node/package.json ]; then
  if [ ! -d tests/node/node_modules ] || [ tests/node/package.json -nt tests/node/node_modules/.sealab-installed ]; then
    (cd tests/node && npm install --no-package-lock --no-audit --no-fund --loglevel=error) \
      && touch tests/node/node_modules/.sealab-installed \
      || echo "setup: warning: npm install in tests/node failed; the tests that read our files with npm readers will fail"
  fi
fi
echo "setup: ready (.venv)"
