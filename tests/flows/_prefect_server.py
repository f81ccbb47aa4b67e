"""A throw-away local Prefect server for the deployment tests (temporary PREFECT_HOME, free port)."""
from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

#: the ``prefect`` CLI of this interpreter's environment
PREFECT = str(Path(sys.executable).with_name("prefect"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float) -> None:
    end = time.time() + timeout
    while time.time() < end:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            time.sleep(1)
    raise TimeoutError(f"{url} did not answer within {timeout} s")


def stop(*processes: subprocess.Popen | None) -> None:
    """Terminate, then kill after 30 s, every process that was started."""
    for p in processes:
        if p is not None:
            p.terminate()
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


@contextlib.contextmanager
def prefect_server(home: Path, **env: str) -> Iterator[dict[str, str]]:
    """Start ``prefect server start`` on a free port with PREFECT_HOME=``home``; yields the environment pointing at it."""
    port = free_port()
    full = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_API_URL": f"http://127.0.0.1:{port}/api",
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false", **env}
    server = subprocess.Popen([PREFECT, "server", "start", "--host", "127.0.0.1", "--port", str(port)], env=full,
                              stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        wait_http(f"http://127.0.0.1:{port}/api/health", 180)
        yield full
    finally:
        stop(server)
