"""Flow ``train``: the DNAct policy (or an ablation) on the keyframe replay buffer."""
from __future__ import annotations

from prefect import flow

from dnact_rl.pipeline import run_stages
from flows._runner import default_workdir, resolve_config
from flows.stages import PrefectExecutor


@flow(name="train")
def train_flow(demos_dir: str, pretrain_dir: str | None = None, config_json: str | None = None, preset: str = "tiny",
               workdir: str | None = None) -> dict[int, str]:
    """Train the policies (one per training seed, side by side) on the demos of ``demos_dir`` with the encoder of
    ``pretrain_dir`` (pretrained here when the config uses one and none is given); returns seed → stage folder."""
    cfg = resolve_config(config_json, preset)
    plan = run_stages(cfg, default_workdir(cfg, workdir), targets=("train",),
                      given={"collect": demos_dir, "pretrain": pretrain_dir}, executor=PrefectExecutor())
    return {s: str(p) for s, p in plan.folders["train"].items()}
