"""The one base class of every dnact-rl error, and how the command line prints one.

Every error the project raises on purpose derives from :class:`DNActError` and says what
was expected and what came, naming the file or the value (``ConfigError: train.batch_size
must be > 0, got -1``; ``DemoStoreError: episode file runs/x/episodes/a.safetensors is
truncated``). The ``dnact`` command line turns any of them into one line on stderr and exit
status 1 (:func:`one_line`); usage mistakes (a flag's value, a missing input folder) are
:class:`UsageError` and exit 2, like argparse's own.

A full disk, an exceeded quota, a read-only or unwritable folder (an ``OSError`` whose errno is in
:data:`DISK_ERRNOS`) is one line too, saying what happened, where, how much space the write needed
and how much is free when known, and what to do (:func:`disk_error_line`); the writes that meet it
are atomic, so what was stored before stays as it was.

The concrete classes live beside the code that raises them (``config.ConfigError``,
``storage.demo_store.DemoStoreError``, ...) and keep a builtin second base (``ValueError``,
``RuntimeError``, ``KeyError``) so that existing ``except`` clauses keep catching them.
"""
from __future__ import annotations

import errno
import os
import shutil


class DNActError(Exception):
    """Base of every project error; ``exit_code`` is the command line's exit status for it."""

    exit_code = 1


class UsageError(DNActError):
    """The command was called wrongly (a flag's value, an input folder that does not exist)."""

    exit_code = 2


class UnknownTaskError(DNActError, KeyError):
    """A task id that is neither in the suite nor a generalization variant; the message lists the ids."""

    def __str__(self) -> str:  # KeyError's str() is the repr of its argument
        return str(self.args[0]) if self.args else ""


#: errno → (what happened, what to do) of the disk faults reported by :func:`disk_error_line`.
DISK_ERRNOS: dict[int, tuple[str, str]] = {
    errno.ENOSPC: ("no space left on device", "free space and rerun the same command to resume"),
    errno.EDQUOT: ("disk quota exceeded", "free space (or raise the quota) and rerun the same command to resume"),
    errno.EROFS: ("read-only file system", "write to another folder (or remount it writable) and rerun the same command"),
    errno.EACCES: ("permission denied", "make it writable (or write to another folder) and rerun the same command"),
    errno.EPERM: ("operation not permitted", "make it writable (or write to another folder) and rerun the same command"),
}
_WRITE_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EROFS)


def is_disk_error(error: BaseException) -> bool:
    """True for an ``OSError`` whose errno is one of :data:`DISK_ERRNOS` (full, over quota, read-only, unwritable)."""
    return isinstance(error, OSError) and error.errno in DISK_ERRNOS


def _size(n: float) -> str:
    """``n`` bytes in decimal units: ``512 B``, ``12.3 MB``."""
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _free_bytes(path: str) -> int | None:
    """Free bytes on the file system holding ``path`` (its nearest existing folder), None when unknown."""
    folder = os.path.abspath(path)
    while folder and not os.path.isdir(folder):
        parent = os.path.dirname(folder)
        if parent == folder:
            return None
        folder = parent
    try:
        return shutil.disk_usage(folder).free
    except OSError:
        return None


def disk_error_line(error: BaseException) -> str | None:
    """One line for a disk fault (:func:`is_disk_error`), e.g. ``no space left on device writing
    runs/x/a.safetensors (errno 28; needs 12.0 MB, 0.3 MB free there); free space and rerun the same command to
    resume``; None for any other error. ``needs`` is the error's ``needed_bytes`` attribute, where the writer set it."""
    if not isinstance(error, OSError) or error.errno not in DISK_ERRNOS:
        return None
    what, todo = DISK_ERRNOS[error.errno]
    where = os.fsdecode(error.filename) if error.filename is not None else None
    text = what + (f" {'writing' if error.errno in _WRITE_ERRNOS else 'on'} {where}" if where else "")
    detail = [f"errno {error.errno}"]
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        needed = getattr(error, "needed_bytes", None)
        if needed:
            detail.append(f"needs {_size(needed)}")
        free = _free_bytes(where) if where else None
        if free is not None:
            detail.append(f"{_size(free)} free there")
    return f"{text} ({', '.join(detail)}); {todo}"


def one_line(error: BaseException) -> str:
    """The error's message on one line (lines joined by ``"; "``), or its class name when it has none;
    a disk fault is :func:`disk_error_line`'s line."""
    disk = disk_error_line(error)
    if disk is not None:
        return disk
    text = "; ".join(line.strip() for line in str(error).splitlines() if line.strip())
    return text or type(error).__name__
