"""The smoke pipeline, deployed to a process work pool with ``python -m flows.deploy --work-pool``, runs
through a Prefect worker to Completed (docs/deployments.md)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from _prefect_server import PREFECT, prefect_server, stop

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
TASK = "DNAct-LiftCylinder-v0"
POOL = "dnact-test"


def test_smoke_pipeline_runs_through_a_worker_of_a_process_work_pool(tmp_path):
    with prefect_server(tmp_path / "prefect", PREFECT_WORKER_QUERY_SECONDS="2") as env:
        _run_through_a_worker(tmp_path, env, PREFECT)


def _run_through_a_worker(tmp_path: Path, env: dict[str, str], prefect: str) -> None:
    def cli(*args: str, timeout: float = 120) -> str:
        out = subprocess.run([*args], env=env, cwd=ROOT, capture_output=True, text=True, timeout=timeout)
        assert out.returncode == 0, f"{args}: {out.stdout[-3000:]}{out.stderr[-3000:]}"
        return out.stdout

    worker = None
    worker_log = tmp_path / "worker.log"
    try:
        cli(prefect, "work-pool", "create", POOL, "--type", "process")
        with open(worker_log, "w") as log:  # outside the repository: the flows are imported as modules of the project
            worker = subprocess.Popen([prefect, "worker", "start", "--pool", POOL, "--limit", "1"], env=env, cwd=tmp_path,
                                      stdout=log, stderr=subprocess.STDOUT)
        served = tmp_path / "served"
        assert "deployed 6 deployments" in cli(sys.executable, "-m", "flows.deploy", "--work-pool", POOL,
                                                "--workdir", str(served))
        workdir = tmp_path / "run"
        out = cli(prefect, "deployment", "run", "dnact_pipeline/dnact-pipeline", "-p", "preset=smoke",
                  "-p", f"tasks={json.dumps([TASK])}", "-p", f"workdir={workdir}", "--watch", "--watch-interval", "5",
                  "--watch-timeout", "780", timeout=800)
        assert "Completed" in out, out[-3000:] + worker_log.read_text()[-3000:]

        code = """
from prefect import get_client
with get_client(sync_client=True) as c:
    runs = c.read_flow_runs()
print([(r.name, r.state_type.value, r.work_pool_name) for r in runs if r.deployment_id])
"""
        runs = cli(sys.executable, "-c", code)
        assert "'COMPLETED', 'dnact-test'" in runs, runs
        results = list((workdir / "evaluate").glob("*/final/results.json"))
        assert len(results) == 1 and TASK in results[0].read_text(), results
    finally:
        stop(worker)
