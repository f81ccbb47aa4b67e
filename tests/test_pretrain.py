"""Pretraining by neural rendering: it learns (held-out PSNR up), checkpoints resume exactly, the encoder loads frozen."""
from __future__ import annotations


import pytest
import torch

from dnact_rl.config import ConfigError, make_config
from dnact_rl.modules.nerf import camera_rays, pixel_centers
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from dnact_rl.pretrain import (build_models, evaluate_rendering, feature_statistics, load_encoder, load_feature_stats,
                               pretrain_on_scenes, scene_rays, scene_voxels, split_holdout, split_scenes, synthetic_box_scenes)
from dnact_rl.tracking import MemoryLogger
from storage.checkpoints import CheckpointError, save_checkpoint

#: Stated margin: on unseen synthetic scenes, 160 steps raise PSNR by at least this much (measured ≈ 7-8 dB).
PSNR_GAIN_DB = 5.0
#: Stated margin: after those 160 steps, rendering a held-out scene with another scene's volume costs at least this much
#: (measured 0.31 dB: the boxes fill few of the 32² pixels; exactly 0 when the render ignores v, see below).
SWAP_COST_DB = 0.15


def _learning_cfg(iterations: int = 160, **extra):
    return make_config("tiny", **{
        "voxel.resolution": 24, "features.feature_dim": 16, "render.ray_batch": 128, "render.num_samples": 16,
        "render.num_importance": 8, "pretrain.iterations": iterations, "pretrain.eval_every": 80, "pretrain.log_every": 20,
        "pretrain.checkpoint_every": iterations, "pretrain.lr": 3e-3, "pretrain.eval_rays": 512, **extra})


def _smoke_cfg(iterations: int, **extra):
    return make_config("smoke", **{"features.feature_dim": 8, "pretrain.iterations": iterations, "pretrain.eval_rays": 64,
                                   "pretrain.eval_every": 2, "pretrain.checkpoint_every": 2, "pretrain.log_every": 1, **extra})


def test_pretraining_lowers_loss_and_raises_heldout_psnr(tmp_path):
    cfg = _learning_cfg()
    train, held = split_scenes(synthetic_box_scenes(8, cfg, seed=0, image_size=32), 0.25, seed=0)
    assert len(held) == 2 and not {s.name for s in held} & {s.name for s in train}
    logger = MemoryLogger()
    res = pretrain_on_scenes(cfg, train, held, tmp_path, logger=logger, progress=False)
    m = res.metrics
    assert m["eval_split"] == "holdout"
    assert m["holdout_psnr_after"] - m["holdout_psnr_before"] >= PSNR_GAIN_DB, m
    assert m["holdout_depth_abs_error_after"] < 0.6 * m["holdout_depth_abs_error_before"], m
    # standardised targets (render.normalize_features at tiny): "before" ≈ 1, their variance; measured after/before ≈ 0.7
    assert m["holdout_mse_feature_after"] < 0.8 * m["holdout_mse_feature_before"], m
    # the render depends on the encoded scene: another scene's volume costs PSNR (stated margin)
    assert m["holdout_volume_swap_cost_after"] >= SWAP_COST_DB, m
    assert len(logger.series("eval/volume_swap_cost")) == 3
    assert m["train_loss_last"] < 0.7 * m["train_loss_first"], m  # means of the first and last 20 steps
    assert m["rays_per_s"] > 0 and m["encoder_parameters"] > 0
    # curves and pictures, through the logger too
    for name in ("curves", "views", "metrics"):
        assert res.artifacts[name].is_file() and res.artifacts[name].stat().st_size > 0
    assert [p for p, _ in logger.artifacts] == list(res.artifacts.values())
    assert len(logger.series("eval/psnr")) == 3 and len(logger.series("train/loss")) == 8
    # the saved encoder is the trained one, frozen and in eval mode
    enc = load_encoder(res.checkpoint)
    assert isinstance(enc, VoxelUNet3D) and not enc.training and not any(p.requires_grad for p in enc.parameters())
    fresh = VoxelUNet3D(cfg.encoder).eval()
    vox = scene_voxels(held[0], cfg)
    with torch.no_grad():
        out = enc(vox)
    assert out.shape == (1, cfg.encoder.out_channels, 24, 24, 24)
    assert not torch.allclose(out, fresh(vox))


@pytest.mark.parametrize("normalize", [False, True])
def test_resumed_run_matches_uninterrupted_run(tmp_path, normalize):
    extra = {"render.normalize_features": normalize}
    scenes = synthetic_box_scenes(3, _smoke_cfg(6), seed=1, image_size=16)
    train, held = split_scenes(scenes, 0.34, seed=0)
    full = pretrain_on_scenes(_smoke_cfg(6, **extra), train, held, tmp_path / "full", progress=False)
    pretrain_on_scenes(_smoke_cfg(4, **extra), train, held, tmp_path / "resumed", progress=False)
    resumed = pretrain_on_scenes(_smoke_cfg(6, **extra), train, held, tmp_path / "resumed", progress=False)
    a, b = load_encoder(full.checkpoint).state_dict(), load_encoder(resumed.checkpoint).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert [h["step"] for h in resumed.history] == [h["step"] for h in full.history]
    assert resumed.metrics["holdout_psnr_before"] == full.metrics["holdout_psnr_before"]


def test_resume_refuses_a_checkpoint_of_another_encoder(tmp_path):
    scenes = synthetic_box_scenes(2, _smoke_cfg(2), seed=1, image_size=16)
    pretrain_on_scenes(_smoke_cfg(2), scenes[:1], scenes[1:], tmp_path, progress=False)
    other = _smoke_cfg(4, **{"encoder.out_channels": 8})
    with pytest.raises(CheckpointError, match="another encoder config"):
        pretrain_on_scenes(other, scenes[:1], scenes[1:], tmp_path, progress=False)


def test_volume_swap_cost_is_zero_when_the_render_ignores_the_volume():
    cfg = _smoke_cfg(2)
    scenes = synthetic_box_scenes(3, cfg, seed=5, image_size=16)
    loss_fn = build_models(cfg, cfg.features.feature_dim, feature_statistics(scenes, 3))
    ev = evaluate_rendering(loss_fn, scenes, cfg, 64, seed=0)
    assert ev["volume_swap_cost"] == pytest.approx(ev["psnr"] - ev["volume_swap_psnr"])
    with torch.no_grad():  # the field's input no longer reads v_x: every volume renders the same image
        loss_fn.field.input.weight[:, -cfg.encoder.out_channels:] = 0.0
    ev = evaluate_rendering(loss_fn, scenes, cfg, 64, seed=0)
    assert abs(ev["volume_swap_cost"]) < 1e-4, ev
    assert "volume_swap_cost" not in evaluate_rendering(loss_fn, scenes[:1], cfg, 64, seed=0)  # needs two scenes


def test_feature_statistics_are_saved_with_the_encoder_and_checkpoints_without_them_say_so(tmp_path):
    cfg = _smoke_cfg(2, **{"render.normalize_features": True})
    scenes = synthetic_box_scenes(3, cfg, seed=2, image_size=16)
    res = pretrain_on_scenes(cfg, scenes[:2], scenes[2:], tmp_path / "on", progress=False)
    mean, std = load_feature_stats(res.checkpoint)
    feats = torch.cat([scene_rays(s, None)["feature"] for s in scenes[:2]])  # every valid training pixel, not the held-out scene
    torch.testing.assert_close(mean, feats.mean(0), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(std, feats.std(0, unbiased=False), atol=1e-5, rtol=1e-5)
    assert bool((std > 0.1).all())
    a, b = feature_statistics(scenes[:2], max_scenes=1)  # a subset of the keyframes gives other statistics
    assert not torch.allclose(a, mean)
    assert load_encoder(res.checkpoint).out_channels == cfg.encoder.out_channels  # the encoder loads as before
    off = pretrain_on_scenes(_smoke_cfg(2, **{"render.normalize_features": False}), scenes[:2], scenes[2:], tmp_path / "off", progress=False)
    with pytest.raises(CheckpointError, match="no feature statistics.*normalize_features was False"):
        load_feature_stats(off.checkpoint)


def test_without_holdout_scenes_evaluation_is_on_training_scenes(tmp_path):
    scenes = synthetic_box_scenes(1, _smoke_cfg(2), seed=2, image_size=16)
    res = pretrain_on_scenes(_smoke_cfg(2), scenes, [], tmp_path, progress=False)
    assert res.metrics["eval_split"] == "train" and "train_psnr_after" in res.metrics


def test_a_feature_size_mismatch_is_rejected(tmp_path):
    scenes = synthetic_box_scenes(1, _smoke_cfg(2), seed=2, image_size=16)
    with pytest.raises(ConfigError, match="features.feature_dim"):
        pretrain_on_scenes(_smoke_cfg(2, **{"features.feature_dim": 9}), scenes, [], tmp_path, progress=False)


def test_holdout_takes_whole_episodes():
    groups = ["a", "a", "b", "b", "b", "c", "d", "d", "e", "e"]
    train, held = split_holdout(groups, 0.2, seed=3)
    assert sorted(train + held) == list(range(10)) and held
    assert not {groups[i] for i in held} & {groups[i] for i in train}
    assert len({groups[i] for i in held}) == 1  # round(0.2 * 5 episodes)
    train, held = split_holdout(["only"] * 5, 0.2, seed=0)  # one episode: single keyframes are held out
    assert len(held) == 1 and len(train) == 4
    assert split_holdout(groups, 0.0, seed=0) == (list(range(10)), [])


def test_scene_rays_hit_the_observation_point_map():
    """Rays made from a keyframe's intrinsics/extrinsics meet the world points the observation code back-projects."""
    from envs.observation import depth_to_point_map

    scene = synthetic_box_scenes(1, _smoke_cfg(2), seed=4, image_size=16)[0]
    pm = torch.from_numpy(depth_to_point_map(scene.depth.numpy(), scene.intrinsics.numpy(), scene.extrinsics.numpy()))
    r = scene_rays(scene, None)
    hit = r["origin"] + r["depth"].unsqueeze(-1) * r["direction"]
    torch.testing.assert_close(hit, pm[r["camera"], r["row"], r["col"]], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(hit, scene.point_map[r["camera"], r["row"], r["col"]], atol=1e-5, rtol=1e-5)
    o, d = camera_rays(scene.intrinsics[0], scene.extrinsics[0], pixel_centers(16, 16).reshape(-1, 2))
    torch.testing.assert_close(o + scene.depth[0].reshape(-1, 1) * d, pm[0].reshape(-1, 3), atol=1e-5, rtol=1e-5)


def test_load_encoder_rejects_other_checkpoints(tmp_path):
    save_checkpoint(tmp_path / "ck", {"weights": torch.zeros(2)}, {"kind": "something-else"})
    with pytest.raises(CheckpointError, match="holds no encoder"):
        load_encoder(tmp_path / "ck")


@pytest.mark.parametrize("tasks, scenes", [(("Synthetic-B-v0",), 6), (("Synthetic-A-v0", "Synthetic-B-v0"), 12)])
def test_pretraining_reads_the_episodes_of_its_tasks_from_every_store(tmp_path, tasks, scenes):
    """The training tasks' store and the pretraining-only tasks' store are read as one; only the pretraining tasks'
    keyframes are scenes (two episodes of three keyframes per store)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent / "storage"))
    from synthetic_demos import synthetic_episode

    from dnact_rl.pretrain import pretrain_encoder
    from storage.demo_store import DemoStore
    from dnact_rl.features.cache import build_feature_cache

    stores = [tmp_path / "a", tmp_path / "b"]
    for i, (root, env_id) in enumerate(zip(stores, ("Synthetic-A-v0", "Synthetic-B-v0"))):
        for seed in range(2):
            DemoStore(root).write_episode(**synthetic_episode(env_id=env_id, seed=seed, task_id=i, size=16))
    cfg = _smoke_cfg(2, **{"pretrain.tasks": tasks, "pretrain.holdout_fraction": 0.5})
    build_feature_cache(stores, tmp_path / "features", cfg, progress=False)
    res = pretrain_encoder(cfg, stores, tmp_path / "features", tmp_path / "out", progress=False)
    assert res.metrics["train_scenes"] + res.metrics["holdout_scenes"] == scenes


def test_cli_reports_missing_folders_as_usage_errors(tmp_path, capsys):
    from dnact_rl.cli import main

    argv = ["pretrain", "--demos", str(tmp_path / "none"), "--features", str(tmp_path), "--out", str(tmp_path / "out"),
            "--tasks", "DNAct-SlideBlock-v0", "--iterations", "3"]
    assert main(argv) == 2 and "--demos folder" in capsys.readouterr().err


@pytest.mark.slow
def test_pretraining_on_collected_demos_raises_psnr(tmp_path):
    """End to end on simulator demos: collect, extract features, pretrain (tiny sizes, a few minutes on 2 cores)."""
    from dnact_rl.data.collect import collect_demos
    from dnact_rl.pretrain import pretrain_encoder
    from envs import list_tasks
    from dnact_rl.features.cache import build_feature_cache

    task = list_tasks()[0]
    cfg = make_config("tiny", **{"demos.tasks": (task,), "demos.demos_per_task": 2, "env.camera_names": ("front", "left_shoulder", "right_shoulder"),
                                 "pretrain.iterations": 200, "pretrain.eval_every": 100, "pretrain.lr": 3e-3,
                                 "pretrain.holdout_fraction": 0.5, "render.ray_batch": 128, "render.num_samples": 16,
                                 "render.num_importance": 8, "voxel.resolution": 24})
    collect_demos(cfg, tmp_path / "demos", progress=False)
    build_feature_cache(tmp_path / "demos", tmp_path / "features", cfg, progress=False)
    res = pretrain_encoder(cfg, tmp_path / "demos", tmp_path / "features", tmp_path / "pretrain", progress=False)
    m = res.metrics
    assert m["eval_split"] == "holdout" and m["holdout_scenes"] > 0
    assert m["holdout_psnr_after"] > m["holdout_psnr_before"] + 2.0, m
    assert m["train_loss_last"] < m["train_loss_first"], m
    assert load_encoder(res.checkpoint).out_channels == cfg.encoder.out_channels
