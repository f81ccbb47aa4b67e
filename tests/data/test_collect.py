"""Expert demo collection on the real simulator: resume without duplicates or partial episodes,
keyframes that match the expert, stored observations that match live ones, replayable demos."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnact_rl import keys
from dnact_rl.config import make_config
from dnact_rl.geometry import quaternion_angle

FAST_TASK = "DNAct-SlideBlock-v0"


def _cfg(n: int):
    return make_config("smoke", **{"demos.demos_per_task": n})


def test_interrupted_collection_resumes_without_duplicates_or_partial_episodes(tmp_path, monkeypatch):
    import safetensors.torch as st

    from dnact_rl.data.collect import collect_demos, keyframe_targets
    from storage.demo_store import DemoStore

    out = tmp_path / "demos"
    real = st.save_file
    calls = {"n": 0}

    def dies_on_second_write(tensors, filename, metadata=None):
        calls["n"] += 1
        if calls["n"] == 2:
            with open(filename, "wb") as f:
                f.write(b"\x00" * 64)  # half-written, then the process is interrupted
            raise KeyboardInterrupt
        return real(tensors, filename, metadata=metadata)

    monkeypatch.setattr(st, "save_file", dies_on_second_write)
    with pytest.raises(KeyboardInterrupt):
        collect_demos(_cfg(2), out, tasks=[FAST_TASK], progress=False)
    monkeypatch.setattr(st, "save_file", real)
    store = DemoStore(out)
    assert store.episode_ids() == [f"{FAST_TASK}/seed000000"]
    assert not [p for p in out.rglob("*.tmp")]
    assert store.verify() == {}

    report = collect_demos(_cfg(2), out, tasks=[FAST_TASK], progress=False)
    stats = report.tasks[FAST_TASK]
    assert (stats.existing, stats.collected) == (1, 1)
    assert store.episode_ids() == [f"{FAST_TASK}/seed000000", f"{FAST_TASK}/seed000001"]
    again = collect_demos(_cfg(2), out, tasks=[FAST_TASK], progress=False).tasks[FAST_TASK]
    assert (again.existing, again.collected, again.failed) == (2, 0, 0)

    # what was stored: one keyframe per expert keyframe, near the commanded poses, same flags,
    # spread over the variations, and replay information
    for eid, variation in zip(store.episode_ids(), (0, 1)):
        ep = store.load_episode(eid)
        assert ep.meta["variation"] == variation and ep.meta["seed"] == variation
        assert ep.meta["instruction"] and ep.meta["env_kwargs"]["camera_names"] == ["front", "wrist"]
        targets, expert = ep.keyframes[keys.ACTION].numpy(), ep.extra["expert_actions"].numpy()
        assert targets.shape == expert.shape  # one extracted keyframe per expert keyframe
        assert np.allclose(targets[:, :3], expert[:, :3]) and quaternion_angle(targets[:, 3:7], expert[:, 3:7]).max() < 1e-3
        assert np.array_equal(targets[:, 7:], expert[:, 7:])
        # the extracted keyframe frames are where the arm reached the expert's poses
        _, _, measured = keyframe_targets({k: v.numpy() for k, v in ep.steps.items()}, target_pose="measured")
        assert np.linalg.norm(measured[:, :3] - expert[:, :3], axis=1).max() < 0.01
        assert quaternion_angle(measured[:, 3:7], expert[:, 3:7]).max() < 2.0
        assert np.array_equal(measured[:, 7:], expert[:, 7:])
        assert ep.keyframes[keys.RGB].shape[1:] == (2, 32, 32, 3)
        assert ep.keyframes[keys.POINT_MASK].any(dim=(1, 2, 3)).all()


@pytest.mark.slow
def test_stored_observation_matches_the_live_one(tmp_path):
    from dnact_rl.data.collect import collect_demos
    from envs.simulator import KeyframeSimulator
    from storage.demo_store import DemoStore

    cfg = _cfg(1)
    collect_demos(cfg, tmp_path, tasks=[FAST_TASK], progress=False)
    store = DemoStore(tmp_path)
    ep = store.load_episode(store.episode_ids()[0])
    sim = KeyframeSimulator(FAST_TASK, cfg.env, render=True)
    try:
        sim.reset(seed=ep.meta["seed"], variation=ep.meta["variation"])
        live = sim.observe()
        first = ep.keyframes[0]
        # frame 0 is the reset state: the same images and the point cloud derived on load equals the live one
        assert np.array_equal(first[keys.RGB].numpy(), live[keys.RGB])
        assert np.allclose(first[keys.DEPTH].numpy(), live[keys.DEPTH])
        assert np.array_equal(first[keys.POINT_MASK].numpy(), live[keys.POINT_MASK])
        assert np.allclose(first[keys.POINT_MAP].numpy(), live[keys.POINT_MAP], atol=1e-5)
        assert np.allclose(first[keys.PROPRIO].numpy(), live[keys.PROPRIO], atol=1e-5)
        # the recorded per-step controller commands replay to the recorded final state and success
        for a in ep.steps["action"].numpy()[1:]:
            sim.unwrapped.step(a)
        assert sim.success()
        assert np.abs(sim.get_state() - ep.steps["state"][-1].numpy()).max() < 1e-3
    finally:
        sim.close()


def _all_tasks() -> list[str]:
    import envs

    return envs.list_tasks()


@pytest.mark.slow
@pytest.mark.parametrize("task", _all_tasks())
def test_demo_of_every_task_replays_to_success(tmp_path, task):
    from dnact_rl.data.collect import collect_demos, keyframe_targets
    from envs.simulator import KeyframeSimulator
    from storage.demo_store import DemoStore

    cfg = _cfg(1).replace(**{"demos.max_attempts_factor": 6})
    report = collect_demos(cfg, tmp_path, tasks=[task], progress=False)
    assert report.tasks[task].collected == 1, report.tasks[task]
    store = DemoStore(tmp_path)
    ep = store.load_episode(store.episode_ids(task)[0])
    targets, expert = ep.keyframes[keys.ACTION].numpy(), ep.extra["expert_actions"].numpy()
    assert targets.shape == expert.shape, (ep.meta["keyframe_frames"], len(expert))
    assert np.array_equal(targets[:, 7:], expert[:, 7:])
    # measured TCP poses at the keyframes: within 2.5 cm of the commanded ones even where contact
    # (drawer, door) holds the hand back
    _, _, measured = keyframe_targets({k: v.numpy() for k, v in ep.steps.items()}, target_pose="measured")
    assert np.linalg.norm(measured[:, :3] - expert[:, :3], axis=1).max() < 0.025
    sim = KeyframeSimulator(task, cfg.env, render=False)
    try:
        sim.reset(seed=ep.meta["seed"], variation=ep.meta["variation"])
        for a in ep.steps["action"].numpy()[1:]:
            sim.unwrapped.step(a)
        assert sim.success()
    finally:
        sim.close()
