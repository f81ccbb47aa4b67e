"""DDP: 2 gloo processes under torchrun give the gradients of one process on the union batch."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dnact_rl.agent import DNActModel, make_network
from dnact_rl.objectives.dnact_loss import DNActLoss

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent

_COMMON = """
import sys
sys.path[:0] = [{tests!r}, {root!r}]
import torch
from dnact_rl import keys as K
from test_train import synthetic_dataset, smoke_cfg


def union_batch(cfg):
    data = synthetic_dataset(cfg, num_tasks=2, episodes_per_task=1, keyframes=2).exclude(K.POINT_MAP, K.POINT_MASK, K.RGB)
    g = torch.Generator().manual_seed(5)
    B, N = data.shape[0], cfg.pointnext.num_points * cfg.train.point_pool  # the stored point pool
    data[K.SEMANTIC_FEATURES] = torch.randn(B, N, cfg.encoder.out_channels, generator=g)
    data["diffusion_noise"] = torch.randn(B, cfg.demos.action_seq_len, 9, generator=g)
    data["diffusion_timestep"] = torch.randint(0, 100, (B,), generator=g)
    return data
"""

_GRAD_SCRIPT = _COMMON + """
from dnact_rl.agent import DNActModel, make_network
from dnact_rl.objectives.dnact_loss import DNActLoss
from dnact_rl.train import setup_distributed, wrap_ddp
import torch.distributed as dist

info = setup_distributed()
assert info.world_size == 2 and dist.get_backend() == "gloo"
cfg = smoke_cfg()
union = union_batch(cfg)
half = union.shape[0] // 2
torch.manual_seed(0)
model = DNActModel(cfg)
torch.manual_seed(100 + info.rank)  # different init on rank 1: DDP must broadcast rank 0's weights
if info.rank == 1:
    model = DNActModel(cfg)
loss = DNActLoss(make_network(cfg, model), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion)
ddp = wrap_ddp(loss, info)
out = ddp(union[info.rank * half:(info.rank + 1) * half])
sum(out.values()).backward()
if info.rank == {rank_out}:
    torch.save({{k: p.grad.clone() for k, p in model.named_parameters()}}, {out!r})
dist.destroy_process_group()
"""


def _torchrun(script: Path, nproc: int = 2, timeout: int = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", str(script)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=str(ROOT))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def _single_process_grads(cfg, union):
    torch.manual_seed(0)
    model = DNActModel(cfg)
    loss = DNActLoss(make_network(cfg, model), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion)
    sum(loss(union).values()).backward()
    return {k: p.grad for k, p in model.named_parameters()}


@pytest.mark.slow  # ~10 s on an idle 2-core machine, > 30 s measured under load (two torch processes + torchrun)
def test_two_process_ddp_gradients_match_single_process_on_the_union_batch(tmp_path):
    out = tmp_path / "grads.pt"
    script = tmp_path / "ddp_grads.py"
    script.write_text(_GRAD_SCRIPT.format(tests=str(TESTS), root=str(ROOT), out=str(out), rank_out=1))
    _torchrun(script)
    ddp_grads = torch.load(out)
    ns: dict = {}
    exec(_COMMON.format(tests=str(TESTS), root=str(ROOT)), ns)  # the same union batch as the workers
    cfg = ns["smoke_cfg"]()
    ref = _single_process_grads(cfg, ns["union_batch"](cfg))
    assert set(ddp_grads) == set(ref)
    for k in ref:  # float32 sums in another order: relative to each gradient's scale
        rel = float((ddp_grads[k] - ref[k]).abs().max() / (ref[k].abs().max() + 1e-12))
        assert rel < 1e-4, (k, rel)
        assert ref[k].abs().max() > 0, k


_TRAIN_SCRIPT = _COMMON + """
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from dnact_rl.train import train_policy
cfg = smoke_cfg(**{{"train.iterations": 4, "train.checkpoint_every": 2}})
torch.manual_seed(0)
res = train_policy(cfg, synthetic_dataset(cfg), {out!r}, encoder=VoxelUNet3D(cfg.encoder), progress=False)
print("RESULT", res.checkpoint.name)
"""


@pytest.mark.slow
def test_train_policy_under_torchrun_writes_rank0_checkpoints_with_every_ranks_rng(tmp_path):
    from storage.checkpoints import load_checkpoint

    script = tmp_path / "ddp_train.py"
    run = tmp_path / "run"
    script.write_text(_TRAIN_SCRIPT.format(tests=str(TESTS), root=str(ROOT), out=str(run)))
    res = _torchrun(script)
    assert res.stdout.count("RESULT step_000004") == 2
    state, meta = load_checkpoint(run / "checkpoints" / "step_000004")
    assert meta["world_size"] == 2 and len(state["rng"]) == 2
    # the two ranks drew different batches: their buffer generators differ
    assert not torch.equal(state["rng"][0]["buffer"], state["rng"][1]["buffer"])
