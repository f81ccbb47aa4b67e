"""KeyframeSimulator: keyframes reach their poses, the arm settles, the gripper acts last, records replay."""
from __future__ import annotations

import math

import numpy as np
import pytest

from dnact_rl import keys
from dnact_rl.config import EnvConfig
from dnact_rl.geometry import top_down_quat
from envs.base import keyframe
from dnact_rl.geometry import quat_multiply

SLIDE_BLOCK = "DNAct-SlideBlock-v0"
pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def sim():
    from envs.simulator import KeyframeSimulator

    s = KeyframeSimulator(SLIDE_BLOCK, EnvConfig(camera_names=("front",), image_size=32), render=False)
    yield s
    s.close()


def test_reachable_keyframes_end_within_tolerance(sim):
    sim.reset(seed=1, variation=0)
    rng = np.random.default_rng(0)
    for _ in range(4):
        pos = rng.uniform([-0.15, -0.2, 0.15], [0.15, 0.2, 0.35])
        tilt = rng.uniform(-0.3, 0.3)
        quat = quat_multiply(top_down_quat(rng.uniform(-1.2, 1.2)), [math.cos(tilt / 2), math.sin(tilt / 2), 0, 0])
        r = sim.execute_keyframe(keyframe(pos, quat, 1, 0))
        assert not r.planner_failed, r.error
        assert r.reached
        assert r.position_error < 0.01, r.position_error
        assert r.rotation_error < math.radians(5), math.degrees(r.rotation_error)
        tcp = sim.robot_state()["tcp_pose"]
        assert np.linalg.norm(tcp[:3] - pos) < 0.01


def test_arm_settles_before_gripper_acts_and_gripper_stops(sim):
    sim.reset(seed=1, variation=0)
    r = sim.execute_keyframe(keyframe([0.0, 0.15, 0.2], top_down_quat(0.0), 0, 0), record=True)
    assert r.reached, r.error
    assert r.control_steps == len(r.steps)
    opens = np.array([s["gripper_open"] for s in r.steps])
    first_closed = int(np.argmax(opens == 0))
    assert opens[0] == 1 and opens[-1] == 0 and first_closed > 0
    assert np.all(opens[first_closed:] == 0)  # one switch, at the end of the motion
    qvel = np.array([s["qvel"] for s in r.steps])
    # the arm had stopped (keyframe-extraction threshold 0.1 rad/s) right before the gripper command
    assert np.abs(qvel[first_closed - 1, :7]).max() < 0.1
    assert np.abs(qvel[-1, :7]).max() < 0.1
    fingers = np.array([s["qpos"][7:] for s in r.steps])
    assert np.abs(fingers[-1] - fingers[-2]).max() < 1e-4  # fingers stopped moving
    from envs.simulator import GRIPPER_MAX_STEPS

    assert len(r.steps) - first_closed < GRIPPER_MAX_STEPS  # stopped early, not by the step cap
    assert r.steps[-1]["qpos"][7:].max() < 0.005  # fingers closed (nothing between them)
    assert sim.proprio()[7] == 0.0
    # every record has the fields the demo store needs
    for k, shape in {"qpos": (9,), "qvel": (9,), "tcp_pose": (7,), "action": (8,)}.items():
        assert r.steps[0][k].shape == shape
    assert r.steps[0]["state"].ndim == 1


def test_recorded_states_replay_to_the_recorded_robot_state(sim):
    sim.reset(seed=2, variation=1)
    r = sim.execute_keyframe(keyframe([0.05, -0.1, 0.25], top_down_quat(0.3), 1, 0), record=True)
    assert r.reached, r.error
    for i in (0, len(r.steps) // 2, len(r.steps) - 1):
        sim.set_state(r.steps[i]["state"])
        np.testing.assert_allclose(sim.robot_state()["qpos"], r.steps[i]["qpos"], atol=1e-5)
        np.testing.assert_allclose(sim.robot_state()["tcp_pose"][:3], r.steps[i]["tcp_pose"][:3], atol=1e-4)


def test_reset_is_deterministic_and_observe_without_render_skips_cameras(sim):
    o1 = sim.reset(seed=5, variation=2)
    s1 = sim.get_state()
    sim.execute_keyframe(keyframe([0.0, 0.1, 0.3], top_down_quat(0.0), 1, 0))
    o2 = sim.reset(seed=5, variation=2)
    np.testing.assert_allclose(sim.get_state(), s1, atol=1e-6)
    assert o1["instruction"] == o2["instruction"] == "slide the block to the blue target"
    assert set(o1) == {keys.PROPRIO, "instruction"}
    assert sim.keyframe_index == 0 and o1[keys.PROPRIO][17] == 0.0
    assert sim.variation == 2


def test_expert_keyframes_solve_slide_block(sim):
    sim.reset(seed=7, variation=3)
    results = [sim.execute_keyframe(a) for a in sim.unwrapped.expert_keyframes()]
    assert all(not r.planner_failed for r in results), [r.error for r in results]
    assert sim.success()
    assert sim.keyframe_index == len(results)


def test_unknown_task_lists_the_suite():
    from envs.simulator import KeyframeSimulator

    with pytest.raises(KeyError, match="DNAct-SlideBlock-v0"):
        KeyframeSimulator("DNAct-NoSuchTask-v0")
