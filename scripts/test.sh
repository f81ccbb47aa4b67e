#!/usr/bin/env bash
# Installs what is missing (idempotent) and runs the test suite without the tests marked slow.
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow` for the slow ones.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# the test tools are the project's "test" extra (the lock pins them; a venv made without it gets them here);
# Playwright drives the system's Chromium and never downloads a browser of its own
export PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1
if ! .venv/bin/python -c "import pytest, pytest_timeout, playwright" >/dev/null 2>&1; then
  .venv/bin/python -m pip install -q -e ".[test]" "torch==2.13.0"
fi
# the browser of tests/test_mlflow_ui.py: Debian's chromium, installed when missing (that test skips without it)
if [ -f /etc/debian_version ] && ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then
  SUDO=; [ "$(id -u)" != 0 ] && SUDO=sudo
  echo "[test] installing Debian's chromium for the MLflow UI test" >&2
  { $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null; } \
    || echo "[test] warning: chromium could not be installed; tests/test_mlflow_ui.py will skip" >&2
fi
# the "dask" extra, pinned by requirements-dask.lock, so the Dask fan-out test runs instead of skipping;
# reinstalled only when the lock changes
dask_stamp=.venv/.dnact-dask-installed
dask_hash=$(sha256sum requirements-dask.lock | cut -c1-16)
if [ "$(cat "$dask_stamp" 2>/dev/null)" != "$dask_hash" ]; then
  .venv/bin/python -m pip install -q -r requirements-dask.lock -c requirements.lock "torch==2.13.0"
  echo "$dask_hash" > "$dask_stamp"
fi
export OMP_WAIT_POLICY=PASSIVE DO_NOT_TRACK=true MLFLOW_DISABLE_TELEMETRY=true PREFECT_SERVER_ANALYTICS_ENABLED=false HF_HUB_OFFLINE=1
if [ "$#" -eq 0 ]; then set -- -m "not slow"; fi
exec .venv/bin/python -m pytest -q "$@"
