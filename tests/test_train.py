"""Policy training: overfitting, exact resume, SIGKILL safety, v_s cache, checkpoints, augmentation."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from dnact_rl import keys as K
from dnact_rl.agent import DNActModel, SemanticFeatures, make_network, semantic_features
from dnact_rl.config import make_config
from dnact_rl.actions import action_sequences
from dnact_rl.data.points import sample_points
from dnact_rl.rotation import bins_to_quaternion, quaternion_to_bins
from dnact_rl.geometry import quaternion_angle
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from dnact_rl.objectives.dnact_loss import DNActLoss
from dnact_rl.tracking import MemoryLogger
from dnact_rl.train import augment_batch, compute_semantic_features, load_policy, train_policy
from storage.checkpoints import load_checkpoint

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


def synthetic_dataset(cfg, num_tasks: int = 2, episodes_per_task: int = 2, keyframes: int = 3, seed: int = 0,
                      cameras: int = 2, image: int = 8) -> TensorDict:
    """Keyframe samples with every documented key, built with the demos part's point sampling and
    action-sequence functions; scenes are random points near the workspace centre, targets random poses."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(cfg.env.bounds)
    n, T = cfg.pointnext.num_points * cfg.train.point_pool, cfg.demos.action_seq_len  # the stored point pool
    rows = []
    for task in range(num_tasks):
        lang = torch.randn(cfg.features.language_embed_dim, generator=g)
        for ep in range(episodes_per_task):
            bins = torch.randint(18, 54, (keyframes, 3), generator=g)
            quat = bins_to_quaternion(bins, 72)
            trans = lo + (hi - lo) * (0.2 + 0.6 * torch.rand(keyframes, 3, generator=g))
            flags = torch.randint(0, 2, (keyframes, 2), generator=g).float()
            actions = torch.cat([trans, quat, flags], -1)
            seq = action_sequences(actions, T, cfg.env.bounds)
            for j in range(keyframes):
                # scene points in a 30 cm cube at the workspace centre: set-abstraction balls have neighbours
                pm = (lo + hi) / 2 + 0.3 * (torch.rand(cameras, image, image, 3, generator=g) - 0.5)
                mask = torch.rand(cameras, image, image, generator=g) > 0.1
                rgb = torch.randint(0, 256, (cameras, image, image, 3), generator=g, dtype=torch.uint8)
                pts, cols = sample_points(pm, mask, rgb, n, torch.Generator().manual_seed(seed * 1000 + task * 100 + ep * 10 + j))
                prop = torch.randn(18, generator=g)
                prop[3:7] = bins_to_quaternion(torch.randint(18, 54, (3,), generator=g), 72)
                rows.append(TensorDict({
                    K.POINT_MAP: pm, K.POINT_MASK: mask, K.RGB: rgb, K.POINTS: pts, K.POINT_RGB: cols,
                    K.PROPRIO: prop, K.LANG_EMB: lang, K.TASK_ID: torch.tensor(task), K.VARIATION: torch.tensor(0),
                    K.KEYFRAME_INDEX: torch.tensor(j), K.ACTION: actions[j], K.TARGET_TRANS: trans[j], K.TARGET_ROT: bins[j],
                    K.TARGET_OPEN: flags[j, 0].long(), K.TARGET_COLLISION: flags[j, 1].long(), K.ACTION_SEQ: seq[j],
                }, batch_size=[]))
    return torch.stack(rows)


def smoke_cfg(**over):
    base = {"train.buffer_storage": "memory", "train.log_every": 2}
    return make_config("smoke", **(base | over))


def _params(model_state: dict) -> dict:
    return {k: v for k, v in model_state.items()}




# ----------------------------------------------------------------------------- learning
def test_network_overfits_one_small_batch(one_thread):
    """BC loss (trans + rot + open + collision) falls ≥ 8× in 120 Adam steps on one batch of 4 (tiny preset sizes)."""
    cfg = make_config("tiny")
    data = synthetic_dataset(cfg, num_tasks=2, episodes_per_task=1, keyframes=2, cameras=1, image=24)
    torch.manual_seed(0)
    model = DNActModel(cfg)
    batch = data.exclude(K.POINT_MAP, K.POINT_MASK, K.RGB)
    batch[K.SEMANTIC_FEATURES] = torch.randn(*batch[K.POINTS].shape[:-1], cfg.encoder.out_channels)
    loss = DNActLoss(make_network(cfg, model), model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)

    def bc(out):
        return sum(out[k] for k in ("loss_trans", "loss_rot", "loss_open", "loss_collision"))

    first = None
    for _ in range(120):
        out = loss(batch)
        if first is None:
            first = float(bc(out).detach())
        opt.zero_grad()
        sum(out.values()).backward()
        opt.step()
    with torch.no_grad():
        last = float(bc(loss(batch)))
    assert last * 8 <= first, f"BC loss fell only from {first:.3f} to {last:.3f}"


# ----------------------------------------------------------------------------- resume
def test_training_n_then_resuming_n_equals_2n_straight(tmp_path, one_thread):
    data = synthetic_dataset(smoke_cfg())
    enc = VoxelUNet3D(smoke_cfg().encoder)
    n = 3
    # constant lr: a cosine schedule depends on train.iterations, so extending a run changes it
    # (an interrupted run resumed with the same config is exact either way: the SIGKILL test, cosine)
    cfg_n = smoke_cfg(**{"train.iterations": n, "train.checkpoint_every": 100, "train.lr_schedule": "constant"})
    cfg_2n = smoke_cfg(**{"train.iterations": 2 * n, "train.checkpoint_every": 100, "train.lr_schedule": "constant"})
    first = train_policy(cfg_n, data, tmp_path / "a", encoder=enc, progress=False)
    assert first.checkpoint.name == f"step_{n:06d}" and first.resumed_from is None
    resumed = train_policy(cfg_2n, data, tmp_path / "a", encoder=enc, progress=False)
    assert resumed.resumed_from == first.checkpoint
    straight = train_policy(cfg_2n, data, tmp_path / "b", encoder=enc, progress=False)
    a, _ = load_checkpoint(resumed.checkpoint)
    b, _ = load_checkpoint(straight.checkpoint)
    assert a["step"] == b["step"] == 2 * n
    for k in b["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6, rtol=0), k
    for k, v in b["optimizer"]["state"].items():
        assert torch.allclose(a["optimizer"]["state"][k]["exp_avg"], v["exp_avg"], atol=1e-7)
    assert resumed.metrics["loss"] == pytest.approx(straight.metrics["loss"], rel=1e-5)


def test_cosine_schedule_resumes_exactly_from_an_earlier_checkpoint(tmp_path, one_thread):
    import shutil

    cfg = smoke_cfg(**{"train.iterations": 6, "train.checkpoint_every": 3, "train.lr_schedule": "cosine"})
    data = synthetic_dataset(cfg)
    enc = VoxelUNet3D(cfg.encoder)
    straight = train_policy(cfg, data, tmp_path / "b", encoder=enc, progress=False)
    first = train_policy(cfg, data, tmp_path / "a", encoder=enc, progress=False)
    shutil.rmtree(first.checkpoint)  # as if killed between step 3 and step 6
    resumed = train_policy(cfg, data, tmp_path / "a", encoder=enc, progress=False)
    assert resumed.resumed_from.name == "step_000003"
    a, _ = load_checkpoint(resumed.checkpoint)
    b, _ = load_checkpoint(straight.checkpoint)
    for k in b["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6, rtol=0), k


def test_resume_refuses_a_different_architecture(tmp_path):
    data = synthetic_dataset(smoke_cfg())
    enc = VoxelUNet3D(smoke_cfg().encoder)
    train_policy(smoke_cfg(**{"train.iterations": 1}), data, tmp_path, encoder=enc, progress=False)
    with pytest.raises(ValueError, match=r"differs in section\(s\) \['policy'\]"):
        train_policy(smoke_cfg(**{"train.iterations": 2, "policy.hidden_dim": 64}), data, tmp_path, encoder=enc, progress=False)


_KILL_SCRIPT = """
import sys
sys.path[:0] = [{tests!r}, {root!r}]
import torch
from test_train import synthetic_dataset, smoke_cfg
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from dnact_rl.train import train_policy
cfg = smoke_cfg(**{{"train.iterations": 100000, "train.checkpoint_every": 2, "train.lr_schedule": "constant"}})
torch.manual_seed(0)
enc = VoxelUNet3D(cfg.encoder)
torch.save(enc.state_dict(), {enc_path!r})
train_policy(cfg, synthetic_dataset(cfg), {out!r}, encoder=enc, progress=False)
"""


def test_sigkilled_training_resumes_from_its_last_complete_checkpoint(tmp_path, one_thread):
    out = tmp_path / "run"
    script = tmp_path / "train.py"
    script.write_text(_KILL_SCRIPT.format(tests=str(TESTS), root=str(ROOT), out=str(out), enc_path=str(tmp_path / "enc.pt")))
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env=dict(os.environ, OMP_NUM_THREADS="1"))
    ckpts = out / "checkpoints"
    deadline = time.time() + 120
    try:
        while time.time() < deadline and proc.poll() is None:
            done = [p for p in ckpts.glob("step_*")] if ckpts.is_dir() else []
            if len(done) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"training ended early: {proc.stderr.read().decode()[-2000:]}"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    steps = []
    for p in sorted(ckpts.glob("step_*")):
        state, meta = load_checkpoint(p)  # never half-written: every visible checkpoint loads
        assert state["step"] == meta["step"] == int(p.name[5:])
        steps.append(state["step"])
    last = max(steps)
    # constant lr: the killed run was configured for 100000 iterations, this one for last + 2
    cfg = smoke_cfg(**{"train.iterations": last + 2, "train.checkpoint_every": 2, "train.lr_schedule": "constant"})
    enc = VoxelUNet3D(cfg.encoder)
    enc.load_state_dict(torch.load(tmp_path / "enc.pt"))
    data = synthetic_dataset(cfg)
    resumed = train_policy(cfg, data, out, encoder=enc, progress=False)
    assert resumed.resumed_from == ckpts / f"step_{last:06d}"
    straight = train_policy(cfg, data, tmp_path / "straight", encoder=enc, progress=False)
    a, _ = load_checkpoint(resumed.checkpoint)
    b, _ = load_checkpoint(straight.checkpoint)
    for k in b["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6, rtol=0), k


# ----------------------------------------------------------------------------- v_s cache
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_cached_and_recomputed_semantic_features_agree(precision):
    """The v_s cache and the recompute path (train.augment) read the same frozen encoder in the same arithmetic
    (train.encoder_precision), in any chunking, and give the network the same v_f."""
    cfg = smoke_cfg(**{"train.encoder_precision": precision})
    tol = 1e-5 if precision == "fp32" else 2e-2  # bf16: oneDNN's kernels may differ between batch sizes
    data = synthetic_dataset(cfg)
    torch.manual_seed(1)
    enc = VoxelUNet3D(cfg.encoder)
    with torch.no_grad():  # non-trivial BatchNorm statistics, so eval mode matters
        for m in enc.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    cache = compute_semantic_features(data, enc, cfg, batch_size=5)
    assert cache[K.SEMANTIC_FEATURES].shape == (len(data), data[K.POINTS].shape[-2], cfg.encoder.out_channels)
    recompute = SemanticFeatures(enc, cfg.env.bounds, cfg.voxel.resolution, chunk=1, dtype=semantic_features(cfg, enc).dtype)
    recompute.train()  # the training-mode call must not switch the frozen encoder to batch statistics
    rows = torch.tensor([7, 0, 3])
    b = data[rows]
    live = recompute(b[K.POINT_MAP], b[K.POINT_MASK], b[K.RGB], b[K.POINTS])
    assert torch.allclose(live, cache[K.SEMANTIC_FEATURES][rows], atol=tol * live.abs().max().item())
    assert live.abs().mean() > 1e-3
    # the whole training network gives the same v_f either way
    model = DNActModel(cfg)
    cached_td = b.exclude(K.POINT_MAP, K.POINT_MASK, K.RGB)
    cached_td[K.SEMANTIC_FEATURES] = cache[K.SEMANTIC_FEATURES][rows]
    with torch.no_grad():
        f1 = make_network(cfg, model)(cached_td)[K.FUSED_FEATURE]
        f2 = make_network(cfg, model, recompute)(b.clone())[K.FUSED_FEATURE]
    assert torch.allclose(f1, f2, atol=1e-4 if precision == "fp32" else tol * f1.abs().max().item())


def test_semantic_cache_needs_the_observation_keys():
    cfg = smoke_cfg()
    data = synthetic_dataset(cfg, num_tasks=1, episodes_per_task=1, keyframes=1).exclude(K.POINT_MAP)
    with pytest.raises(KeyError, match="point_map"):
        compute_semantic_features(data, VoxelUNet3D(cfg.encoder), cfg)


# ----------------------------------------------------------------------------- results, loading
def test_train_policy_logs_counts_writes_checkpoints_and_loads_back_as_an_actor(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 4, "train.checkpoint_every": 2})
    data = synthetic_dataset(cfg)
    enc = VoxelUNet3D(cfg.encoder)
    logger = MemoryLogger()
    res = train_policy(cfg, data, tmp_path, encoder=enc, logger=logger, progress=False)
    assert [p.name for p in res.checkpoints] == ["step_000002", "step_000004"]
    assert res.checkpoint == res.checkpoints[-1]
    assert set(res.parameter_counts) >= {"encoder_3d", "pointnext", "fusion", "noise_predictor", "policy_mlp", "total"}
    assert logger.params["params/total"] == res.parameter_counts["total"]
    assert [s for s, _ in logger.series("loss_diffusion")] == [2, 4]
    from dnact_rl.train import read_history

    hist = read_history(tmp_path / "losses.jsonl")  # the same logged steps on disk, and their picture
    assert [r["step"] for r in hist] == [2, 4] and hist[-1]["loss_diffusion"] == pytest.approx(logger.series("loss_diffusion")[-1][1])
    assert (tmp_path / "loss_curves.png").stat().st_size > 0
    assert not any(p.name.startswith(".") for p in (tmp_path / "checkpoints").iterdir()), "temporary folders left"
    actor, cfg2 = load_policy(res.checkpoint)
    assert cfg2.to_dict() == cfg.to_dict()
    obs = data[:2].select(K.POINT_MAP, K.POINT_MASK, K.RGB, K.PROPRIO, K.LANG_EMB)
    with torch.no_grad():
        act = actor(obs)[K.ACTION]
    assert act.shape == (2, 9)
    state, _ = load_checkpoint(res.checkpoint)
    loaded = dict(actor.named_parameters())
    for key in [k for k in state["model"] if k.startswith("heads.translation.") and k.endswith(".weight")]:
        name = next(k for k in loaded if k.endswith("module." + key[len("heads."):]))
        assert torch.equal(loaded[name], state["model"][key]), key


def test_learning_from_scratch_trains_without_an_encoder(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 2, "variant.use_pretrained_encoder": False, "variant.use_diffusion": False})
    res = train_policy(cfg, synthetic_dataset(cfg), tmp_path, progress=False)
    assert res.parameter_counts["encoder_3d"] == 0 and res.parameter_counts["noise_predictor"] == 0
    assert "loss_diffusion" not in res.metrics
    actor, _ = load_policy(res.checkpoint)
    assert K.SEMANTIC_FEATURES not in actor.out_keys


def test_a_checkpoint_written_before_the_renames_and_removals_loads(tmp_path):
    """Checkpoints of older code name the language sizes ``language_dim`` and list removed switches at their off values."""
    import json

    cfg = smoke_cfg(**{"train.iterations": 1, "variant.use_pretrained_encoder": False, "variant.use_diffusion": False})
    res = train_policy(cfg, synthetic_dataset(cfg), tmp_path, progress=False)
    meta_path = res.checkpoint / "meta.json"
    doc = json.loads(meta_path.read_text())
    meta = doc["meta"]
    meta["language_dim"] = meta.pop("language_embed_dim")
    old = meta["config"]
    old["features"]["language_dim"] = old["features"].pop("language_embed_dim")
    old["fusion"]["language_dim"] = old["fusion"].pop("language_proj_dim")
    old["train"]["augment_recompute"] = True
    old["demos"]["intermediate_every"] = 0
    old["pretrain"].update(lr_schedule="constant", lr_min_ratio=0.05)
    meta_path.write_text(json.dumps(doc))
    actor, loaded = load_policy(res.checkpoint)
    assert loaded.to_dict() == cfg.to_dict()
    data = synthetic_dataset(cfg)[:2].select(K.POINT_MAP, K.POINT_MASK, K.RGB, K.PROPRIO, K.LANG_EMB)
    with torch.no_grad():
        assert actor(data)[K.ACTION].shape == (2, 9)


def test_train_threads_hold_while_training_and_are_restored_after(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 1, "train.threads": 1, "variant.use_pretrained_encoder": False,
                       "variant.use_diffusion": False})
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        logger = MemoryLogger()
        train_policy(cfg, synthetic_dataset(cfg, num_tasks=1), tmp_path, logger=logger, progress=False)
        assert logger.params["torch_threads"] == 1
        assert logger.params["encoder_arithmetic"] == "no frozen encoder in training"  # learning from scratch
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    with pytest.raises(Exception, match="train.threads"):
        smoke_cfg(**{"train.threads": -1})
    assert make_config("paper-tasks").train.threads == 1 and make_config("paper").train.threads == 0


def test_pretrained_variant_without_encoder_or_cache_is_an_error(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 1})
    with pytest.raises(ValueError, match="needs the frozen 3D encoder"):
        train_policy(cfg, synthetic_dataset(cfg, num_tasks=1, episodes_per_task=1), tmp_path, progress=False)


# ----------------------------------------------------------------------------- augmentation
def test_augmentation_moves_scene_and_targets_rigidly():
    cfg = smoke_cfg(**{"train.augment": True})
    data = synthetic_dataset(cfg, num_tasks=1, episodes_per_task=2, keyframes=2)
    torch.manual_seed(3)
    aug = augment_batch(data, cfg)
    lo, hi = torch.tensor(cfg.env.bounds)
    assert not torch.allclose(aug[K.POINTS], data[K.POINTS])
    # distances between the target and the scene points are preserved (rigid motion)
    d0 = (data[K.POINTS] - data[K.TARGET_TRANS].unsqueeze(1)).norm(dim=-1)
    d1 = (aug[K.POINTS] - aug[K.TARGET_TRANS].unsqueeze(1)).norm(dim=-1)
    assert torch.allclose(d0, d1, atol=1e-4)
    pm0 = (data[K.POINT_MAP] - data[K.TARGET_TRANS][:, None, None, None]).norm(dim=-1)
    pm1 = (aug[K.POINT_MAP] - aug[K.TARGET_TRANS][:, None, None, None]).norm(dim=-1)
    assert torch.allclose(pm0, pm1, atol=1e-4)
    assert ((aug[K.TARGET_TRANS] >= lo) & (aug[K.TARGET_TRANS] <= hi)).all()
    # the relative rotation gripper → target is preserved up to the 5° bins
    q0 = quaternion_angle(data[K.PROPRIO][:, 3:7], bins_to_quaternion(data[K.TARGET_ROT], 72))
    q1 = quaternion_angle(aug[K.PROPRIO][:, 3:7], bins_to_quaternion(aug[K.TARGET_ROT], 72))
    assert (q0 - q1).abs().max() < 5.0
    # the first step of the action sequence is the (moved) target
    from dnact_rl.actions import denormalize_action

    first = denormalize_action(aug[K.ACTION_SEQ][:, 0], cfg.env.bounds)
    assert torch.allclose(first[:, :3], aug[K.TARGET_TRANS], atol=1e-5)
    assert (quaternion_angle(first[:, 3:7], bins_to_quaternion(aug[K.TARGET_ROT], 72)) < 5.0).all()
    assert torch.equal(quaternion_to_bins(bins_to_quaternion(aug[K.TARGET_ROT], 72), 72), aug[K.TARGET_ROT])


def test_training_with_augmentation_recomputes_semantic_features(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 2, "train.augment": True})
    res = train_policy(cfg, synthetic_dataset(cfg), tmp_path, encoder=VoxelUNet3D(cfg.encoder), progress=False)
    assert res.metrics["loss"] > 0


def test_encoder_of_another_preset_is_rejected(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 1})
    other = VoxelUNet3D(make_config("paper").encoder)
    with pytest.raises(ValueError, match="does not match cfg.encoder"):
        train_policy(cfg, synthetic_dataset(cfg, num_tasks=1, episodes_per_task=1), tmp_path, encoder=other, progress=False)


def test_params_cli_prints_every_module_and_the_total(capsys):
    import json

    from dnact_rl.cli import main
    from dnact_rl.train import parameter_counts

    assert main(["params", "--preset", "tiny", "--json"]) == 0
    counts = json.loads(capsys.readouterr().out)
    assert counts == parameter_counts(make_config("tiny"))
    assert main(["params", "--preset", "paper"]) == 0
    text = capsys.readouterr().out
    for name in ("3D encoder", "PointNeXt", "fusion decoder", "noise predictor", "policy MLP", "total"):
        assert name in text
    assert "11,318,424" in text  # with CLIP's 512-d instruction embedding (MiniLM's 384-d: 11,310,232)


def test_augmentation_recomputes_the_features_so_a_cache_alone_is_not_enough(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 2, "train.augment": True})
    data = synthetic_dataset(cfg)
    data[K.SEMANTIC_FEATURES] = compute_semantic_features(data, VoxelUNet3D(cfg.encoder), cfg)[K.SEMANTIC_FEATURES]
    with pytest.raises(ValueError, match="needs the frozen 3D encoder"):
        train_policy(cfg, data, tmp_path, encoder=None, progress=False)  # the cached v_s is stale once the scene moves
    torch.manual_seed(0)
    aug = augment_batch(data[:3], cfg)
    assert K.SEMANTIC_FEATURES not in aug.keys() and not torch.allclose(aug[K.POINTS], data[:3][K.POINTS])


def test_cosine_learning_rate_decays_from_lr_to_its_floor_and_constant_stays():
    from dnact_rl.train import learning_rate

    cfg = smoke_cfg(**{"train.lr": 1e-3, "train.iterations": 101, "train.lr_schedule": "cosine", "train.lr_min_ratio": 0.1})
    lrs = [learning_rate(cfg, s) for s in range(1, 102)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-4) and lrs[50] == pytest.approx(5.5e-4)
    assert all(a >= b for a, b in zip(lrs, lrs[1:]))
    const = smoke_cfg(**{"train.lr": 1e-3, "train.lr_schedule": "constant"})
    assert {learning_rate(const, s) for s in (1, 7, 10_000)} == {1e-3}
    with pytest.raises(ValueError, match="train.lr_schedule"):
        smoke_cfg(**{"train.lr_schedule": "step"})


def test_augmented_copies_move_every_row_rigidly_and_deterministically():
    from dnact_rl.train import augmented_copies

    cfg = smoke_cfg(**{"train.augment_copies": 2})
    data = synthetic_dataset(cfg, num_tasks=1, episodes_per_task=2, keyframes=2)
    state = torch.get_rng_state()
    out = augmented_copies(data, cfg)
    assert torch.equal(torch.get_rng_state(), state)  # a private stream: the training RNG is untouched
    n = data.shape[0]
    assert out.shape[0] == 3 * n
    assert torch.equal(out[:n][K.POINTS], data[K.POINTS])
    for c in (1, 2):
        copy = out[c * n:(c + 1) * n]
        assert not torch.allclose(copy[K.POINT_MAP], data[K.POINT_MAP])
        # the full cloud moved with the target: the v_s computed from it belongs to the moved scene
        d0 = (data[K.POINT_MAP] - data[K.TARGET_TRANS][:, None, None, None]).norm(dim=-1)
        d1 = (copy[K.POINT_MAP] - copy[K.TARGET_TRANS][:, None, None, None]).norm(dim=-1)
        assert torch.allclose(d0, d1, atol=1e-4)
    assert not torch.allclose(out[n:2 * n][K.POINTS], out[2 * n:][K.POINTS])  # two different moves
    assert torch.equal(augmented_copies(data, cfg)[K.POINTS], out[K.POINTS])  # same config → same copies
    assert augmented_copies(data, smoke_cfg()) is data  # 0 copies: unchanged


def test_augmented_copies_need_the_point_clouds_and_come_before_the_cache():
    from dnact_rl.train import augmented_copies

    cfg = smoke_cfg(**{"train.augment_copies": 1})
    data = synthetic_dataset(cfg, num_tasks=1, episodes_per_task=1, keyframes=2)
    with pytest.raises(KeyError, match="POINT_MAP"):
        augmented_copies(data.exclude(K.POINT_MAP), cfg)
    data[K.SEMANTIC_FEATURES] = torch.zeros(*data[K.POINTS].shape[:-1], 4)
    with pytest.raises(ValueError, match="before its v_s cache"):
        augmented_copies(data, cfg)
    with pytest.raises(Exception, match="train.augment_copies must be an int >= 0"):
        smoke_cfg(**{"train.augment_copies": -1})


def test_training_runs_with_augmented_copies_and_their_v_s_cache(tmp_path):
    cfg = smoke_cfg(**{"train.iterations": 2, "train.augment_copies": 2})
    data = synthetic_dataset(cfg, num_tasks=1, episodes_per_task=1, keyframes=2)
    res = train_policy(cfg, data, tmp_path, encoder=VoxelUNet3D(cfg.encoder), progress=False)
    assert res.metrics["loss"] > 0


# ----------------------------------------------------------------------------- fixed point views (train.point_views)
def test_point_views_are_fixed_draws_of_the_pool_with_the_modules_own_neighbours():
    from dnact_rl.train import with_point_views

    cfg = smoke_cfg(**{"train.point_pool": 3, "train.point_views": 2})
    data = synthetic_dataset(cfg, num_tasks=1, episodes_per_task=2, keyframes=2)
    model = DNActModel(cfg, language_embed_dim=data[K.LANG_EMB].shape[-1], semantic_dim=4)
    state = torch.get_rng_state()
    out = with_point_views(data, cfg, model, chunk=3)  # chunks that do not divide the rows
    assert torch.equal(torch.get_rng_state(), state)  # a private stream: the training RNG is untouched
    rows, n, pool = data.shape[0], cfg.pointnext.num_points, data[K.POINTS].shape[-2]
    views = out[K.POINT_VIEWS]
    assert views.shape == (rows, 2, n) and views.dtype == torch.int16
    for r in range(rows):
        for v in range(2):
            assert views[r, v].unique().numel() == n and int(views[r, v].max()) < pool
    assert not torch.equal(views[:, 0], views[:, 1])
    assert out[K.POINT_PLAN].batch_size == torch.Size([rows, 2])
    pts = data[K.POINTS][1][views[1, 1].long()].unsqueeze(0)
    want = model.point_encoder.pointnext.plan(pts) | model.fusion.plan(pts)
    assert sorted(out[K.POINT_PLAN].keys()) == sorted(want)
    for name, t in want.items():
        assert torch.equal(out[K.POINT_PLAN][name][1, 1].to(t.dtype), t[0]), name
    assert torch.equal(with_point_views(data, cfg, model)[K.POINT_VIEWS], views)  # same config → same views
    assert not torch.equal(with_point_views(data, cfg.replace(**{"train.seed": 1}), model)[K.POINT_VIEWS], views)
    with pytest.raises(Exception, match="train.point_views must be an int >= 0"):
        smoke_cfg(**{"train.point_views": -1})


def test_the_network_on_a_drawn_view_and_its_plan_equals_the_network_searching_neighbours():
    from dnact_rl.train import draw_views, with_point_views

    cfg = smoke_cfg(**{"train.point_pool": 2, "train.point_views": 3})
    data = synthetic_dataset(cfg, num_tasks=2, episodes_per_task=1, keyframes=2)
    data[K.SEMANTIC_FEATURES] = torch.randn(*data[K.POINTS].shape[:-1], 4)
    torch.manual_seed(0)
    model = DNActModel(cfg, language_embed_dim=data[K.LANG_EMB].shape[-1], semantic_dim=4)
    viewed = with_point_views(data, cfg, model)
    torch.manual_seed(5)
    batch = draw_views(viewed)
    assert batch[K.POINTS].shape == (data.shape[0], cfg.pointnext.num_points, 3)
    assert K.POINT_VIEWS not in batch.keys()
    with torch.no_grad():
        planned = make_network(cfg, model, planned=True)(batch.clone())
        searched = make_network(cfg, model)(batch.exclude(K.POINT_PLAN))
    for key in (K.POINT_FEATURES, K.FUSED_FEATURE, K.Q_TRANS, K.Q_ROT):
        assert torch.equal(planned[key], searched[key]), key
    # the view's points, v_s and colours are one draw, picked by the global RNG
    torch.manual_seed(5)
    pick = torch.randint(3, (data.shape[0],))
    for r in range(data.shape[0]):
        i = viewed[K.POINT_VIEWS][r, pick[r]].long()
        for key in (K.POINTS, K.POINT_RGB, K.SEMANTIC_FEATURES):
            assert torch.equal(data[key][r][i], batch[key][r]), key
        assert torch.equal(batch[K.POINT_PLAN]["fu0_ball"][r], viewed[K.POINT_PLAN]["fu0_ball"][r, pick[r]].long())


def test_a_plan_of_another_leading_shape_is_refused():
    cfg = smoke_cfg()
    model = DNActModel(cfg, semantic_dim=4)
    xyz = torch.rand(2, cfg.pointnext.num_points, 3)
    plan = model.point_encoder.pointnext.plan(xyz[:1])
    with pytest.raises(ValueError, match="leading shape"):
        model.point_encoder(xyz, torch.rand_like(xyz), plan)


def test_training_with_point_views_resumes_exactly(tmp_path, one_thread):
    over = {"train.point_pool": 2, "train.point_views": 2, "train.checkpoint_every": 2, "train.lr_schedule": "constant"}
    data = synthetic_dataset(smoke_cfg(**over), num_tasks=1, episodes_per_task=2, keyframes=2)
    enc = VoxelUNet3D(smoke_cfg().encoder)
    train_policy(smoke_cfg(**over, **{"train.iterations": 2}), data, tmp_path / "a", encoder=enc, progress=False)
    resumed = train_policy(smoke_cfg(**over, **{"train.iterations": 4}), data, tmp_path / "a", encoder=enc, progress=False)
    straight = train_policy(smoke_cfg(**over, **{"train.iterations": 4}), data, tmp_path / "b", encoder=enc, progress=False)
    a, _ = load_checkpoint(resumed.checkpoint)
    b, _ = load_checkpoint(straight.checkpoint)
    for k in b["model"]:
        assert torch.allclose(a["model"][k], b["model"][k], atol=1e-6, rtol=0), k


def test_training_fits_the_instruction_whitening_and_the_checkpoint_keeps_it(tmp_path):
    from dnact_rl.train import load_model

    cfg = smoke_cfg(**{"train.iterations": 2})
    assert cfg.policy.instruction_whitening
    data = synthetic_dataset(cfg, num_tasks=3, episodes_per_task=1, keyframes=2)
    res = train_policy(cfg, data, tmp_path, encoder=VoxelUNet3D(cfg.encoder), progress=False)
    model, _, _ = load_model(res.checkpoint)
    white = model.instruction_whitening
    assert bool(white.fitted)
    codes = white(torch.unique(data[K.LANG_EMB], dim=0))
    d = torch.cdist(codes, codes)[~torch.eye(3, dtype=torch.bool)]
    assert torch.allclose(d, d[0].expand_as(d), rtol=1e-3)  # three instructions, equally distinct


def test_loss_history_skips_a_torn_line_and_a_resume_drops_the_steps_it_retrains(tmp_path):
    from dnact_rl.train.checkpoints import _truncate_history, read_history

    path = tmp_path / "losses.jsonl"
    path.write_text('{"step": 2, "loss": 1.0}\n{"step": 4, "loss": 0.5}\n{"step": 6, "lo')
    assert [r["step"] for r in read_history(path)] == [2, 4]
    _truncate_history(path, 2)
    assert read_history(path) == [{"step": 2, "loss": 1.0}]
