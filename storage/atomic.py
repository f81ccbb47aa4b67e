"""Atomic file writes: write to a temporary file in the same folder, fsync, then rename.

A reader never sees a half-written file: either the old content or the new one. A write that fails
(a full disk, a read-only folder) removes its temporary file and raises the ``OSError`` naming the
file it was writing (not the temporary one), so the command line can say where in one line
(:func:`dnact_rl.errors.disk_error_line`). :func:`save_safetensors` is how every store writes tensors:
safetensors reports a failed write as a ``SafetensorError`` whose message holds the OS error code; it
becomes that ``OSError``, with the bytes the write needed (``needed_bytes``).
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Iterator


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On an exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise name_target(e, path, None)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
        _fsync_dir(path.parent)
    except OSError as e:
        tmp_path.unlink(missing_ok=True)
        raise name_target(e, path, tmp_path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def name_target(error: OSError, path: str | Path, tmp: str | Path | None) -> OSError:
    """``error`` naming ``path`` where it names no file, or names the temporary file ``tmp`` (or one inside it)."""
    name = os.fsdecode(error.filename) if error.filename is not None else None
    if name is None or (tmp is not None and (name == str(tmp) or name.startswith(str(tmp) + os.sep))):
        error.filename = str(path)
    elif tmp is None and os.path.basename(name).startswith(f".{Path(path).name}."):
        error.filename = str(path)  # mkstemp's temporary name
    return error


_OS_ERROR_CODE = re.compile(r"os error (\d+)")


def save_safetensors(tensors: Mapping[str, Any], path: str | Path, metadata: Mapping[str, str] | None = None) -> None:
    """``safetensors.torch.save_file`` (looked up at each call), with a failed write raised as the ``OSError`` it was:
    errno, ``path``, and ``needed_bytes`` (the tensors' bytes)."""
    import safetensors.torch as st
    from safetensors import SafetensorError

    try:
        st.save_file(dict(tensors), str(path), metadata=dict(metadata) if metadata is not None else None)
    except SafetensorError as e:
        code = _OS_ERROR_CODE.search(str(e))
        if code is None:
            raise
        err = OSError(int(code.group(1)), os.strerror(int(code.group(1))), str(path))
        err.needed_bytes = sum(t.numel() * t.element_size() for t in tensors.values())  # type: ignore[attr-defined]
        raise err from e


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
