"""The offline diagnostic: the selection rule, the expert scoring itself, language moving a trained
toy policy, the CLI on a stored dataset, held-out seeds and the collect stage's held-out units."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from dnact_rl import keys as K
from dnact_rl.config import ConfigError, make_config
from dnact_rl.actions import action_sequences
from dnact_rl.data.points import sample_points
from dnact_rl.rotation import bins_to_quaternion, quaternion_to_bins
from dnact_rl.diagnose import (
    CANDIDATE_TRANS,
    bin_distance,
    keyframe_metrics,
    metric_dict,
    predict_actions,
    selection_hits,
    summarise,
    swap_metrics,
    swap_variations,
)

TESTS = Path(__file__).resolve().parent




# ----------------------------------------------------------------------------- the rule
def test_selection_needs_the_instructed_candidate_within_3cm_and_nearest():
    cand = torch.tensor([[[0.0, 0.0, 0.0], [0.10, 0.0, 0.0]]]).expand(5, 2, 3)
    pred = torch.tensor([[0.02, 0.0, 0.0],    # 2 cm from candidate 0, 8 cm from 1
                         [0.04, 0.0, 0.0],    # 4 cm: too far
                         [0.0, 0.029, 0.0],   # 2.9 cm
                         [0.08, 0.0, 0.0],    # at the other candidate
                         [float("nan"), 0.0, 0.0]])
    got = selection_hits(pred, cand, torch.zeros(5, dtype=torch.int64))
    assert got.tolist() == [True, False, True, False, False]
    assert selection_hits(pred, cand, torch.ones(5, dtype=torch.int64)).tolist() == [False, False, False, True, False]
    # nearer to another candidate that is itself within 3 cm of the prediction: not selected
    close = torch.tensor([[[0.0, 0.0, 0.0], [0.05, 0.0, 0.0]]])
    assert not bool(selection_hits(torch.tensor([[0.028, 0.0, 0.0]]), close, torch.tensor([0]))[0])
    # a candidate within 3 cm of the instructed one is the same place, not a competitor
    same = torch.tensor([[[0.0, 0.0, 0.0], [0.01, 0.0, 0.0]]])
    assert bool(selection_hits(torch.tensor([[0.012, 0.0, 0.0]]), same, torch.tensor([0]))[0])
    # no candidate for the index (NaN, or negative index): never selected
    missing = torch.tensor([[[0.0, 0.0, 0.0], [float("nan")] * 3]])
    assert not bool(selection_hits(torch.zeros(1, 3), missing, torch.tensor([1]))[0])
    assert not bool(selection_hits(torch.zeros(1, 3), missing, torch.tensor([-1]))[0])


def test_rotation_bin_distance_wraps_around_at_72():
    a = torch.tensor([71, 0, 35, 10])
    b = torch.tensor([0, 71, 37, 10])
    assert bin_distance(a, b, 72).tolist() == [1, 1, 2, 0]


# ----------------------------------------------------------------------------- the expert scores itself
def _keyframe_rows(targets: np.ndarray, candidates: np.ndarray, variation: int) -> TensorDict:
    t = torch.as_tensor(targets, dtype=torch.float32)
    cand = torch.as_tensor(candidates, dtype=torch.float32).clone()
    cand[:, variation] = t[:, :3]
    n = t.shape[0]
    return TensorDict({K.TARGET_TRANS: t[:, :3], K.TARGET_ROT: quaternion_to_bins(t[:, 3:7], 72),
                       K.TARGET_OPEN: (t[:, 7] > 0.5).long(), K.TARGET_COLLISION: (t[:, 8] > 0.5).long(),
                       K.VARIATION: torch.full((n,), variation), K.KEYFRAME_INDEX: torch.arange(n), CANDIDATE_TRANS: cand},
                      batch_size=[n])


def test_expert_keyframes_score_full_selection_and_the_other_variations_targets_none():
    """The scripted expert of LiftCylinder (real simulator, physics only): its own keyframes as predictions
    select 100 % at 0 cm; the keyframes it would use for the other cylinder select 0 % (and are 'wrong target')."""
    from dnact_rl.data.collect import expert_candidates, keyframe_targets, run_expert_episode
    from envs.simulator import KeyframeSimulator

    cfg = make_config("smoke")
    sim = KeyframeSimulator("DNAct-LiftCylinder-v0", cfg.env, render=False)
    try:
        run = run_expert_episode(sim, seed=3, variation=1, max_keyframes=6)
        assert run.success, run.error
        samples, _, targets = keyframe_targets(run.steps, cfg.demos.velocity_threshold, cfg.demos.stopped_buffer, "commanded")
        cand = expert_candidates(sim, run.steps["state"][samples], num_variations=2)
        assert sim.variation == 1, "expert_candidates must restore the env's variation"
    finally:
        sim.close()
    assert cand.shape == (len(samples), 2, 3) and np.isfinite(cand).all()
    # replaying the stored states reproduces the executed targets for the episode's own variation
    np.testing.assert_allclose(cand[:, 1], targets[:, :3], atol=5e-3)
    # a store without cached candidates gets the same ones replayed from a fresh reset (what `dnact diagnose` does)
    from dnact_rl.diagnose import simulate_candidates

    raw = {"keyframes.frame": torch.as_tensor(samples), "steps.state": torch.as_tensor(run.steps["state"])}
    again = simulate_candidates("DNAct-LiftCylinder-v0", [{"seed": 3, "variation": 1}], [raw], cfg)
    np.testing.assert_allclose(again[0], cand, atol=1e-4)
    data = _keyframe_rows(targets, cand, variation=1)

    own = keyframe_metrics(torch.as_tensor(targets), data, 72)
    assert own["selection"].tolist() == [1.0] * len(samples)
    assert float(own["trans_err_cm"].abs().max()) < 1e-4
    for name in ("rot_exact", "rot_within1", "yaw_exact", "open_acc", "collision_acc"):
        assert own[name].mean() == 1.0, name
    assert float(own["rot_err_deg"].max()) < 5.0  # the expert's rotation vs its own 5-degree bins
    assert own["wrong_target"].sum() == 0

    wrong = torch.as_tensor(targets).clone()
    wrong[:, :3] = torch.as_tensor(cand[:, 0])
    other = keyframe_metrics(wrong, data, 72)
    assert other["selection"].sum() == 0
    assert other["wrong_target"].tolist() == [1.0] * len(samples)
    assert float(other["trans_err_cm"].min()) > 3.0

    rows = summarise("heldout", ["DNAct-LiftCylinder-v0"] * len(samples), data[K.KEYFRAME_INDEX], own)
    metrics = metric_dict(rows)
    assert metrics["diag/heldout/selection/LiftCylinder/k0"] == 1.0
    assert metrics["diag/heldout/selection/all/all"] == 1.0


# ----------------------------------------------------------------------------- language selects in a toy policy
_COLOURS = torch.tensor([[230, 30, 30], [30, 30, 230]], dtype=torch.uint8)


def toy_dataset(cfg, n: int, seed: int, lang: torch.Tensor, image: int = 32) -> TensorDict:
    """A red and a blue blob on a grey table at random places ≥ 15 cm apart; variation v (instruction
    ``lang[v]``) targets blob v, so only the instruction tells which one. One keyframe per scene, with
    both blobs as candidates."""
    g = torch.Generator().manual_seed(seed)
    pool = cfg.pointnext.num_points * cfg.train.point_pool
    rows = []
    for i in range(n):
        v = i % 2
        while True:
            xy = torch.rand(2, 2, generator=g) * torch.tensor([0.3, 0.5]) + torch.tensor([-0.15, -0.25])
            if float((xy[0] - xy[1]).norm()) > 0.15:
                break
        pm = torch.zeros(1, image, image, 3)
        pm[0, ..., 0] = torch.rand(image, image, generator=g) * 0.5 - 0.25
        pm[0, ..., 1] = torch.rand(image, image, generator=g) * 0.7 - 0.35
        rgb = torch.full((1, image, image, 3), 128, dtype=torch.uint8)
        u = torch.rand(image, image, generator=g)
        for o, m in enumerate((u < 0.15, (u >= 0.15) & (u < 0.3))):
            k = int(m.sum())
            pm[0][m] = torch.cat([xy[o] + 0.04 * (torch.rand(k, 2, generator=g) - 0.5), 0.04 * torch.rand(k, 1, generator=g)], -1)
            rgb[0][m] = _COLOURS[o]
        mask = torch.ones(1, image, image, dtype=torch.bool)
        cand = torch.cat([xy, torch.full((2, 1), 0.02)], -1)
        bins = torch.tensor([0, 36, 36])
        action = torch.cat([cand[v], bins_to_quaternion(bins, 72), torch.tensor([1.0, 0.0])])
        pts, cols = sample_points(pm, mask, rgb, pool, torch.Generator().manual_seed(seed * 10_000 + i))
        rows.append(TensorDict({
            K.POINT_MAP: pm, K.POINT_MASK: mask, K.RGB: rgb, K.POINTS: pts, K.POINT_RGB: cols, K.PROPRIO: torch.zeros(18),
            K.LANG_EMB: lang[v], K.TASK_ID: torch.tensor(0), K.VARIATION: torch.tensor(v), K.KEYFRAME_INDEX: torch.tensor(0),
            K.ACTION: action, K.TARGET_TRANS: cand[v], K.TARGET_ROT: bins, K.TARGET_OPEN: torch.tensor(1),
            K.TARGET_COLLISION: torch.tensor(0), K.ACTION_SEQ: action_sequences(action[None], cfg.demos.action_seq_len, cfg.env.bounds)[0],
            CANDIDATE_TRANS: cand}, batch_size=[]))
    return torch.stack(rows)


def test_swapping_the_instruction_of_a_trained_toy_policy_moves_its_selection(tmp_path, one_thread):
    from dnact_rl.train import load_model, train_policy

    steps = 200
    cfg = make_config("smoke", **{"variant.use_pretrained_encoder": False, "variant.use_diffusion": False,
                                  "train.iterations": steps, "train.checkpoint_every": steps, "train.batch_size": 16,
                                  "train.lr_schedule": "constant", "train.buffer_storage": "memory", "train.log_every": 50})
    lang = torch.nn.functional.normalize(torch.randn(2, cfg.features.language_embed_dim, generator=torch.Generator().manual_seed(0)), dim=-1)
    res = train_policy(cfg, toy_dataset(cfg, 32, seed=1, lang=lang), tmp_path, progress=False)
    model, encoder, ck_cfg = load_model(res.checkpoint)
    heldout = toy_dataset(cfg, 20, seed=2, lang=lang)  # scenes the policy never saw
    tasks = ["Toy-v0"] * heldout.shape[0]
    scores = keyframe_metrics(predict_actions(model, encoder, ck_cfg, heldout), heldout, 72)
    swapped, lang_keys = swap_variations(heldout, tasks)
    assert swapped.tolist() == [1 - v for v in heldout[K.VARIATION].tolist()]
    moved = heldout.clone(False)
    moved.set(K.LANG_EMB, lang_keys[K.LANG_EMB])
    swap = swap_metrics(predict_actions(model, encoder, ck_cfg, moved), heldout, swapped)
    assert float(scores["selection"].mean()) >= 0.8, scores
    assert float(swap["swap_selection"].mean()) >= 0.8, swap  # the other instruction moves it to the other blob
    assert float(swap["swap_stayed"].mean()) <= 0.2, swap


# ----------------------------------------------------------------------------- CLI on a stored dataset
def _write_store(root: Path, seeds: range, tasks=(("Synthetic-A-v0", 0), ("Synthetic-B-v0", 1))) -> Path:
    """Synthetic episodes (tests/storage/synthetic_demos.py), two variations per task, with cached
    candidates: the other variation's target 20 cm along x."""
    import sys

    sys.path.insert(0, str(TESTS / "storage"))
    from synthetic_demos import synthetic_episode

    from dnact_rl.data.collect import CANDIDATES_EXTRA
    from storage.demo_store import DemoStore

    store = DemoStore(root)
    for env_id, task_id in tasks:
        for seed in seeds:
            v = seed % 2
            ep = synthetic_episode(env_id, seed=seed, task_id=task_id, variation=v)
            target = ep["keyframes"][K.ACTION][:, :3]
            cand = np.stack([target + [0.2 * (u - v), 0.0, 0.0] for u in range(2)], axis=1).astype(np.float32)
            store.write_episode(ep["episode_id"], ep["meta"], ep["steps"], ep["keyframes"], extra={CANDIDATES_EXTRA: cand})
    return root


@pytest.fixture(scope="module")
def small_checkpoint(tmp_path_factory):
    import sys

    sys.path.insert(0, str(TESTS))
    from test_train import synthetic_dataset

    from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
    from dnact_rl.train import train_policy

    cfg = make_config("smoke", **{"train.iterations": 2, "train.checkpoint_every": 2, "train.buffer_storage": "memory"})
    out = tmp_path_factory.mktemp("ckpt")
    return train_policy(cfg, synthetic_dataset(cfg), out, encoder=VoxelUNet3D(cfg.encoder), progress=False).checkpoint


def test_cli_prints_the_table_and_writes_csv_and_png_for_fit_and_heldout(tmp_path, small_checkpoint, capsys):
    from dnact_rl.cli import main

    fit = _write_store(tmp_path / "collect" / "store", range(0, 2))
    _write_store(tmp_path / "collect" / "holdout", range(5000, 5002))
    out = tmp_path / "diag"
    rc = main(["diagnose", "--checkpoint", str(small_checkpoint), "--demos", str(fit.parent), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "heldout" in text and "fit" in text and "select" in text
    rows = list(csv.DictReader((out / "diagnosis.csv").open()))
    cells = {(r["split"], r["task"], r["keyframe"]) for r in rows}
    assert ("heldout", "Synthetic-A-v0", "0") in cells and ("fit", "all", "all") in cells
    assert all(r["swap_n"] != "0" for r in rows if r["keyframe"] != "all"), "every sample has another variation to swap to"
    assert (out / "diagnosis.png").stat().st_size > 0
    from dnact_rl.diagnose import read_csv

    assert [(r["split"], r["task"], r["keyframe"], r["n"]) for r in read_csv(out / "diagnosis.csv")] == \
        [(r["split"], r["task"], r["keyframe"], int(r["n"])) for r in rows]

    rc = main(["diagnose", "--checkpoint", str(small_checkpoint), "--demos", str(fit), "--tasks", "Synthetic-B-v0",
               "--out", str(tmp_path / "d2"), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["samples"] == {"fit": 6} and {r["task"] for r in doc["rows"]} == {"Synthetic-B-v0", "all"}


def test_cli_rollouts_play_suite_episodes_with_the_expert_shadowing(tmp_path, small_checkpoint, capsys):
    """``--rollouts`` without ``--demos``: the checkpoint's policy in the suite env, one summary row per task."""
    from dnact_rl.cli import main

    out = tmp_path / "shadow"
    rc = main(["diagnose", "--checkpoint", str(small_checkpoint), "--rollouts", "1", "--tasks", "DNAct-TurnTap-v0",
               "--seeds", "0", "--out", str(out), "--no-progress", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and "rows" not in doc  # no stored keyframes were scored
    (row,) = doc["rollouts"]["rows"]
    assert row["task"] == "DNAct-TurnTap-v0" and row["episodes"] == 1
    assert row["on_path"] + sum(sum(k.values()) for k in row["first_off"].values()) == 1
    assert {"csv", "png", "md"} <= set(doc["rollouts"]["files"]) and (out / "rollouts.png").stat().st_size > 0
    assert (out / "rollouts.md").read_text().count("TurnTap") == 1


def test_train_stage_diagnostic_logs_heldout_metrics_and_the_png_to_its_run(tmp_path, small_checkpoint):
    from dnact_rl.pipeline import DIAGNOSE, HOLDOUT, diagnose_final
    from dnact_rl.tracking import MemoryLogger

    stage = tmp_path / "collect"
    _write_store(stage / "store", range(0, 2))
    _write_store(stage / HOLDOUT, range(5000, 5002))
    logger = MemoryLogger()
    res = diagnose_final(small_checkpoint, stage, tmp_path / "train" / DIAGNOSE, logger=logger)
    assert {r["split"] for r in res.rows} == {"fit", "heldout"}
    names = {k for _, m in logger.metrics for k in m}
    assert "diag/heldout/selection/Synthetic-A-v0/k0" in names and "diag/fit/trans_err_cm/all/all" in names
    assert res.files["png"].parent == tmp_path / "train" / DIAGNOSE
    assert [(p.name, where) for p, where in logger.artifacts] == [("diagnosis.csv", "diagnose"), ("diagnosis.png", "diagnose")]


# ----------------------------------------------------------------------------- held-out demos in the pipeline
def test_holdout_seeds_never_overlap_training_or_evaluation_seeds():
    cfg = make_config("tiny")
    assert cfg.demos.holdout_per_task == 10 and make_config("paper").demos.holdout_per_task == 10
    attempts = 1 + cfg.demos.max_attempts_factor
    assert cfg.demos.holdout_seed_offset >= cfg.demos.seed_offset + cfg.demos.demos_per_task * attempts
    assert cfg.demos.holdout_seed_offset + cfg.demos.holdout_per_task * attempts <= cfg.eval.seed_base
    with pytest.raises(ConfigError, match="demos.holdout_seed_offset"):
        make_config("tiny", **{"demos.holdout_seed_offset": 50})
    with pytest.raises(ConfigError, match="demos.holdout_seed_offset"):
        make_config("tiny", **{"demos.holdout_seed_offset": 9_990})
    with pytest.raises(ConfigError, match="demos.holdout_per_task"):
        make_config("tiny", **{"demos.holdout_per_task": -1})


def test_collect_stage_units_put_heldout_demos_in_their_own_store_and_seed_range(tmp_path):
    from dnact_rl.pipeline import HOLDOUT, collect_units, pretrain_demos_config

    cfg = make_config("tiny", **{"pretrain.tasks": ("DNAct-OpenDoor-v0",)})
    units = collect_units(cfg, tmp_path)
    train = [u for u in units if Path(u["store"]).name == "store"]
    held = [u for u in units if Path(u["store"]).name == HOLDOUT]
    assert {u["task"] for u in train} == set(cfg.demos.tasks)  # the pretraining-only tasks have a stage of their own
    assert {u["task"] for u in held} == set(cfg.demos.tasks)  # only the tasks the policy is trained on
    others = collect_units(pretrain_demos_config(cfg), tmp_path / "other")
    assert [(Path(u["store"]).name, u["task"]) for u in others] == [("store", "DNAct-OpenDoor-v0")]  # no held-out demos
    assert all(u["seed_offset"] == 5_000 and u["demos_per_task"] == 10 for u in held)
    assert all("seed_offset" not in u for u in train)
    none = collect_units(cfg.replace(**{"demos.holdout_per_task": 0}), tmp_path)
    assert [(u["store"], u["task"]) for u in none] == [(u["store"], u["task"]) for u in train]
