"""Test-wide process environment: offline hubs, passive OpenMP, telemetry off, one thread per op."""
from __future__ import annotations

import os

from dnact_rl.runtime import configure_process_env

# the project's process defaults (dnact_rl.runtime.DEFAULTS: passive OpenMP, telemetry off, the Vulkan ICD ...),
# and offline model hubs: a test never downloads
configure_process_env(offline=True)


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


#: What safetensors raises when the disk fills up during a write (measured on a full 64 KB tmpfs).
ENOSPC_MESSAGE = "Error while serializing: I/O error: No space left on device (os error 28)"


@pytest.fixture
def full_disk(monkeypatch):
    """``fill(after=0)``: from then on, every safetensors write after the first ``after`` writes half its file and
    fails as on a full disk (the ``SafetensorError`` of ENOSPC); ``fill.writes`` counts the attempts."""
    import safetensors.torch as st
    from safetensors import SafetensorError

    real = st.save_file

    def fill(after: int = 0):
        def save_file(tensors, filename, metadata=None):
            fill.writes += 1
            if fill.writes <= after:
                return real(tensors, filename, metadata=metadata)
            with open(filename, "wb") as f:
                f.write(b"\x00" * 100)
            raise SafetensorError(ENOSPC_MESSAGE)

        monkeypatch.setattr(st, "save_file", save_file)

    fill.writes = 0
    return fill


@pytest.fixture
def read_only(monkeypatch):
    """``read_only(folder)``: creating a file or folder at or below ``folder`` fails as on a read-only file system
    (EROFS), as it would for any user, root included (whom permission bits do not stop)."""
    import errno

    real_open, real_mkdir = os.open, os.mkdir
    folders: list[str] = []

    def inside(path) -> bool:
        return any(str(path) == f or str(path).startswith(f + os.sep) for f in folders)

    def open_(path, flags, *args, **kwargs):
        if flags & os.O_CREAT and inside(path):
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, flags, *args, **kwargs)

    def mkdir(path, *args, **kwargs):
        if inside(path) and os.path.isdir(os.path.dirname(os.path.abspath(path))):  # else: FileNotFoundError, as usual
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_mkdir(path, *args, **kwargs)

    monkeypatch.setattr(os, "open", open_)
    monkeypatch.setattr(os, "mkdir", mkdir)
    return lambda folder: folders.append(str(folder))
