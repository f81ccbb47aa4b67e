"""Motion planner: kinematics agree with the simulator, RRT-Connect avoids obstacles, the collision flag, failures,
and a plan's validity rules live in its PlanContext alone."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dnact_rl.config import EnvConfig
from dnact_rl.geometry import top_down_quat
from envs.base import DNActTaskEnv, keyframe
from dnact_rl.geometry import rotation_angle, slerp
from envs.planner import ARM_DOF, NEAR_START, PlanContext, trapezoidal_samples
from envs.spec import TaskSpec

DOWN = top_down_quat(0.0)


class PlannerSceneEnv(DNActTaskEnv):
    """Test scene: a kinematic wall (always an obstacle) and a dynamic box (an obstacle unless collisions are ignored)."""

    SPEC = TaskSpec(env_id="DNAct-PlannerScene-v0", name="planner_scene", variation_type="placement", num_variations=1,
                    language_template="move around the wall", description="planner test scene", expected_keyframes=1)
    wall_center = (0.12, 0.0, 0.13)
    wall_half = (0.05, 0.01, 0.13)
    box_center = (-0.12, -0.12, 0.03)
    box_half = 0.03

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        cls.SPEC.check_variation(variation)
        return {}

    def _load_task(self, options: dict) -> None:
        self.wall = self._build_box("wall", self.wall_half, "gray", body_type="kinematic")
        self.box = self._build_box("box", self.box_half, "red")

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        self.set_actor_pose(self.wall, self.wall_center)
        self.set_actor_pose(self.box, self.box_center)

    def evaluate(self) -> dict:
        return {"success": torch.zeros(1, dtype=torch.bool)}

    def expert_keyframes(self):
        yield from ()


@pytest.fixture(scope="module")
def sim():
    from envs.simulator import KeyframeSimulator

    s = KeyframeSimulator(PlannerSceneEnv, EnvConfig(camera_names=("front",), image_size=32), render=False)
    yield s
    s.close()


def _robot_contacts(env, other: str, movers: tuple[str, ...] = ("panda",)) -> int:
    """Contacts between the body named ``other`` and any body whose name contains one of ``movers``."""
    n = 0
    for c in env.scene.get_contacts():
        names = [b.entity.name for b in c.bodies]  # ManiSkill prefixes "scene-0-"
        if any(nm.endswith(other) for nm in names) and any(m in nm for nm in names for m in movers) and any(
                np.linalg.norm(p.impulse) > 0 or p.separation < 0 for p in c.points):
            n += 1
    return n


def _count_contacts_during(sim, other: str, fn, movers: tuple[str, ...] = ("panda",)):
    env = sim.unwrapped
    original = env.step
    hits = [0]

    def step(action):
        out = original(action)
        hits[0] += _robot_contacts(env, other, movers)
        return out

    env.step = step
    try:
        result = fn()
    finally:
        del env.step
    return result, hits[0]


def test_trapezoidal_samples_respect_speed_and_end_on_goal():
    path = np.array([[0.0, 0.0], [1.0, 0.5], [1.0, 2.0]])
    dt, v, a = 0.05, 1.0, 2.0
    traj = trapezoidal_samples(path, dt, v, a)
    np.testing.assert_allclose(traj[-1], path[-1])
    steps = np.abs(np.diff(np.vstack([path[:1], traj]), axis=0))
    assert steps.max() <= v * dt + 1e-9
    speeds = steps.max(axis=1) / dt
    assert np.all(np.diff(speeds[:5]) > -1e-9)  # accelerating at the start
    # total duration close to the trapezoid's: L / v + v / a
    length = 1.0 + 1.5
    assert abs(len(traj) * dt - (length / v + v / a)) <= dt + 1e-9
    assert trapezoidal_samples(path[:1], dt, v, a).shape == (1, 2)
    with pytest.raises(ValueError, match=r"\(M, D\)"):
        trapezoidal_samples(np.zeros(3), dt, v, a)


def test_slerp_endpoints_and_halfway():
    q1, q2 = np.array([1.0, 0, 0, 0]), np.array([math.cos(0.5), 0, 0, math.sin(0.5)])
    np.testing.assert_allclose(slerp(q1, q2, 0.0), q1, atol=1e-12)
    np.testing.assert_allclose(slerp(q1, q2, 1.0), q2, atol=1e-12)
    assert rotation_angle(slerp(q1, q2, 0.5), q1) == pytest.approx(0.5, abs=1e-9)


@pytest.mark.sim
def test_forward_kinematics_matches_simulator_tcp(sim):
    sim.reset(seed=0)
    planner = sim.planner
    planner.sync()
    rng = np.random.default_rng(0)
    robot = sim.unwrapped.agent.robot
    for _ in range(3):
        q = rng.uniform(planner.lower, planner.upper)
        full = np.concatenate([q, [0.04, 0.04]])
        robot.set_qpos(torch.as_tensor(full, dtype=torch.float32)[None])
        tcp = sim.unwrapped.agent.tcp.pose.raw_pose[0].numpy().astype(np.float64)
        fk = planner.forward_kinematics(q, np.array([0.04, 0.04]))
        assert np.linalg.norm(fk[:3] - tcp[:3]) < 1e-4
        assert rotation_angle(fk[3:], tcp[3:]) < 1e-3
    sim.reset(seed=0)


@pytest.mark.sim
def test_rrt_connect_goes_around_wall_without_touching_it(sim):
    sim.reset(seed=0)
    x, _, _ = PlannerSceneEnv.wall_center
    a = keyframe([x, 0.2, 0.08], DOWN, 1, 0)
    b = keyframe([x, -0.2, 0.08], DOWN, 1, 0)
    r = sim.execute_keyframe(a)
    assert r.reached and not r.planner_failed, r.error
    r, hits = _count_contacts_during(sim, "wall", lambda: sim.execute_keyframe(b, record=True))
    assert not r.planner_failed, r.error
    assert r.method in ("joint_interpolation", "rrt_connect")  # the straight Cartesian line crosses the wall
    assert hits == 0, f"the arm touched the wall in {hits} control steps"
    assert r.position_error < 0.01 and r.rotation_error < math.radians(5)
    # the recorded path rose above the wall top to get across
    z = np.array([s["tcp_pose"][2] for s in r.steps])
    assert z.max() > PlannerSceneEnv.wall_center[2] + PlannerSceneEnv.wall_half[2]


@pytest.mark.sim
def test_collision_flag_decides_whether_movable_objects_are_obstacles(sim):
    sim.reset(seed=0)
    bx, by, _ = PlannerSceneEnv.box_center
    start = keyframe([bx, by + 0.15, 0.035], DOWN, 1, 0)
    r = sim.execute_keyframe(start)
    assert r.reached, r.error
    goal = np.array([bx, by - 0.15, 0.035, *DOWN])
    state = sim.get_state()
    avoid = sim.planner.plan(goal, ignore_collisions=False)
    sim.set_state(state)
    allow = sim.planner.plan(goal, ignore_collisions=True)
    assert avoid.ok and allow.ok, (avoid.error, allow.error)
    assert allow.method == "linear"  # straight through the box is allowed
    assert avoid.method in ("joint_interpolation", "rrt_connect")  # the box blocks the straight line
    # the kinematic wall stays an obstacle even when collisions are ignored
    sim.planner.sync()
    assert sim.planner._obstacles["wall"].environment and not sim.planner._obstacles["box"].environment


@pytest.mark.sim
def test_unreachable_pose_is_reported_not_raised(sim):
    sim.reset(seed=0)
    q0 = sim.robot_state()["qpos"].copy()
    for target in ([1.3, 0.0, 0.3], [0.0, 0.0, -0.05]):  # out of reach; inside the table
        r = sim.execute_keyframe(keyframe(target, DOWN, 1, 0), record=True)
        assert r.planner_failed and not r.reached
        assert "IK failed" in r.error
        assert r.steps == [] and r.control_steps == 0
    np.testing.assert_allclose(sim.robot_state()["qpos"], q0, atol=1e-4)
    bad = sim.execute_keyframe(np.zeros(5))
    assert bad.planner_failed and "shape (9,)" in bad.error
    nan = sim.execute_keyframe(np.full(9, np.nan))
    assert nan.planner_failed


@pytest.mark.sim
def test_planned_configurations_are_inside_joint_limits(sim):
    sim.reset(seed=0)
    plan = sim.planner.plan(np.array([0.1, 0.25, 0.3, *DOWN]), ignore_collisions=False)
    assert plan.ok, plan.error
    assert plan.path.shape[1] == ARM_DOF
    assert np.all(plan.path >= sim.planner.lower - 1e-6) and np.all(plan.path <= sim.planner.upper + 1e-6)
    np.testing.assert_allclose(plan.path[0], sim.robot_state()["qpos"][:ARM_DOF], atol=1e-5)


@pytest.mark.sim
def test_validity_is_decided_by_the_plan_context_alone(sim):
    sim.reset(seed=0)
    planner = sim.planner
    planner.sync()
    planner._activate(set())  # no obstacles: the hand may go into the box
    bx, by, bz = PlannerSceneEnv.box_center
    inside, err = planner.inverse_kinematics(np.array([bx, by + 0.04, bz + 0.01, *DOWN]), sim.robot_state()["qpos"])
    assert inside is not None, err  # a finger inside the box
    planner._activate({"box"})
    counting = PlanContext()
    assert not planner.is_valid(inside) and not planner.is_valid(inside, counting)  # the default allows no contact
    assert counting.checks == 1
    touched = frozenset({"box"})
    assert planner.is_valid(inside, PlanContext(start=inside.copy(), near_start=touched))  # touched at the start, near it
    away = inside.copy()
    away[0] += 2 * NEAR_START
    assert not planner.is_valid(inside, PlanContext(start=away, near_start=touched))  # touched at the start, far from it
    assert not planner.is_valid(inside, PlanContext(start=inside.copy(), near_start=frozenset({"wall"})))


@pytest.mark.sim
def test_a_plan_does_not_depend_on_the_plans_before_it(sim):
    sim.reset(seed=0)
    bx, by, _ = PlannerSceneEnv.box_center
    r = sim.execute_keyframe(keyframe([bx, by + 0.15, 0.035], DOWN, 1, 0))
    assert r.reached, r.error
    goal = np.array([bx, by - 0.15, 0.035, *DOWN])
    first = sim.planner.plan(goal, ignore_collisions=True)  # planning reads the scene, never moves it
    for target, ignore in (([0.1, 0.25, 0.3], False), ([bx, by, 0.04], True), ([1.3, 0.0, 0.3], False)):
        sim.planner.plan(np.array([*target, *DOWN]), ignore_collisions=ignore)  # other plans, one failing
    again = sim.planner.plan(goal, ignore_collisions=True)
    assert first.ok and first.method == "linear", first.error
    assert (again.ok, again.method, again.ignored, again.held) == (first.ok, first.method, first.ignored, first.held)
    assert again.path.tobytes() == first.path.tobytes() and again.collision_checks == first.collision_checks


class PegSceneEnv(PlannerSceneEnv):
    """Test scene: a tall peg to carry across a low kinematic barrier (the hand clears it, the peg would not)."""

    SPEC = TaskSpec(env_id="DNAct-PlannerPeg-v0", name="planner_peg", variation_type="placement", num_variations=1,
                    language_template="carry the peg over the barrier", description="planner test scene", expected_keyframes=5)
    peg_center = (-0.05, 0.2, 0.06)
    peg_half = (0.015, 0.015, 0.06)
    barrier_center = (-0.05, 0.05, 0.04)
    barrier_half = (0.08, 0.01, 0.04)

    def _load_task(self, options: dict) -> None:
        self.peg = self._build_box("peg", self.peg_half, "blue", density=200.0)
        self.barrier = self._build_box("barrier", self.barrier_half, "gray", body_type="kinematic")

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        self.set_actor_pose(self.peg, self.peg_center)
        self.set_actor_pose(self.barrier, self.barrier_center)


@pytest.mark.sim
def test_carried_object_is_kept_clear_of_obstacles():
    from envs.simulator import KeyframeSimulator

    s = KeyframeSimulator(PegSceneEnv, EnvConfig(camera_names=("front",), image_size=32), render=False)
    try:
        s.reset(seed=0)
        px, py, pz = PegSceneEnv.peg_center
        grasp_z = pz + PegSceneEnv.peg_half[2] - 0.02
        for k in (keyframe([px, py, grasp_z + 0.1], DOWN, 1, 0), keyframe([px, py, grasp_z], DOWN, 1, 1),
                  keyframe([px, py, grasp_z], DOWN, 0, 1), keyframe([px, py, grasp_z + 0.07], DOWN, 0, 1)):
            r = s.execute_keyframe(k)
            assert not r.planner_failed, r.error
        env = s.unwrapped
        assert bool(env.agent.is_grasping(env.peg)[0])
        peg_bottom = env.peg.pose.p[0, 2].item() - PegSceneEnv.peg_half[2]
        barrier_top = PegSceneEnv.barrier_center[2] + PegSceneEnv.barrier_half[2]
        assert peg_bottom < barrier_top  # a straight carry would drag the peg through the barrier
        carry = keyframe([px, -0.1, grasp_z + 0.07], DOWN, 0, 0)
        plan = s.planner.plan(carry[:7], ignore_collisions=False)
        assert plan.ok and plan.held == ("peg",) and plan.method != "linear", (plan.error, plan.method, plan.held)
        r, hits = _count_contacts_during(s, "barrier", lambda: s.execute_keyframe(carry), movers=("panda", "peg"))
        assert not r.planner_failed, r.error
        assert hits == 0, f"the arm or the peg touched the barrier in {hits} control steps"
        assert bool(env.agent.is_grasping(env.peg)[0]) and r.position_error < 0.01
    finally:
        s.close()
