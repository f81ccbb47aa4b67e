"""Flow ``train``: the DNAct policy (or an ablation) on the keyframe replay buffer."""
from __future__ import annotations

from prefect import flow, task

from dnact_rl import pipeline
from dnact_rl.config import DNActConfig
from dnact_rl.evaluation.protocol import seed_config, train_seeds
from dnact_rl.pipeline import cache_key_from_params
from flows._runner import call_stage, default_workdir, resolve_config, stage_tracking, tracking_ids


@task(name="train-policy", cache_key_fn=cache_key_from_params, persist_result=True)
def train_stage_task(config_json: str, workdir: str, stage: str, key: str, demos_dir: str, pretrain_dir: str | None,
                     name: str = "dnact", tracking: dict | None = None) -> str:
    cfg = DNActConfig.from_json(config_json)
    logger = stage_tracking(tracking, f"train/seed{cfg.train.seed}", cfg)
    return str(pipeline.run_stage("train", cfg, workdir, name=name, tracking=logger, demos_dir=demos_dir,
                                  pretrain_dir=pretrain_dir).folder)


def train(cfg, workdir, demos_dir: str, pretrain_dir: str | None, name: str = "dnact",
          tracking: dict | None = None) -> dict[int, str]:
    """One policy per training seed (``evaluation.protocol.train_seeds``), side by side; returns seed → stage folder."""
    futures = {s: call_stage(train_stage_task, seed_config(cfg, s), workdir, "train", name=name, submit=True,
                             demos_dir=demos_dir, pretrain_dir=pretrain_dir, tracking=tracking_ids(tracking))
               for s in train_seeds(cfg)}
    return {s: f.result() for s, f in futures.items()}


@flow(name="train")
def train_flow(demos_dir: str, pretrain_dir: str | None = None, config_json: str | None = None, preset: str = "tiny",
               workdir: str | None = None, name: str = "dnact") -> dict[int, str]:
    """Train the policies (one per training seed) on the demos of ``demos_dir`` with the encoder of ``pretrain_dir``."""
    cfg = resolve_config(config_json, preset)
    return train(cfg, default_workdir(cfg, workdir), demos_dir, pretrain_dir, name=name)
