"""Flow ``extract_features``: 2D foundation-model features of every stored keyframe view, cached."""
from __future__ import annotations

from prefect import flow

from dnact_rl.pipeline import run_stages
from flows._runner import default_workdir, resolve_config
from flows.stages import PrefectExecutor


@flow(name="extract_features")
def extract_features_flow(demos_dir: str, config_json: str | None = None, preset: str = "tiny", workdir: str | None = None) -> str:
    """Extract and cache 2D features for the demos pretraining reads: those of ``demos_dir`` (a collect stage
    folder) and, for pretraining-only tasks, their own store (collected when missing)."""
    cfg = resolve_config(config_json, preset)
    plan = run_stages(cfg, default_workdir(cfg, workdir), targets=("features",), given={"collect": demos_dir},
                      executor=PrefectExecutor())
    return str(plan.folders["features"])
