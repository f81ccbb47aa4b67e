#!/usr/bin/env bash
# Installs what is missing (idempotent) and runs the test suite without the tests marked slow.
# Extra arguments go to pytest, e.g. `bash scripts/test.sh -m slow` for the slow ones.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
# the test tools are the project's "test" extra (the lock pins them; a venv made without it gets them here)
if ! .venv/bin/python -c "import pytest, pytest_timeout" >/dev/null 2>&1; then
  .venv/bin/python -m pip install -q -e ".[test]" "torch==2.13.0"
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
