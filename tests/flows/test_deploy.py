"""A deployment served on a local Prefect server runs with the parameters it was given."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dnact_rl.config import make_config

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_http(url: str, timeout: float) -> None:
    import urllib.request

    end = time.time() + timeout
    while time.time() < end:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(1)
    raise TimeoutError(f"{url} did not answer within {timeout} s")


def test_served_deployment_runs_with_parameters(tmp_path):
    port = _free_port()
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "prefect"), "PREFECT_API_URL": f"http://127.0.0.1:{port}/api",
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    prefect = str(Path(sys.executable).with_name("prefect"))
    server = subprocess.Popen([prefect, "server", "start", "--host", "127.0.0.1", "--port", str(port)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    served = None
    try:
        _wait_http(f"http://127.0.0.1:{port}/api/health", 180)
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
        for p in (served, server):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
