"""One writer per folder: a second writer stops at once naming the first, above and below it too; stale locks
are taken over; the lock is re-entrant in one process and gone when the writer ends."""
from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from dnact_rl.locks import LOCK_NAME, FolderBusyError, writer_lock

#: Holds the lock of argv[1] until its stdin closes (printing "held" once it has it).
HOLDER = ("import sys; from dnact_rl.locks import writer_lock\n"
          "with writer_lock(sys.argv[1], command='dnact collect --out ' + sys.argv[1]):\n"
          "    print('held', flush=True); sys.stdin.read()\n")


@contextmanager
def held_by_another_process(folder: Path):
    """A second process holding ``folder``'s writer lock for the duration of the block; yields its pid."""
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "held"
        yield p.pid
    finally:
        p.stdin.close()
        p.wait(timeout=30)


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_second_writer_stops_at_once_naming_the_first(tmp_path):
    folder = tmp_path / "store"
    with held_by_another_process(folder) as pid:
        t0 = time.perf_counter()
        with pytest.raises(FolderBusyError) as e:
            with writer_lock(folder):
                pass
        assert time.perf_counter() - t0 < 1.0
        msg = str(e.value)
        assert f"{folder} is being written by another process: pid {pid} on {socket.gethostname()}" in msg
        assert f"dnact collect --out {folder}" in msg and str(folder / LOCK_NAME) in msg
    with writer_lock(folder):  # released when its holder ended
        assert json.loads((folder / LOCK_NAME).read_text())["pid"] == os.getpid()
    assert not (folder / LOCK_NAME).exists()


def test_a_folder_inside_or_around_a_held_folder_is_busy_too(tmp_path):
    with held_by_another_process(tmp_path / "run") as pid:
        with pytest.raises(FolderBusyError, match=f"inside {tmp_path / 'run'}, which another process is writing: pid {pid}"):
            with writer_lock(tmp_path / "run" / "collect" / "store"):
                pass
        assert not (tmp_path / "run" / "collect").exists()  # a refused writer leaves no trace
        with pytest.raises(FolderBusyError, match=f"{tmp_path / 'run'}, inside {tmp_path}, is being written .* pid {pid}"):
            with writer_lock(tmp_path):
                pass
        with writer_lock(tmp_path / "other"):  # a sibling is free
            pass


def test_a_stale_lock_of_a_dead_or_reused_pid_is_taken_over_with_a_warning(tmp_path, caplog):
    host = socket.gethostname()
    for holder in ({"pid": _dead_pid(), "host": host, "command": "dnact train", "started": 0},
                   {"pid": os.getppid(), "host": host, "command": "dnact train", "started": 0, "start_ticks": 1}):
        folder = tmp_path / str(holder["pid"])
        folder.mkdir()
        (folder / LOCK_NAME).write_text(json.dumps(holder))
        with caplog.at_level("WARNING", logger="dnact_rl.locks"), writer_lock(folder):
            assert json.loads((folder / LOCK_NAME).read_text())["pid"] == os.getpid()
        assert f"taking over the stale lock {folder / LOCK_NAME}: pid {holder['pid']}" in caplog.text
        assert not (folder / LOCK_NAME).exists()


def test_the_lock_is_reentrant_in_one_process_and_released_on_an_error(tmp_path):
    with pytest.raises(RuntimeError, match="boom"):
        with writer_lock(tmp_path) as lock:
            with writer_lock(tmp_path):  # the main job, then its flow
                pass
            assert lock.is_file()  # the inner block did not remove the outer's lock
            raise RuntimeError("boom")
    assert not (tmp_path / LOCK_NAME).exists()


def test_a_read_only_folder_is_an_os_error_naming_the_folder(tmp_path, read_only):
    from dnact_rl.errors import one_line

    ro = tmp_path / "ro"
    ro.mkdir()
    read_only(ro)
    for folder in (ro, ro / "new" / "store"):  # the lock file, or the folder itself, cannot be created
        with pytest.raises(OSError) as e:
            with writer_lock(folder):
                pass
        assert e.value.errno == errno.EROFS and one_line(e.value).startswith(f"read-only file system writing {ro}")
    assert one_line(e.value) == (f"read-only file system writing {ro / 'new'} (errno 30); write to another folder (or "
                                 f"remount it writable) and rerun the same command")
