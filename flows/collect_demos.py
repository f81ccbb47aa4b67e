"""Flow ``collect_demos``: expert demonstrations into the demo store, fanned out over tasks."""
from __future__ import annotations

from prefect import flow, task

from dnact_rl import pipeline
from dnact_rl.config import DNActConfig
from dnact_rl.pipeline import cache_key_from_params
from dnact_rl.runtime import default_workers
from flows._runner import call_stage, default_workdir, resolve_config, retry_unless_known_fault, task_runner_for, units_runner


@task(name="collect-task-demos", retry_condition_fn=retry_unless_known_fault, retries=2, retry_delay_seconds=2)
def collect_task_demos(unit: dict) -> dict:
    """One task's demos (resumes what the store already has, so a retry continues, never duplicates)."""
    return pipeline.collect_unit(unit)


@task(name="collect-demos", cache_key_fn=cache_key_from_params, persist_result=True)
def collect_stage_task(config_json: str, workdir: str, stage: str, key: str) -> str:
    cfg = DNActConfig.from_json(config_json)
    run_units = units_runner(collect_task_demos, pipeline.collect_unit, default_workers(), desc="collect units")
    return str(pipeline.run_stage("collect", cfg, workdir, run_units=run_units).folder)


def collect(cfg, workdir) -> str:
    return call_stage(collect_stage_task, cfg, workdir, "collect")


@flow(name="collect_demos", task_runner=task_runner_for())
def collect_demos_flow(config_json: str | None = None, preset: str = "tiny", workdir: str | None = None) -> str:
    """Collect expert demos; returns the stage folder (its ``store/`` is the demo store)."""
    cfg = resolve_config(config_json, preset)
    return collect(cfg, default_workdir(cfg, workdir))
