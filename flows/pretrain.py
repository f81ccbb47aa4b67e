"""Flow ``pretrain``: the 3D voxel encoder pre-trained by neural feature rendering."""
from __future__ import annotations

from prefect import flow

from dnact_rl.pipeline import run_stages
from flows._runner import default_workdir, resolve_config
from flows.stages import PrefectExecutor


@flow(name="pretrain")
def pretrain_flow(demos_dir: str, features_dir: str, config_json: str | None = None, preset: str = "tiny",
                  workdir: str | None = None) -> str:
    """Pretrain the 3D encoder on the stored demos and their cached 2D features."""
    cfg = resolve_config(config_json, preset)
    plan = run_stages(cfg, default_workdir(cfg, workdir), targets=("pretrain",),
                      given={"collect": demos_dir, "features": features_dir}, executor=PrefectExecutor())
    return str(plan.folders["pretrain"])
