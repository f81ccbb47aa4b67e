"""Import of a ManiSkill trajectory file written by ManiSkill's own RecordEpisode + motion-planning solution."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dnact_rl import keys
from dnact_rl.config import make_config


def _record_pickcube(out_dir, num: int = 1):
    """PickCube-v1 solved by ManiSkill's motion planner, recorded by RecordEpisode (as panda/run.py does)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401
    from mani_skill.examples.motionplanning.panda.solutions import solvePickCube
    from mani_skill.utils.wrappers.record import RecordEpisode

    env = gym.make("PickCube-v1", obs_mode="none", control_mode="pd_joint_pos", render_mode="rgb_array", sim_backend="physx_cpu")
    env = RecordEpisode(env, output_dir=str(out_dir), trajectory_name="pickcube", save_video=False,
                        source_type="motionplanning", source_desc="ManiSkill motion planning solution", record_reward=False,
                        save_on_reset=False)
    for seed in range(num):
        res = solvePickCube(env, seed=seed, debug=False, vis=False)
        assert res != -1 and res[-1]["success"].item()
        env.flush_trajectory()
    env.close()
    return out_dir / "pickcube.h5"


@pytest.fixture(scope="module")
def pickcube_h5(tmp_path_factory):
    return _record_pickcube(tmp_path_factory.mktemp("ms"))


def test_maniskill_trajectory_imports(pickcube_h5, tmp_path):
    from storage.demo_store import DemoStore
    from dnact_rl.data.maniskill_import import import_maniskill_trajectories

    cfg = make_config("smoke")
    report = import_maniskill_trajectories(pickcube_h5, tmp_path / "demos", cfg, progress=False)
    assert report.imported == ["PickCube-v1/maniskill-pickcube-0"]
    store = DemoStore(tmp_path / "demos")
    ep = store.load_episode(report.imported[0])
    meta = ep.meta
    assert meta["source"] == "maniskill" and meta["env_id"] == "PickCube-v1" and meta["task_id"] == -1
    assert meta["instruction"] == "pick cube" and meta["seed"] == 0
    n_actions = json.loads(pickcube_h5.with_suffix(".json").read_text())["episodes"][0]["elapsed_steps"]
    assert ep.steps.batch_size[0] == n_actions + 1
    kf = ep.keyframes
    K = kf.batch_size[0]
    assert K >= 2  # PickCube: at least reach-and-grasp, then lift to the goal
    assert kf[keys.RGB].shape == (K, 2, 32, 32, 3)
    assert kf[keys.POINT_MASK].any(dim=(1, 2, 3)).all()
    # the gripper closes once: one target is "closed" after the grasp, the first is still open
    assert kf[keys.TARGET_OPEN].tolist()[-1] == 0 and 0 in kf[keys.TARGET_OPEN].tolist()
    # the last target is the final TCP pose, which ManiSkill's success check puts at the goal
    h5 = __import__("h5py").File(pickcube_h5, "r")
    goal = np.asarray(h5["traj_0/env_states/actors/goal_site"][-1][:3])
    cube = np.asarray(h5["traj_0/env_states/actors/cube"][-1][:3])
    h5.close()
    assert np.linalg.norm(cube - goal) < 0.025
    assert np.linalg.norm(kf[keys.ACTION][-1, :3].numpy() - cube) < 0.03  # the TCP holds the cube
    # re-importing skips what is there
    again = import_maniskill_trajectories(pickcube_h5, tmp_path / "demos", cfg, progress=False)
    assert again.imported == [] and again.existing == ["PickCube-v1/maniskill-pickcube-0"]
    # and the imported episode feeds the keyframe dataset (an env outside the suite gets a task id of its own)
    import torch

    from dnact_rl.data.replay import build_keyframe_dataset

    ds = build_keyframe_dataset(tmp_path / "demos", cfg, lambda texts: torch.ones(len(texts), 4))
    assert ds.batch_size[0] == K and ds[keys.POINTS].shape[1:] == (cfg.pointnext.num_points, 3)
    assert (ds[keys.TASK_ID] >= 0).all()


def test_bad_trajectory_files_are_named(tmp_path, pickcube_h5):
    from dnact_rl.data.maniskill_import import ManiSkillImportError, import_maniskill_trajectories

    cfg = make_config("smoke")
    with pytest.raises(ManiSkillImportError, match="not found"):
        import_maniskill_trajectories(tmp_path / "nope.h5", tmp_path / "d", cfg, progress=False)
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"garbage")
    (tmp_path / "bad.json").write_text(pickcube_h5.with_suffix(".json").read_text())
    with pytest.raises(ManiSkillImportError, match="bad.h5 is not a readable HDF5 file"):
        import_maniskill_trajectories(bad, tmp_path / "d", cfg, progress=False)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ManiSkillImportError, match="not ManiSkill's format"):
        import_maniskill_trajectories(bad, tmp_path / "d", cfg, progress=False)
