"""Flow ``extract_features``: 2D foundation-model features of every stored keyframe view, cached."""
from __future__ import annotations

from prefect import flow, task

from dnact_rl import pipeline
from dnact_rl.config import DNActConfig
from dnact_rl.pipeline import cache_key_from_params
from flows._runner import call_stage, default_workdir, resolve_config


@task(name="extract-features", cache_key_fn=cache_key_from_params, persist_result=True, retries=1)
def features_stage_task(config_json: str, workdir: str, stage: str, key: str, demos_dir: str) -> str:
    return str(pipeline.run_stage("features", DNActConfig.from_json(config_json), workdir, demos_dir=demos_dir).folder)


def extract(cfg, workdir, demos_dir: str) -> str:
    return call_stage(features_stage_task, cfg, workdir, "features", demos_dir=demos_dir)


@flow(name="extract_features")
def extract_features_flow(demos_dir: str, config_json: str | None = None, preset: str = "tiny", workdir: str | None = None) -> str:
    """Extract and cache 2D features for the demos of ``demos_dir`` (a collect stage folder)."""
    cfg = resolve_config(config_json, preset)
    return extract(cfg, default_workdir(cfg, workdir), demos_dir)
