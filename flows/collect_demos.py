"""Flow ``collect_demos``: expert demonstrations into the demo stores, fanned out over tasks."""
from __future__ import annotations

from prefect import flow

from dnact_rl.pipeline import run_stages
from flows._runner import default_workdir, resolve_config, task_runner_for
from flows.stages import PrefectExecutor


@flow(name="collect_demos", task_runner=task_runner_for())
def collect_demos_flow(config_json: str | None = None, preset: str = "tiny", workdir: str | None = None) -> str:
    """Collect the training tasks' expert demos (and the pretraining-only tasks', in their own store, when the
    config has any); returns the collect stage folder (its ``store/`` is the demo store)."""
    cfg = resolve_config(config_json, preset)
    plan = run_stages(cfg, default_workdir(cfg, workdir), targets=("collect", "pretrain_collect"), executor=PrefectExecutor())
    return str(plan.folders["collect"])
