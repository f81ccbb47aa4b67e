"""One writer per folder: the lock file a command holds on the folder it writes (:func:`writer_lock`).

A writing command (the main job on its run folder; ``dnact collect``, ``train``, ``evaluate`` … on their output
folder) holds ``<folder>/.dnact.lock`` while it runs. The file is created with ``O_CREAT | O_EXCL`` (one process
wins) and holds JSON naming the holder: ``pid``, ``host``, ``command``, ``started`` (Unix time), and on Linux the
process's start time (``start_ticks``, so a reused pid is not mistaken for the holder). A second writer stops at
once with :class:`FolderBusyError`, one line naming the other process, where another live process holds

* the folder itself,
* a folder above it (``dnact collect`` into the store of a running main job), or
* a folder below it (a main job on the run folder of a running ``dnact collect``).

A lock whose process is gone (same host, pid not running or reused) is stale: it is taken over with a warning.
A lock from another host cannot be checked and counts as held; the message says which file to remove once that
process is gone. The same process may take a lock it already holds (the main job, then its flow): only the
outermost :func:`writer_lock` creates and removes the file. Library functions do not lock; the commands do, so
the worker processes of a job write under their job's lock.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import secrets
import shlex
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from dnact_rl.errors import DNActError

log = logging.getLogger(__name__)

#: The lock file's name inside the folder it guards.
LOCK_NAME = ".dnact.lock"
#: Folders not searched for locks below the locked one (Prefect's and MLflow's trees hold no writer's lock).
_SKIP_DIRS = frozenset({".prefect", "mlruns", "mlartifacts", "__pycache__"})
#: A lock file that cannot be parsed counts as held while younger than this (its holder may be writing it).
_UNREADABLE_GRACE_S = 10.0


class FolderBusyError(DNActError, RuntimeError):
    """Another live process holds the lock of the folder (or of one above or below it); the message names it."""


def _start_ticks(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (``/proc/<pid>/stat`` field 22); None off Linux."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
    if fields and fields[0] in ("Z", "X"):  # a zombie has exited
        return -1
    try:
        return int(fields[19])
    except (IndexError, ValueError):
        return None


def process_alive(host: str | None, pid: int, start_ticks: int | None = None) -> bool:
    """Whether process ``pid`` of ``host`` still runs (True when it cannot be told: another host); with
    ``start_ticks`` (:func:`_start_ticks` when it was recorded) a reused pid counts as gone."""
    if host != socket.gethostname():
        return True
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: it exists
    ticks = _start_ticks(pid)
    if ticks == -1:
        return False
    return start_ticks is None or ticks is None or int(start_ticks) == ticks


def _alive(holder: dict[str, Any]) -> bool:
    """Whether the process recorded in a lock is still running (True when it cannot be told: another host)."""
    return process_alive(holder.get("host"), int(holder.get("pid", -1)), holder.get("start_ticks"))


def _read(lock: Path) -> dict[str, Any] | None:
    """The holder recorded in ``lock``; None when there is no such file; ``{}`` when it cannot be parsed."""
    try:
        text = lock.read_text()
    except FileNotFoundError:
        return None
    try:
        doc = json.loads(text)
        return doc if isinstance(doc, dict) else {}
    except json.JSONDecodeError:
        return {}


def _describe(holder: dict[str, Any], lock: Path | None = None) -> str:
    """``pid 123 on host (`dnact collect --out x`, since 2025-01-01 12:00:00; lock file x/.dnact.lock)``."""
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(holder.get("started", 0))))
    where = f"; lock file {lock}" if lock is not None else ""
    if holder.get("host") not in (socket.gethostname(), "?"):
        where += "; this host cannot tell whether it still runs: remove the lock file once it has stopped"
    return f"pid {holder.get('pid')} on {holder.get('host')} (`{holder.get('command', '?')}`, since {when}{where})"


def _mine(holder: dict[str, Any]) -> bool:
    return holder.get("host") == socket.gethostname() and int(holder.get("pid", -1)) == os.getpid()


def _held_by_other(lock: Path) -> dict[str, Any] | None:
    """The live holder of ``lock`` other than this process, else None (absent, stale or ours)."""
    holder = _read(lock)
    if holder is None:
        return None
    if not holder:  # unparseable: being written now, or left half-written long ago
        try:
            young = time.time() - lock.stat().st_mtime < _UNREADABLE_GRACE_S
        except FileNotFoundError:
            return None
        return {"pid": "?", "host": "?", "command": "unreadable lock file", "started": time.time()} if young else None
    if _mine(holder) or not _alive(holder):
        return None
    return holder


def _locks_below(folder: Path) -> Iterator[Path]:
    """Lock files in the folders below ``folder`` (not its own)."""
    for root, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if d not in _SKIP_DIRS]
        if LOCK_NAME in files and Path(root) != folder:
            yield Path(root) / LOCK_NAME


def _check_neighbours(folder: Path) -> None:
    """Raise :class:`FolderBusyError` when a live other process holds a folder above or below ``folder``."""
    for above in folder.parents:
        holder = _held_by_other(above / LOCK_NAME)
        if holder is not None:
            raise FolderBusyError(f"{folder} is inside {above}, which another process is writing: "
                                  f"{_describe(holder, above / LOCK_NAME)}; wait for it to finish (or stop it) and rerun")
    for lock in _locks_below(folder):
        holder = _held_by_other(lock)
        if holder is not None:
            raise FolderBusyError(f"{lock.parent}, inside {folder}, is being written by another process: "
                                  f"{_describe(holder, lock)}; wait for it to finish (or stop it) and rerun")


def _create(lock: Path, doc: dict[str, Any]) -> bool:
    """Create ``lock`` holding ``doc``; False when it exists already."""
    try:
        fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    try:
        os.write(fd, (json.dumps(doc) + "\n").encode())
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        lock.unlink(missing_ok=True)
        raise
    os.close(fd)
    return True


def current_command() -> str:
    """This process's command line, shortened for a lock file (``dnact collect --out …``)."""
    argv = list(sys.argv)
    if argv and Path(argv[0]).name in ("__main__.py", "dnact"):
        argv[0] = "dnact"
    text = shlex.join(argv) if argv else "python"
    return text if len(text) <= 300 else text[:297] + "..."


@contextlib.contextmanager
def writer_lock(folder: str | Path, command: str | None = None) -> Iterator[Path]:
    """Hold ``folder``'s lock (created with the folder) while the block runs; yields the lock file's path.

    Raises :class:`FolderBusyError` at once where another live process holds ``folder``, a folder above it or
    one below it; takes over a stale lock with a warning; re-entrant within one process. An ``OSError`` creating
    the folder or the lock (a read-only or full disk) names ``folder``.
    """
    folder = Path(folder).expanduser().resolve()
    lock = folder / LOCK_NAME
    _check_neighbours(folder)  # before creating anything: a refused writer leaves no trace
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        e.filename = str(folder) if e.filename is None else e.filename
        raise
    doc = {"pid": os.getpid(), "host": socket.gethostname(), "command": command or current_command(),
           "started": time.time(), "start_ticks": _start_ticks(os.getpid()), "token": secrets.token_hex(8)}
    for _ in range(3):
        try:
            created = _create(lock, doc)
        except OSError as e:
            e.filename = str(folder)
            raise
        if created:
            break
        holder = _read(lock)
        if holder is None:
            continue  # released meanwhile
        if holder and _mine(holder):
            yield lock  # re-entrant: the outer writer_lock of this process removes it
            return
        live = _held_by_other(lock)
        if live is not None:
            raise FolderBusyError(f"{folder} is being written by another process: {_describe(live, lock)}; "
                                  f"wait for it to finish (or stop it) and rerun")
        log.warning("taking over the stale lock %s: %s is not running any more", lock,
                    _describe(holder) if holder else "its unreadable holder")
        if _read(lock) == holder:  # still the stale one (not taken over by another process meanwhile)
            lock.unlink(missing_ok=True)
    else:
        raise FolderBusyError(f"could not take the lock {lock}: other processes keep taking it; rerun")
    try:
        yield lock
    finally:
        if _read(lock) == doc:
            lock.unlink(missing_ok=True)
