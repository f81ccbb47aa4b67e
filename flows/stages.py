"""The stage graph on Prefect: one task per stage call, the unit tasks, and the executor every flow gives the runner.

The flows call :func:`dnact_rl.pipeline.run_stages` (the runner ``dnact compare`` calls too) with a
:class:`PrefectExecutor`: the runner decides from the stage manifests which calls run, and each call that runs is
one :func:`stage_task` — no Prefect result cache (the manifest is the cache). A stage's work units (one task's
demos, one checkpoint × task evaluation) go through :func:`flows._runner.units_runner`: local processes on a
thread or process runner, the unit tasks here mapped over a Dask or Ray cluster.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE

from dnact_rl import pipeline
from dnact_rl.pipeline import StageCall
from flows._runner import attached_tracker, retry_unless_known_fault, units_runner


@task(name="collect-task-demos", retry_condition_fn=retry_unless_known_fault, retries=2, retry_delay_seconds=2)
def collect_task_demos(unit: dict) -> dict:
    """One task's demos (resumes what the store already has, so a retry continues, never duplicates)."""
    return pipeline.collect_unit(unit)


@task(name="evaluate-unit", retry_condition_fn=retry_unless_known_fault, retries=1, retry_delay_seconds=2)
def evaluate_unit(unit: dict) -> str:
    """One checkpoint × task × seed; returns the EvalResult JSON path."""
    return pipeline.evaluation_unit(unit)


#: the Prefect task of each stage's work unit (``Stage.unit``)
UNIT_TASKS = {pipeline.collect_unit: collect_task_demos, pipeline.evaluation_unit: evaluate_unit}


@task(name="stage", task_run_name="{run_name}", cache_policy=NO_CACHE)
def stage_task(run_name: str, call: dict, tracking: dict | None = None) -> str:
    """Run one stage call (``StageCall.to_dict()``) with :func:`dnact_rl.pipeline.run_stage`, its units through
    :func:`~flows._runner.units_runner`, a logged stage in a run nested in the pipeline's parent run; returns its folder."""
    c = StageCall.from_dict(call)
    st = pipeline.stage(c.stage)
    run_units = None
    if st.unit is not None:
        run_units = units_runner(UNIT_TASKS[st.unit], st.unit, st.workers(c.cfg), desc=f"{run_name} units")
    with attached_tracker(tracking) as tracker, pipeline.stage_tracking(tracker, c) as logger:
        return str(pipeline.run_stage(c, logger=logger, run_units=run_units, progress=True))


@dataclass
class PrefectExecutor:
    """The flows' executor: each call a :func:`stage_task`; a batch of several (the train stage's seeds) is submitted
    to the flow's task runner side by side, a single call runs in the flow's own thread (where its units see the
    flow's task runner). ``tracking``: the parent run's ids (:func:`flows._runner.tracking_ids`), or None."""

    tracking: dict[str, Any] | None = None

    def __call__(self, calls: Sequence[StageCall]) -> None:
        if len(calls) == 1:
            stage_task(calls[0].run_name, calls[0].to_dict(), self.tracking)
            return
        futures = [stage_task.submit(c.run_name, c.to_dict(), self.tracking) for c in calls]
        for f in futures:
            f.result()
