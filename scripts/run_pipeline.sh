#!/usr/bin/env bash
# Installs what is missing (idempotent) and runs the main job: the full pipeline on the tiny preset.
# Extra arguments go to flows.full_pipeline (e.g. --tasks, --workdir, --preset paper).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export OMP_WAIT_POLICY=PASSIVE DO_NOT_TRACK=true MLFLOW_DISABLE_TELEMETRY=true PREFECT_SERVER_ANALYTICS_ENABLED=false
exec .venv/bin/python -m flows.full_pipeline "$@"
