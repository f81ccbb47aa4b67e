"""Test-wide process environment: offline hubs, passive OpenMP, telemetry off, one thread per op."""
from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("DO_NOT_TRACK", "true")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

import dnact_rl  # noqa: E402,F401  (sets the Vulkan ICD and the rest)


import pytest  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _render_system_alive():
    """One SAPIEN render system for the session: later envs skip recompiling lavapipe's pipelines."""
    from dnact_rl.runtime import keep_render_system_alive

    keep_render_system_alive()
    yield


@pytest.fixture
def one_thread():
    """Small nets train faster on one thread, and far faster on a CPU shared with other processes."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
