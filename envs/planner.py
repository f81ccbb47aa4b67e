"""Motion planning for keyframe actions: IK, collision checking, OMPL RRT-Connect, time scaling.

How a keyframe target (a world TCP pose) becomes a joint trajectory, as in PerAct / GNFactor /
DNAct (RLBench's ``EndEffectorPoseViaPlanning``):

1. **Obstacles.** The SAPIEN scene's collision shapes are mirrored into FCL objects (mplib's
   ``PlanningWorld``) at their current poses. *Environment* objects are static or kinematic
   actors (the table, fixtures); *movable* objects are dynamic actors and the links of other
   articulations. ``ignore_collisions = 0`` plans against both, ``ignore_collisions = 1``
   (contact with scene objects allowed, RLBench's ``ignore_collisions``) against the
   environment only. The robot's self-collision is always checked. Objects the arm already
   touches at the start (a pushed button, the table under the fingers) may be touched only
   while the arm stays within ``NEAR_START`` rad of its start configuration; movable objects
   it must touch at the goal are left out of that motion's obstacles — touching them is what
   the keyframe asks for. The root link of a fixed-base articulation (a cabinet's body) is
   environment, its other links (doors, drawers) are movable. Contacts of ``panda_link0`` (bolted to the table) are ignored. An object the
   gripper holds (ManiSkill's ``is_grasping``) is attached to the TCP: it is no obstacle but
   is itself checked, grown by ``HELD_PADDING``, against the obstacles along the path (except what it touches at the
   start and at the goal — the surface it is lifted from or placed on).
2. **IK.** Damped closed-loop IK (pinocchio through mplib) for the 7 arm joints, seeded first
   from the current configuration and then from random ones; of the solutions within joint
   limits and collision-free (against the environment and itself) the one closest to the
   current configuration wins. None → "IK failed" (unreachable pose).
3. **Path.** First a straight Cartesian line (position lerp + slerp, one IK per ≤ 1 cm /
   ≤ 3° step seeded by the previous one, no joint jumps, every step valid); else the straight
   joint-space segment to the IK goal when it is valid; else **OMPL RRT-Connect** in the 7-D joint space between the current and the IK configuration
   with the validity checker above, then OMPL's path simplifier (shortcutting).
4. **Time scaling.** The piecewise-linear joint path gets a trapezoidal velocity profile along
   its max-norm arc length (every joint ≤ ``max_joint_velocity`` rad/s, ≤ ``max_joint_acceleration``
   rad/s²), sampled at the control period: one joint-position target per control step.

Everything geometric is in the world frame; quaternions are wxyz.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dnact_rl.geometry import pose_inverse, pose_multiply, quat_multiply, quat_to_matrix, rotation_angle, slerp, to_numpy

log = logging.getLogger(__name__)

ARM_DOF = 7
#: Margin (m) a held object is grown by for collision checks (it can shift in the grasp).
HELD_PADDING = 0.01
#: Joint distance (rad, max-norm) from the start within which obstacles touched at the start may be touched.
NEAR_START = 0.15
TCP_LINK = "panda_hand_tcp"
BASE_LINK = "panda_link0"


# ----------------------------------------------------------------------------- pose helpers
def _entity_pose(entity: Any) -> np.ndarray:
    p = entity.pose
    return np.concatenate([np.asarray(p.p, dtype=np.float64), np.asarray(p.q, dtype=np.float64)])


# ----------------------------------------------------------------------------- results
@dataclass
class MotionPlan:
    """A planned motion.

    ok: a valid path was found; path: ``(M, 7)`` joint waypoints from the start configuration
    to the goal (empty when not ok); method: ``"linear"``, ``"joint_interpolation"``, ``"rrt_connect"`` or ``"none"``;
    goal_qpos: ``(7,)`` IK goal; error: why planning failed; timings in seconds; ignored:
    scene objects not fully obstacles (touched at the start — allowed near it —, touched at the goal, or held); held: objects
    in the gripper, carried along and collision-checked with the arm.
    """

    ok: bool
    path: np.ndarray
    method: str
    goal_qpos: np.ndarray | None = None
    error: str | None = None
    ik_time: float = 0.0
    plan_time: float = 0.0
    collision_checks: int = 0
    ignored: tuple[str, ...] = ()
    held: tuple[str, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class PlanContext:
    """What one plan's validity check (:meth:`PandaPlanner.is_valid`) allows; :meth:`PandaPlanner.plan` fills it in.

    start: ``(7,)`` start configuration; near_start: obstacles the arm touches at the start, allowed while it stays
    within ``NEAR_START`` rad of it; start_self_pairs: self-collision link pairs already in contact at the start;
    held: the grasped objects attached to the TCP, each ``(FCL CollisionObject, pose relative to the TCP (7,),
    bounding-sphere centre, radius)``; check_held: whether the held objects are checked against the obstacles (not
    while solving IK); held_ignore: obstacles the held objects may touch (at the start and at the goal); checks:
    collision checks made so far (the plan's ``collision_checks``). The default allows nothing beyond the obstacles.
    """

    start: np.ndarray = field(default_factory=lambda: np.zeros(ARM_DOF))
    near_start: frozenset[str] = frozenset()
    start_self_pairs: frozenset[tuple[str, str]] = frozenset()
    held: tuple = ()
    check_held: bool = False
    held_ignore: frozenset[str] = frozenset()
    checks: int = 0


@dataclass
class _SceneObject:
    name: str
    environment: bool  # static / kinematic (table, fixtures) vs movable
    shapes: list  # list of (fcl geometry, local pose (7,))
    entity: Any
    actor: Any = None  # the ManiSkill Actor (None for articulation links)
    component: Any = None  # the PhysX rigid component (its collision shapes)


# ----------------------------------------------------------------------------- planner
class PandaPlanner:
    """IK + RRT-Connect planner for the Panda of a ManiSkill env (``num_envs=1``, CPU sim).

    env: the ManiSkill env (wrapped or not); time_limit: seconds per RRT-Connect query;
    seed: OMPL's global RNG seed (OMPL allows setting it once per process, before its first
    random number; later calls are ignored with a warning).
    """

    def __init__(self, env: Any, time_limit: float = 1.0, seed: int | None = 0, max_joint_velocity: float = 1.0,
                 max_joint_acceleration: float = 2.0, ik_restarts: int = 24, linear_step: float = 0.01,
                 linear_angle_step: float = math.radians(3.0), validity_resolution: float = 0.02,
                 rrt_range: float = 0.3) -> None:
        import mplib
        from ompl import util as ou

        if time_limit <= 0:
            raise ValueError(f"time_limit must be > 0, got {time_limit}")
        self.env = env.unwrapped
        agent = self.env.agent
        if getattr(agent, "uid", None) != "panda":
            raise ValueError(f"PandaPlanner needs the 'panda' agent, got {getattr(agent, 'uid', agent)!r}")
        self.robot = agent.robot
        self.time_limit = float(time_limit)
        self.max_joint_velocity = float(max_joint_velocity)
        self.max_joint_acceleration = float(max_joint_acceleration)
        self.ik_restarts = int(ik_restarts)
        self.linear_step = float(linear_step)
        self.linear_angle_step = float(linear_angle_step)
        self.validity_resolution = float(validity_resolution)
        self.rrt_range = float(rrt_range)

        ou.setLogLevel(ou.LogLevel.LOG_WARN)
        if seed is not None:
            _seed_ompl(int(seed))

        urdf = agent.urdf_path
        srdf = urdf.replace(".urdf", ".srdf")
        self._mp = mplib.Planner(urdf=urdf, srdf=srdf, move_group=TCP_LINK)
        self.model = self._mp.robot  # ArticulatedModel
        self.pinocchio = self._mp.pinocchio_model
        self.world = self._mp.planning_world
        self.tcp_index = self._mp.link_name_2_idx[TCP_LINK]
        joint_names = list(self._mp.user_joint_names)
        sim_names = [j.name for j in self.robot.get_active_joints()]
        if joint_names != sim_names:
            raise RuntimeError(f"planner joint order {joint_names} differs from the simulator's {sim_names}")
        limits = np.concatenate(self.pinocchio.get_joint_limits())  # (9, 2)
        self.lower = limits[:ARM_DOF, 0].astype(np.float64)
        self.upper = limits[:ARM_DOF, 1].astype(np.float64)
        self._rng = np.random.default_rng(0 if seed is None else seed)
        # the scene as last mirrored (sync) and the obstacles now in the FCL world (_activate)
        self._obstacles: dict[str, _SceneObject] = {}
        self._active: set[str] = set()
        self._fingers = np.zeros(2)
        self._env_names: set[str] = set()
        self._base = _robot_base_pose(self.robot)
        self._active_objects: dict[str, list] = {}  # name -> FCL CollisionObjects of active obstacles

    # ------------------------------------------------------------------ robot state
    def current_qpos(self) -> np.ndarray:
        """``(9,)`` simulator joint positions (7 arm + 2 fingers)."""
        return self.robot.get_qpos()[0].cpu().numpy().astype(np.float64)

    def forward_kinematics(self, q_arm: np.ndarray, fingers: np.ndarray | None = None) -> np.ndarray:
        """World TCP pose ``(7,)`` wxyz of arm configuration ``q_arm`` ``(7,)``."""
        q = np.concatenate([np.asarray(q_arm, dtype=np.float64), self._fingers if fingers is None else fingers])
        self.pinocchio.compute_forward_kinematics(q)
        local = np.asarray(self.pinocchio.get_link_pose(self.tcp_index), dtype=np.float64)
        return pose_multiply(self._base, local)

    # ------------------------------------------------------------------ scene → FCL
    def sync(self) -> None:
        """Mirror the robot base, finger opening and every scene object's collision shapes."""
        self._base = _robot_base_pose(self.robot)
        self.model.set_base_pose(self._base)
        self._fingers = self.current_qpos()[ARM_DOF:]
        for name in list(self.world.get_normal_object_names()):
            self.world.remove_normal_object(name)
        self._active = set()
        self._active_objects = {}
        self._obstacles = {}
        for obj in _scene_objects(self.env):
            self._obstacles[obj.name] = obj
        self._env_names = {n for n, o in self._obstacles.items() if o.environment}

    def _activate(self, names: set[str]) -> None:
        from mplib.pymp.collision_detection import fcl

        for name in self._active - names:
            for k in range(len(self._obstacles[name].shapes)):
                self.world.remove_normal_object(f"{name}#{k}")
            self._active_objects.pop(name, None)
        for name in names - self._active:
            obj = self._obstacles[name]
            world_pose = _entity_pose(obj.entity)
            fcl_objects = []
            for k, (geom, local) in enumerate(obj.shapes):
                pose = pose_multiply(world_pose, local)
                co = fcl.CollisionObject(geom, pose[:3], pose[3:])
                self.world.set_normal_object(f"{name}#{k}", co)
                fcl_objects.append((co, *_bounding_sphere(geom, pose)))
            self._active_objects[name] = fcl_objects
        self._active = set(names)

    def _grasped(self, start: np.ndarray) -> tuple[tuple[str, ...], tuple]:
        """The objects the gripper holds (ManiSkill's ``is_grasping``) at ``start``, attached to the TCP:
        ``(names, attached)``, ``attached`` as :attr:`PlanContext.held`; they stop being obstacles."""
        from mplib.pymp.collision_detection import fcl

        agent = self.env.agent
        tcp = self.forward_kinematics(start)
        inv = pose_inverse(tcp)
        names, attached = [], []
        for name, obj in self._obstacles.items():
            if obj.environment or obj.actor is None:
                continue
            try:
                held = bool(np.asarray(to_numpy(agent.is_grasping(obj.actor))).reshape(-1)[0])
            except Exception:  # an actor ManiSkill cannot test (e.g. without contacts)
                held = False
            if not held:
                continue
            world_pose = _entity_pose(obj.entity)
            for shape in obj.component.collision_shapes:
                g = _shape_geometry(shape, padding=HELD_PADDING)
                if g is None:
                    continue
                geom, local = g
                rel = pose_multiply(inv, pose_multiply(world_pose, local))
                co = fcl.CollisionObject(geom, rel[:3], rel[3:])
                attached.append((co, rel, *_bounding_sphere(geom, rel)))
            names.append(name)
        return tuple(names), tuple(attached)

    def _held_collisions(self, q_arm: np.ndarray, attached: tuple, ignore: frozenset[str] = frozenset()) -> set[str]:
        """Active obstacles, other than ``ignore``, the ``attached`` objects (:attr:`PlanContext.held`) overlap at ``q_arm``."""
        from mplib.pymp.collision_detection import fcl

        if not attached:
            return set()
        tcp = self.forward_kinematics(q_arm)
        request = fcl.CollisionRequest()
        rot = quat_to_matrix(tcp[3:])
        held = []
        for co, rel, center, radius in attached:
            co.set_transformation(pose_multiply(tcp, rel))
            held.append((co, rot @ center + tcp[:3], radius))  # centre: TCP-frame → world
        hit: set[str] = set()
        for name, objects in self._active_objects.items():
            if name in ignore:
                continue
            for other, o_center, o_radius in objects:
                if any(np.linalg.norm(c - o_center) <= r + o_radius and fcl.collide(co, other, request).is_collision()
                       for co, c, r in held):
                    hit.add(name)
                    break
        return hit

    def _set_q(self, q_arm: np.ndarray) -> None:
        self.model.set_qpos(np.concatenate([q_arm, self._fingers]), True)

    def _collisions(self, q_arm: np.ndarray, ctx: PlanContext) -> tuple[set[str], set[tuple[str, str]]]:
        """(objects in contact with the arm, self-collision link pairs) at ``q_arm``; counts the check in ``ctx``."""
        ctx.checks += 1
        self._set_q(q_arm)
        objects: set[str] = set()
        for r in self.world.collide_with_others():
            if BASE_LINK in (r.link_name1, r.link_name2):
                continue
            other = r.object_name2 if r.link_name2 == "" or r.object_name1 == "robot" else r.object_name1
            objects.add(other.split("#")[0])
        pairs = {tuple(sorted((r.link_name1, r.link_name2))) for r in self.world.self_collide()}
        return objects, pairs

    def is_valid(self, q_arm: np.ndarray, ctx: PlanContext | None = None) -> bool:
        """Inside joint limits, no self-collision (beyond ``ctx``'s pairs colliding at the start), no active obstacle
        (beyond what ``ctx`` allows near the start), held objects clear (when ``ctx`` checks them)."""
        ctx = PlanContext() if ctx is None else ctx
        if np.any(q_arm < self.lower - 1e-6) or np.any(q_arm > self.upper + 1e-6):
            return False
        objects, pairs = self._collisions(q_arm, ctx)
        if objects and not (objects <= ctx.near_start and np.max(np.abs(q_arm - ctx.start)) < NEAR_START):
            return False
        if not pairs <= ctx.start_self_pairs:
            return False
        return not (ctx.check_held and self._held_collisions(q_arm, ctx.held, ctx.held_ignore))

    # ------------------------------------------------------------------ IK
    def inverse_kinematics(self, target_pose: np.ndarray, seed_qpos: np.ndarray, restarts: int | None = None,
                           ctx: PlanContext | None = None) -> tuple[np.ndarray | None, str | None]:
        """Arm configuration ``(7,)`` reaching the world TCP ``target_pose`` ``(7,)``, valid under the active obstacles
        (:meth:`is_valid` with ``ctx``).

        Returns ``(q, None)`` or ``(None, reason)``.
        """
        target_pose = np.asarray(target_pose, dtype=np.float64)
        local = pose_multiply(pose_inverse(self._base), target_pose)
        mask = [False] * ARM_DOF + [True, True]
        n = self.ik_restarts if restarts is None else restarts
        ctx = PlanContext() if ctx is None else ctx
        best, best_dist, reasons = None, np.inf, set()
        seed = np.asarray(seed_qpos, dtype=np.float64)[:ARM_DOF]
        for attempt in range(n + 1):
            init = seed if attempt == 0 else self._rng.uniform(self.lower, self.upper)
            q, ok, _ = self.pinocchio.compute_IK_CLIK(self.tcp_index, local, np.concatenate([init, self._fingers]), mask)
            q = np.asarray(q, dtype=np.float64)[:ARM_DOF]
            q = _wrap_into_limits(q, self.lower, self.upper)
            err_p, err_r = self._pose_error(q, target_pose)
            if not ok or err_p > 1e-3 or err_r > math.radians(0.5):
                reasons.add("no kinematic solution")
                continue
            if np.any(q < self.lower) or np.any(q > self.upper):
                reasons.add("joint limits")
                continue
            if not self.is_valid(q, ctx):
                reasons.add("collision")
                continue
            dist = float(np.max(np.abs(q - seed)))
            if dist < best_dist:
                best, best_dist = q, dist
            if attempt == 0 or best_dist < 0.3:
                break
        if best is None:
            return None, "IK failed (" + ", ".join(sorted(reasons)) + ")"
        return best, None

    def _pose_error(self, q_arm: np.ndarray, target_pose: np.ndarray) -> tuple[float, float]:
        pose = self.forward_kinematics(q_arm)
        return float(np.linalg.norm(pose[:3] - target_pose[:3])), rotation_angle(pose[3:], target_pose[3:])

    # ------------------------------------------------------------------ planning
    def plan(self, target_pose: np.ndarray, ignore_collisions: bool) -> MotionPlan:
        """Plan from the current simulator configuration to the world TCP ``target_pose`` ``(7,)`` (wxyz)."""
        target_pose = np.asarray(target_pose, dtype=np.float64).reshape(-1)
        if target_pose.shape != (7,) or not np.all(np.isfinite(target_pose)):
            return MotionPlan(False, np.zeros((0, ARM_DOF)), "none", error=f"expected a finite (7,) target pose, got {target_pose}")
        if np.linalg.norm(target_pose[3:]) < 1e-6:
            return MotionPlan(False, np.zeros((0, ARM_DOF)), "none", error="target quaternion has zero norm")
        target_pose[3:] /= np.linalg.norm(target_pose[3:])
        t0 = time.perf_counter()
        self.sync()
        start = self.current_qpos()[:ARM_DOF]
        start = np.clip(start, self.lower, self.upper)

        # obstacles: what the collision flag allows, minus what is touched at the start
        held, attached = self._grasped(start)
        self._activate(set(self._obstacles) - set(held))
        ctx = PlanContext(start=start.copy(), held=attached)
        touched_start, start_pairs = self._collisions(start, ctx)
        wanted = set(self._env_names) if ignore_collisions else set(self._obstacles)
        wanted -= set(held)
        # what the arm touches now may be touched while it stays near the start configuration
        ctx.near_start, ctx.start_self_pairs = frozenset(touched_start & wanted), frozenset(start_pairs)
        self._activate(wanted & self._env_names)  # IK goals must avoid the environment and the robot itself
        goal, err = self.inverse_kinematics(target_pose, start, ctx=ctx)
        ik_time = time.perf_counter() - t0
        if goal is None:
            return MotionPlan(False, np.zeros((0, ARM_DOF)), "none", error=err, ik_time=ik_time,
                              collision_checks=ctx.checks, ignored=tuple(sorted(touched_start)))
        # movable objects the arm must touch at the goal are not obstacles
        self._activate(wanted)
        touched_goal, _ = self._collisions(goal, ctx)
        movable_goal = {n for n in touched_goal if n not in self._env_names}
        wanted -= movable_goal
        self._activate(wanted)
        # held objects: may touch at the goal what they touch there (placing), and what they touch now
        ctx.held_ignore = frozenset(self._held_collisions(start, attached) | self._held_collisions(goal, attached))
        ctx.check_held = bool(attached)
        ignored = tuple(sorted(touched_start | movable_goal | set(held)))

        t1 = time.perf_counter()
        path = self._linear_path(start, target_pose, ctx)
        method = "linear"
        if path is None and self._motion_valid(start, goal, ctx):
            path, method = np.stack([start, goal]), "joint_interpolation"
        if path is None:
            path, err = self._rrt_connect(start, goal, ctx)
            method = "rrt_connect"
            if path is None:
                return MotionPlan(False, np.zeros((0, ARM_DOF)), "none", goal_qpos=goal, error=err, ik_time=ik_time,
                                  plan_time=time.perf_counter() - t1, collision_checks=ctx.checks, ignored=ignored)
        return MotionPlan(True, path, method, goal_qpos=path[-1], ik_time=ik_time, plan_time=time.perf_counter() - t1,
                          collision_checks=ctx.checks, ignored=ignored, held=held)

    def _linear_path(self, start: np.ndarray, target_pose: np.ndarray, ctx: PlanContext) -> np.ndarray | None:
        """Straight Cartesian TCP line as joint waypoints, or None when any step fails."""
        current = self.forward_kinematics(start)
        dist = float(np.linalg.norm(target_pose[:3] - current[:3]))
        angle = rotation_angle(current[3:], target_pose[3:])
        n = max(2, int(math.ceil(dist / self.linear_step)), int(math.ceil(angle / self.linear_angle_step)))
        local_base = pose_inverse(self._base)
        mask = [False] * ARM_DOF + [True, True]
        q = start.copy()
        path = [start.copy()]
        max_jump = max(0.15, 4 * max(self.linear_step, self.linear_angle_step))
        for k in range(1, n + 1):
            t = k / n
            pose = np.concatenate([current[:3] + t * (target_pose[:3] - current[:3]), slerp(current[3:], target_pose[3:], t)])
            local = pose_multiply(local_base, pose)
            q_new, ok, _ = self.pinocchio.compute_IK_CLIK(self.tcp_index, local, np.concatenate([q, self._fingers]), mask)
            q_new = np.asarray(q_new, dtype=np.float64)[:ARM_DOF]
            if not ok or np.max(np.abs(q_new - q)) > max_jump:
                return None
            err_p, err_r = self._pose_error(q_new, pose)
            if err_p > 1e-3 or err_r > math.radians(0.5) or not self.is_valid(q_new, ctx):
                return None
            q = q_new
            path.append(q.copy())
        return np.asarray(path)

    def _motion_valid(self, a: np.ndarray, b: np.ndarray, ctx: PlanContext) -> bool:
        """Every configuration on the joint-space segment a → b (every ``validity_resolution`` rad) is valid."""
        n = max(2, int(math.ceil(float(np.max(np.abs(b - a))) / self.validity_resolution)) + 1)
        return all(self.is_valid(a + t * (b - a), ctx) for t in np.linspace(0.0, 1.0, n))

    def _rrt_connect(self, start: np.ndarray, goal: np.ndarray, ctx: PlanContext) -> tuple[np.ndarray | None, str | None]:
        from ompl import base as ob
        from ompl import geometric as og

        if not self.is_valid(start, ctx):
            return None, "start configuration is in collision"
        if not self.is_valid(goal, ctx):
            return None, "goal configuration is in collision"
        space = ob.RealVectorStateSpace(ARM_DOF)
        bounds = ob.RealVectorBounds(ARM_DOF)
        for i in range(ARM_DOF):
            bounds.setLow(i, float(self.lower[i]))
            bounds.setHigh(i, float(self.upper[i]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        ss.setStateValidityChecker(lambda s: self.is_valid(np.fromiter((s[i] for i in range(ARM_DOF)), dtype=np.float64, count=ARM_DOF), ctx))
        si = ss.getSpaceInformation()
        extent = float(np.linalg.norm(self.upper - self.lower))
        si.setStateValidityCheckingResolution(self.validity_resolution / extent)
        planner = og.RRTConnect(si)
        planner.setRange(self.rrt_range)
        ss.setPlanner(planner)
        s, g = space.allocState(), space.allocState()
        for i in range(ARM_DOF):
            s[i] = float(start[i])
            g[i] = float(goal[i])
        ss.setStartAndGoalStates(s, g)
        status = ss.solve(self.time_limit)
        if not ss.haveExactSolutionPath():
            return None, f"RRT-Connect found no path in {self.time_limit:.2f} s ({status.asString()})"
        ss.simplifySolution(min(0.2, self.time_limit))
        sol = ss.getSolutionPath()
        path = np.array([[sol.getState(k)[i] for i in range(ARM_DOF)] for k in range(sol.getStateCount())], dtype=np.float64)
        path[0], path[-1] = start, goal
        return path, None

    # ------------------------------------------------------------------ timing
    def time_parametrize(self, path: np.ndarray, dt: float) -> np.ndarray:
        """Joint targets ``(T, 7)`` every ``dt`` seconds along ``path`` ``(M, 7)``: trapezoidal profile."""
        return trapezoidal_samples(path, dt, self.max_joint_velocity, self.max_joint_acceleration)


def trapezoidal_samples(path: np.ndarray, dt: float, v_max: float, a_max: float) -> np.ndarray:
    """Sample a piecewise-linear joint path ``(M, D)`` with a trapezoidal speed profile.

    The path is parametrised by its max-norm arc length ``s`` (so each joint's speed is at
    most the path speed); speed ≤ ``v_max``, acceleration ≤ ``a_max``. Returns ``(T, D)``,
    the last row the path's end.
    """
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or len(path) == 0:
        raise ValueError(f"expected a path of shape (M, D) with M >= 1, got {path.shape}")
    if dt <= 0 or v_max <= 0 or a_max <= 0:
        raise ValueError(f"dt, v_max and a_max must be > 0, got {dt}, {v_max}, {a_max}")
    seg = np.max(np.abs(np.diff(path, axis=0)), axis=1) if len(path) > 1 else np.zeros(0)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s_knots[-1])
    if length < 1e-9:
        return path[-1:].copy()
    t_acc = v_max / a_max
    if a_max * t_acc**2 >= length:  # triangular profile
        t_acc = math.sqrt(length / a_max)
        v_peak = a_max * t_acc
        t_flat = 0.0
    else:
        v_peak = v_max
        t_flat = (length - a_max * t_acc**2) / v_max
    total = 2 * t_acc + t_flat
    n = max(1, int(math.ceil(total / dt)))
    ts = np.arange(1, n + 1) * (total / n)
    s = np.where(
        ts < t_acc, 0.5 * a_max * ts**2,
        np.where(ts < t_acc + t_flat, 0.5 * a_max * t_acc**2 + v_peak * (ts - t_acc),
                 length - 0.5 * a_max * np.clip(total - ts, 0, None) ** 2),
    )
    s = np.clip(s, 0.0, length)
    out = np.stack([np.interp(s, s_knots, path[:, j]) for j in range(path.shape[1])], axis=1)
    out[-1] = path[-1]
    return out


# ----------------------------------------------------------------------------- helpers
_OMPL_SEEDED: list[int] = []


def _seed_ompl(seed: int) -> None:
    from ompl import util as ou

    if _OMPL_SEEDED:
        if _OMPL_SEEDED[0] != seed:
            log.debug("OMPL's RNG was already seeded with %d; keeping it (asked for %d)", _OMPL_SEEDED[0], seed)
        return
    try:
        ou.RNG.setSeed(seed + 1)  # OMPL rejects seed 0
    except Exception as e:  # OMPL refuses once any RNG exists
        log.debug("could not seed OMPL: %s", e)
    _OMPL_SEEDED.append(seed)


def _wrap_into_limits(q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    q = q.copy()
    for i in range(len(q)):
        for shift in (-2 * math.pi, 2 * math.pi):
            if not lower[i] <= q[i] <= upper[i] and lower[i] <= q[i] + shift <= upper[i]:
                q[i] += shift
    return q


def _bounding_sphere(geom: Any, pose: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre in the frame ``pose`` is expressed in, radius) bounding an FCL geometry placed at ``pose``."""
    geom.computeLocalAABB()
    center = np.asarray(geom.aabb_center, dtype=np.float64).reshape(3)
    return quat_to_matrix(pose[3:]) @ center + pose[:3], float(geom.aabb_radius)


def _robot_base_pose(robot: Any) -> np.ndarray:
    p = robot.pose
    return np.concatenate([p.p[0].cpu().numpy(), p.q[0].cpu().numpy()]).astype(np.float64)


def _shape_geometry(shape: Any, padding: float = 0.0):
    """FCL geometry and local pose (7,) for one SAPIEN PhysX collision shape (grown by ``padding`` m), or None."""
    import sapien.physx as px
    from mplib.pymp.collision_detection import fcl

    lp = shape.local_pose
    local = np.concatenate([np.asarray(lp.p, dtype=np.float64), np.asarray(lp.q, dtype=np.float64)])
    x_to_z = np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0])  # PhysX x-axis shapes → FCL z-axis shapes
    pad = float(padding)
    if isinstance(shape, px.PhysxCollisionShapeBox):
        return fcl.Box(2.0 * (np.asarray(shape.half_size, dtype=np.float64) + pad)), local
    if isinstance(shape, px.PhysxCollisionShapeSphere):
        return fcl.Sphere(float(shape.radius) + pad), local
    if isinstance(shape, px.PhysxCollisionShapeCapsule):
        return fcl.Capsule(float(shape.radius) + pad, 2.0 * float(shape.half_length)), np.concatenate([local[:3], quat_multiply(local[3:], x_to_z)])
    if isinstance(shape, px.PhysxCollisionShapeCylinder):
        return fcl.Cylinder(float(shape.radius) + pad, 2.0 * (float(shape.half_length) + pad)), np.concatenate([local[:3], quat_multiply(local[3:], x_to_z)])
    if isinstance(shape, (px.PhysxCollisionShapeConvexMesh, px.PhysxCollisionShapeTriangleMesh)):
        v = np.asarray(shape.vertices, dtype=np.float64) * np.asarray(shape.scale, dtype=np.float64)
        f = np.asarray(shape.triangles, dtype=np.int32)
        if pad > 0:  # push every vertex out from the centroid by `pad`
            c = v.mean(axis=0)
            d = v - c
            v = c + d * (1.0 + pad / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9))
        if isinstance(shape, px.PhysxCollisionShapeConvexMesh):
            return fcl.Convex(v, f, False), local
        bvh = fcl.BVHModel()
        bvh.beginModel(len(f), len(v))
        bvh.addSubModel(list(v), list(f))
        bvh.endModel()
        return bvh, local
    if isinstance(shape, px.PhysxCollisionShapePlane):
        # PhysX planes: the half-space x <= 0 of the local frame. FCL's plane-mesh test crashes here,
        # so: a 1 m thick, 20 m wide box just behind the plane.
        return fcl.Box(np.array([1.0, 20.0, 20.0])), pose_multiply(local, np.array([-0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    log.debug("unsupported collision shape %s ignored by the planner", type(shape).__name__)
    return None


def _scene_objects(env: Any) -> list[_SceneObject]:
    """Every non-robot actor and articulation link with collision shapes, as planner objects."""
    import sapien.physx as px

    robot_names = {env.agent.robot.name} if env.agent is not None else set()
    hidden = {id(o) for o in getattr(env, "_hidden_objects", [])}
    out: list[_SceneObject] = []

    def add(name: str, entity: Any, comp: Any, actor: Any = None, environment: bool = False) -> None:
        environment = environment or isinstance(comp, px.PhysxRigidStaticComponent) or bool(getattr(comp, "kinematic", False))
        shapes = []
        for shape in comp.collision_shapes:
            g = _shape_geometry(shape)
            if g is None:
                continue
            shapes.append(g)
        if shapes:
            out.append(_SceneObject(name, environment, shapes, entity, actor, comp))

    for name, actor in env.scene.actors.items():
        if id(actor) in hidden:
            continue
        entity = actor._objs[0]
        comp = entity.find_component_by_type(px.PhysxRigidBaseComponent)
        if comp is not None:
            add(name, entity, comp, actor)
    for art_name, art in env.scene.articulations.items():
        if art_name in robot_names:
            continue
        fixed = bool(np.asarray(to_numpy(getattr(art, "fixed_root_link", False))).reshape(-1)[0])
        root = art.root.name if hasattr(art, "root") else None
        for link in art.get_links():
            ent = link._objs[0].entity
            add(f"{art_name}/{link.name}", ent, link._objs[0], environment=fixed and link.name == root)
    return out
