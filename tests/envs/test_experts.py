"""The scripted experts solve their tasks when KeyframeSimulator (IK + RRT-Connect) executes them."""
from __future__ import annotations

import numpy as np
import pytest

from dnact_rl.config import EnvConfig
from envs.tasks import GENERALIZATION, TASKS

ALL_TASKS = {**TASKS, **GENERALIZATION}
CONFIG = EnvConfig(camera_names=("front",), image_size=32)


def run_expert(sim, seed: int, variation: int | None = None) -> tuple[bool, int, list[str]]:
    """Reset, execute the expert's keyframes one by one; (success, keyframes, planner errors)."""
    sim.reset(seed=seed, variation=variation)
    env = sim.unwrapped
    limit = 3 * env.SPEC.expected_keyframes + 3
    n, errors = 0, []
    for action in env.expert_keyframes():
        result = sim.execute_keyframe(action)
        n += 1
        if result.planner_failed:
            errors.append(f"keyframe {n}: {result.error}")
        assert n <= limit, f"{env.SPEC.env_id}: expert did not stop after {limit} keyframes"
    return sim.success(), n, errors


@pytest.fixture(scope="module")
def simulators():
    from envs.simulator import KeyframeSimulator

    made: dict[str, KeyframeSimulator] = {}

    def get(env_id: str) -> KeyframeSimulator:
        if env_id not in made:
            made[env_id] = KeyframeSimulator(env_id, CONFIG, render=False)
        return made[env_id]

    yield get
    for sim in made.values():
        sim.close()


@pytest.mark.parametrize("env_id", ["DNAct-TurnTap-v0", "DNAct-SlideBlock-v0"])
def test_short_experts_succeed(simulators, env_id):
    sim = simulators(env_id)
    for variation in range(sim.unwrapped.SPEC.num_variations if env_id == "DNAct-TurnTap-v0" else 1):
        ok, n, errors = run_expert(sim, seed=100 + variation, variation=variation)
        assert ok, f"{env_id} variation {variation}: expert failed after {n} keyframes; planner errors: {errors}"


def test_open_fridge_expert_opens_the_door_in_its_expected_keyframes(simulators):
    """Seed 5005 brings the Panda's wrist (joint 6) nearest its limit of the demo and held-out seeds (0..24, 5000..5009)."""
    sim = simulators("DNAct-OpenFridge-v0")
    for seed in (0, 5005):
        ok, n, errors = run_expert(sim, seed)
        assert ok and not errors and n == sim.unwrapped.SPEC.expected_keyframes, f"seed {seed}: success {ok}, {n} keyframes, planner errors: {errors}"


def test_sweep_to_dustpan_expert_sweeps_all_the_dirt_onto_the_named_dustpan(simulators):
    sim = simulators("DNAct-SweepToDustpan-v0")
    for seed, variation in ((0, 0), (1, 1)):
        ok, n, errors = run_expert(sim, seed=seed, variation=variation)
        info = sim.unwrapped.evaluate()
        assert ok and not errors and n == sim.unwrapped.SPEC.expected_keyframes, (
            f"seed {seed} variation {variation}: success {ok}, {n} keyframes, {int(info['in_named'])} particles in the named pan, planner errors: {errors}")


def test_push_button_expert_presses_the_named_button_in_its_expected_keyframes(simulators):
    sim = simulators("DNAct-PushButton-v0")
    env = sim.unwrapped
    for seed in (0, 1, 2, 3):
        ok, n, errors = run_expert(sim, seed)
        depths = env.press_depths()[0].numpy()
        assert ok and not errors and n == env.SPEC.expected_keyframes, (
            f"seed {seed} ({sim.instruction}): success {ok}, {n} keyframes, depths {depths}, planner errors: {errors}")
        assert depths[env.named_button()] > env.pressed_depth and np.delete(depths, env.named_button()).max() < 1e-3


@pytest.mark.parametrize("dz", [-0.006, 0.004])
def test_push_button_press_tolerates_a_keyframe_a_few_mm_off(simulators, dz):
    """A policy's press is millimetres off: ``dz`` m below, the cap's lower stop (10 mm above the housing) takes the
    push, not the housing (an IK collision); above, the cap still goes down past the success depth."""
    sim = simulators("DNAct-PushButton-v0")
    for seed in (10, 11):
        sim.reset(seed=seed)
        keyframes = [np.array(k, dtype=np.float64) for k in sim.unwrapped.expert_keyframes()]
        keyframes[1][2] += dz
        errors = [r.error for r in map(sim.execute_keyframe, keyframes) if r.planner_failed]
        assert sim.success() and not errors, f"seed {seed}: not pressed; planner errors: {errors}"


def test_pressing_another_button_than_the_named_one_is_not_success(simulators):
    """The expert's press aimed at each other button, executed: that button goes down, the task stays unsolved."""
    sim = simulators("DNAct-PushButton-v0")
    env = sim.unwrapped
    for seed in (4, 5):
        sim.reset(seed=seed)
        for wrong in [i for i in range(env.num_buttons) if i != env.named_button()]:
            sim.reset(seed=seed)
            errors = [r.error for r in map(sim.execute_keyframe, env.press_keyframes(wrong)) if r.planner_failed]
            depths = env.press_depths()[0].numpy()
            assert not errors and depths[wrong] > env.pressed_depth, (seed, wrong, depths, errors)
            assert not sim.success() and depths[env.named_button()] < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("env_id", sorted(ALL_TASKS))
def test_expert_succeeds_on_two_seeds(simulators, env_id):
    sim = simulators(env_id)
    for seed in (0, 1):
        ok, n, errors = run_expert(sim, seed)
        assert ok, f"{env_id} seed {seed} (variation {sim.variation}): expert failed after {n} keyframes; planner errors: {errors}"


def _push_start(env) -> np.ndarray:
    """SlideBlock's push start: its expert's first keyframe."""
    return next(iter(env.expert_keyframes()))


def test_expert_reads_the_current_state():
    """SlideBlock's push start follows the block when it is moved before the expert starts."""
    env = TASKS["DNAct-SlideBlock-v0"](obs_mode="none", camera_names=("front",), image_size=32)
    try:
        env.reset(seed=3, options={"variation": 0})
        first = _push_start(env)
        p, q = env.actor_pose(env.block)
        env.set_actor_pose(env.block, p + np.array([0.03, -0.02, 0.0]), q)
        moved = _push_start(env)
        np.testing.assert_allclose(moved[:2] - first[:2], [0.03, -0.02], atol=0.02)
        assert not np.allclose(moved[:2], first[:2], atol=1e-3)
    finally:
        env.close()


@pytest.mark.parametrize("drop", [0.004])
def test_turn_tap_turn_tolerates_a_grasp_a_few_mm_low(simulators, drop):
    """A policy's grasp is millimetres off: with the grasp and the turn ``drop`` m below the expert's, the handle
    still turns (grasping the bar at its centre, 3 mm low put the fingertips beside the stem and every turn's IK
    goal collided with the tap's base)."""
    sim = simulators("DNAct-TurnTap-v0")
    for variation in (0, 1):
        sim.reset(seed=200 + variation, variation=variation)
        keyframes = [np.array(k, dtype=np.float64) for k in sim.unwrapped.expert_keyframes()]
        assert len(keyframes) == 3
        for k in keyframes[1:]:
            k[2] -= drop
        errors = [r.error for r in map(sim.execute_keyframe, keyframes) if r.planner_failed]
        assert sim.success() and not errors, f"variation {variation}: handle not turned; planner errors: {errors}"
