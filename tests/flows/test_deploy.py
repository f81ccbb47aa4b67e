"""A deployment served on a local Prefect server runs with the parameters it was given."""
from __future__ import annotations

import subprocess
import sys

import pytest

from _prefect_server import prefect_server, stop
from dnact_rl.config import make_config

pytestmark = pytest.mark.slow


def test_served_deployment_runs_with_parameters(tmp_path):
    served = None
    with prefect_server(tmp_path / "prefect") as env:
        try:
            served = subprocess.Popen([sys.executable, "-m", "flows.deploy", "--workdir", str(tmp_path / "served")], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
            cfg = make_config("smoke", **{"demos.tasks": ("DNAct-LiftCylinder-v0",)})
            workdir = tmp_path / "run"
            code = f"""
import sys, time
from prefect.deployments import run_deployment
from prefect.exceptions import ObjectNotFound
for _ in range(90):
    try:
        run = run_deployment("collect_demos/collect-demos", parameters={{"config_json": sys.argv[1], "workdir": sys.argv[2]}},
                             timeout=600)
        break
    except ObjectNotFound:  # the served process has not registered the deployment yet
        time.sleep(2)
print(run.state.type.value)
"""
            out = subprocess.run([sys.executable, "-c", code, cfg.to_json(), str(workdir)], env=env, capture_output=True,
                                 text=True, timeout=900)
            assert out.stdout.strip().endswith("COMPLETED"), out.stdout + out.stderr
            from storage.demo_store import DemoStore

            stores = list((workdir / "collect").glob("*/store"))
            assert len(stores) == 1 and DemoStore(stores[0]).episode_ids("DNAct-LiftCylinder-v0")
        finally:
            stop(served)
