"""Flow ``pretrain``: the 3D voxel encoder pre-trained by neural feature rendering."""
from __future__ import annotations

from prefect import flow, task

from dnact_rl import pipeline
from dnact_rl.config import DNActConfig
from dnact_rl.pipeline import cache_key_from_params
from flows._runner import call_stage, default_workdir, resolve_config, stage_tracking, tracking_ids


@task(name="pretrain-encoder", cache_key_fn=cache_key_from_params, persist_result=True)
def pretrain_stage_task(config_json: str, workdir: str, stage: str, key: str, demos_dir: str, features_dir: str,
                        tracking: dict | None = None) -> str:
    cfg = DNActConfig.from_json(config_json)
    return str(pipeline.run_stage("pretrain", cfg, workdir, tracking=stage_tracking(tracking, "pretrain", cfg),
                                  after=pipeline.log_pretrain_pictures, demos_dir=demos_dir, features_dir=features_dir).folder)


def pretrain(cfg, workdir, demos_dir: str, features_dir: str, tracking: dict | None = None) -> str:
    return call_stage(pretrain_stage_task, cfg, workdir, "pretrain", demos_dir=demos_dir, features_dir=features_dir,
                      tracking=tracking_ids(tracking))


@flow(name="pretrain")
def pretrain_flow(demos_dir: str, features_dir: str, config_json: str | None = None, preset: str = "tiny",
                  workdir: str | None = None) -> str:
    """Pretrain the 3D encoder on the stored demos and their cached 2D features."""
    cfg = resolve_config(config_json, preset)
    return pretrain(cfg, default_workdir(cfg, workdir), demos_dir, features_dir)
