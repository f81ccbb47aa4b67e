"""Which failures Prefect retries (a crash: yes; a project error or a disk fault: no) and which run log records
lose their traceback."""
from __future__ import annotations

import errno
import logging
import sys

import pytest

from dnact_rl.errors import UsageError
from dnact_rl.runtime import UnitWorkerDied
from flows._runner import _KnownFaultsOnOneLine, is_known_fault, retry_unless_known_fault


@pytest.mark.parametrize("error, retried", [
    (RuntimeError("A process in the process pool was terminated abruptly"), True),
    (ConnectionError("lost the Dask scheduler"), True),
    (OSError(errno.ENOSPC, "No space left on device", "/runs/x"), False),
    (PermissionError(errno.EACCES, "Permission denied", "/runs/x"), False),
    (UnitWorkerDied("unit T killed its worker"), False),
    (UsageError("bad flag"), False),
])
def test_a_unit_task_is_retried_unless_a_retry_fails_the_same_way(error, retried):
    from prefect.states import Failed

    assert retry_unless_known_fault(None, None, Failed(data=error)) is retried
    assert is_known_fault(error) is not retried


def test_run_log_records_of_known_faults_keep_their_line_and_lose_their_traceback():
    def record(error: BaseException) -> logging.LogRecord:
        try:
            raise error
        except BaseException:
            return logging.LogRecord("prefect.task_runs", logging.ERROR, __file__, 1, f"Task run failed: {error!r}",
                                     None, sys.exc_info())

    disk, crash = record(OSError(errno.ENOSPC, "No space left on device")), record(KeyError("x"))
    assert _KnownFaultsOnOneLine().filter(disk) and _KnownFaultsOnOneLine().filter(crash)
    assert disk.exc_info is None and "No space left on device" in disk.getMessage()
    assert crash.exc_info is not None  # an unexpected error keeps its traceback
