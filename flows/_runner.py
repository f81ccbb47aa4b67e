"""Shared wiring for the flows: configs, task runners, MLflow runs, Prefect-mapped units, and faults.

Faults: simulator units run where a dead worker is replaced (:func:`units_runner`); a unit task is retried by
Prefect unless its error is one a retry cannot fix (:func:`retry_unless_known_fault`); and a project error or a
disk fault is logged by Prefect's run loggers without a traceback (:func:`one_line_known_faults`), since the
main job ends on its one line.
"""
from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path
from typing import Any, Iterator

from dnact_rl.config import DNActConfig, make_config
from dnact_rl.errors import DNActError, is_disk_error
from dnact_rl.runtime import default_workers

log = logging.getLogger(__name__)


#: the run folder of a preset when none is given (the main job, every stage flow)
DEFAULT_WORKDIR = "runs/{preset}"


def default_workdir(cfg: DNActConfig, workdir: str | Path | None = None) -> str:
    """``workdir``, or :data:`DEFAULT_WORKDIR` for the config's preset, as an absolute path."""
    return str(Path(workdir or DEFAULT_WORKDIR.format(preset=cfg.preset)).resolve())


def resolve_config(config_json: str | None, preset: str, overrides: dict[str, Any] | None = None) -> DNActConfig:
    """A config from JSON (what flows pass around) or from a preset plus dotted overrides."""
    cfg = DNActConfig.from_json(config_json) if config_json else make_config(preset)
    return cfg.replace(**overrides) if overrides else cfg


def mapped(task):
    """A ``run_units`` for :mod:`dnact_rl.pipeline` that maps a Prefect task over the units."""
    def run(units: list[dict[str, Any]]) -> list[Any]:
        if not units:
            return []
        return [f.result() for f in task.map(units)]
    return run


def units_runner(task, fn, workers: int, desc: str = "units"):
    """The ``run_units`` of a stage whose units are simulator work (collection, rollouts).

    On one machine — the flow's task runner is a thread or a process pool — ``fn`` (the module-level unit
    function ``task`` wraps) goes to ``workers`` local processes (:func:`dnact_rl.runtime.run_units_in_processes`):
    SAPIEN is not thread-safe, so threads would run units one at a time, and Prefect's process pool cannot replace
    a worker that died (a simulator segfault breaks the pool for every task after it), where these processes are
    replaced and the unit retried. On a cluster runner (Dask, Ray) ``task`` is mapped over the units: the
    cluster's scheduler reruns a task whose worker died and Prefect retries a failed one
    (:func:`retry_unless_known_fault`). The runner the flow run actually has decides, not ``DNACT_TASK_RUNNER``,
    so a flow given a Dask runner with ``with_options(task_runner=...)`` fans its units out on the cluster. Units
    are deterministic: the results do not depend on where they ran.
    """
    from prefect.context import FlowRunContext
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    from dnact_rl.runtime import run_units_in_processes

    runner = getattr(FlowRunContext.get(), "task_runner", None)
    if workers > 1 and (runner is None or isinstance(runner, (ThreadPoolTaskRunner, ProcessPoolTaskRunner))):
        return run_units_in_processes(fn, workers, progress=True, desc=desc)
    return mapped(task)


def is_known_fault(error: BaseException | None) -> bool:
    """A project error or a disk fault: what the command line reports in one line, and what a retry cannot fix."""
    return isinstance(error, DNActError) or (error is not None and is_disk_error(error))


def retry_unless_known_fault(task, task_run, state) -> bool:
    """Prefect ``retry_condition_fn`` of the unit tasks: retry a failed unit (a crash, a lost worker, a flaky
    resource) unless it failed on a project error or a disk fault, which fails again the same way."""
    try:
        error = state.result(raise_on_failure=False)
    except Exception:  # noqa: BLE001 - the result cannot be read: retry, as Prefect would without this check
        return True
    return not (isinstance(error, BaseException) and is_known_fault(error))


class _KnownFaultsOnOneLine(logging.Filter):
    """Drops the traceback from a run log record of a known fault (:func:`is_known_fault`); the message stays."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and is_known_fault(record.exc_info[1]):
            record.exc_info = None
            record.exc_text = None
        return True


def one_line_known_faults() -> None:
    """Log project errors and disk faults in Prefect's flow- and task-run logs without tracebacks (idempotent):
    the main job reports them on one line, and Prefect's own lines (which task failed, the final state) remain."""
    for name in ("prefect.flow_runs", "prefect.task_runs"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, _KnownFaultsOnOneLine) for f in logger.filters):
            logger.addFilter(_KnownFaultsOnOneLine())


def task_runner_for(kind: str | None = None, max_workers: int | None = None):
    """Prefect task runner for fan-out: ``threads`` (default) or ``processes`` on one machine;
    ``dask`` / ``ray`` across machines when ``prefect-dask`` / ``prefect-ray`` are installed.

    ``DNACT_TASK_RUNNER`` and ``DNACT_MAX_WORKERS`` choose them without code changes."""
    from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner

    kind = kind or os.environ.get("DNACT_TASK_RUNNER", "threads")
    workers = max_workers or int(os.environ.get("DNACT_MAX_WORKERS", "0")) or default_workers()
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "processes":
        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        from prefect.settings import PREFECT_API_URL
        from prefect_dask import DaskTaskRunner  # optional: pip install prefect-dask

        if not PREFECT_API_URL.value():
            log.warning("DNACT_TASK_RUNNER=dask without PREFECT_API_URL: every Dask worker starts a temporary Prefect "
                        "server of its own (measured: ~30 s each, and its task runs are lost); start `prefect server "
                        "start` and export PREFECT_API_URL where the flow and the Dask workers run")
        return DaskTaskRunner(address=os.environ.get("DNACT_DASK_ADDRESS"))
    if kind == "ray":
        from prefect_ray import RayTaskRunner  # optional: pip install prefect-ray

        return RayTaskRunner(address=os.environ.get("DNACT_RAY_ADDRESS"))
    raise ValueError(f"unknown task runner {kind!r}; expected threads, processes, dask or ray")


# ----------------------------------------------------------------------------- MLflow
def _tracker(tracking: dict[str, Any]):
    from dnact_rl.tracking import MLflowTracker

    return MLflowTracker(workdir=tracking["workdir"], tracking_uri=tracking["tracking_uri"], experiment=tracking["experiment"])


@contextlib.contextmanager
def parent_tracking(cfg: DNActConfig, workdir: str | Path, tracking_uri: str | None, run_name: str) -> Iterator[dict[str, Any]]:
    """Open the pipeline's parent MLflow run; yields the ids stage tasks need to nest under it."""
    tracker = _tracker({"workdir": str(workdir), "tracking_uri": tracking_uri or cfg.tracking.tracking_uri,
                        "experiment": cfg.tracking.experiment})
    with tracker.parent_run(run_name, tags={"dnact.preset": cfg.preset}) as run_id:
        tracker.log_config(cfg)
        yield {"workdir": str(workdir), "tracking_uri": tracker.tracking_uri, "experiment": cfg.tracking.experiment,
               "parent_run_id": run_id, "tracker": tracker}


@contextlib.contextmanager
def attached_tracker(tracking: dict[str, Any] | None) -> Iterator[Any]:
    """A tracker whose current run is the pipeline's parent run (opened by the flow, maybe in another process),
    for a stage task to nest its stage run under (``pipeline.stage_tracking``); None when untracked."""
    if not tracking:
        yield None
        return
    tracker = _tracker(tracking)
    with tracker.attach(tracking["parent_run_id"]):
        yield tracker


def tracking_ids(tracking: dict[str, Any] | None) -> dict[str, Any] | None:
    """What a task may receive: ids and URIs only, never the tracker object."""
    return None if tracking is None else {k: v for k, v in tracking.items() if k != "tracker"}
