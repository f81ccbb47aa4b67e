"""Keyframe-by-keyframe simulation of a task: plan, execute, settle, actuate the gripper, render once.

:class:`KeyframeSimulator` owns one ManiSkill task env (CPU physics, ``pd_joint_pos`` control,
``obs_mode="none"``: cameras exist but are rendered only when :meth:`KeyframeSimulator.observe`
asks). One keyframe action ``(x, y, z, qw, qx, qy, qz, open, ignore_collisions)`` is executed as

1. plan (:class:`envs.planner.PandaPlanner`: IK → straight Cartesian line, else OMPL
   RRT-Connect; the collision flag decides whether movable objects are obstacles);
2. follow the time-scaled joint path, one ``pd_joint_pos`` target per control step, the
   gripper holding its current command;
3. hold the final target until the arm is settled (every arm joint speed below
   ``SETTLE_VELOCITY`` for ``SETTLE_STEPS`` consecutive control steps), so keyframe extraction on
   recorded demos finds the stop;
4. if the action changes the gripper state, command it and step until the fingers stop moving,
   then settle the arm again.

Failures (IK, planning, a path longer than the step budget, bad action values) come back in
the :class:`KeyframeResult`; nothing raises inside the episode loop.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dnact_rl import keys
from dnact_rl.config import EnvConfig
from dnact_rl.geometry import rotation_angle, to_numpy
from dnact_rl.runtime import render_backend
from envs.observation import camera_observation, proprio_vector, render_cameras
from envs.planner import ARM_DOF, PandaPlanner

log = logging.getLogger(__name__)

#: Arm joint speed (rad/s) under which the arm counts as settled (half the keyframe-extraction
#: threshold of 0.1; in contact, e.g. holding a door handle, PhysX reports a few hundredths).
SETTLE_VELOCITY = 0.05
#: Consecutive settled control steps required.
SETTLE_STEPS = 3
#: Finger travel (m per control step) under which the gripper counts as stopped. (Finger
#: velocities are no use here: at the closed limit PhysX keeps reporting the driven speed.)
GRIPPER_STOP_TRAVEL = 1e-4
#: Minimum / maximum control steps spent actuating the gripper.
GRIPPER_MIN_STEPS, GRIPPER_MAX_STEPS = 3, 40
#: Tolerance for ``KeyframeResult.reached``.
REACH_POSITION_TOL = 0.01  # metres
REACH_ROTATION_TOL = math.radians(5.0)
#: ``pd_joint_pos`` gripper action values (the mimic controller maps [-1, 1] to the finger range).
GRIPPER_OPEN_ACTION, GRIPPER_CLOSED_ACTION = 1.0, -1.0


@dataclass
class KeyframeResult:
    """Outcome of one keyframe action.

    reached: the TCP ended within ``REACH_POSITION_TOL`` / ``REACH_ROTATION_TOL`` of the target;
    planner_failed: IK or planning failed (nothing was executed); error: why; steps: per
    control step records when ``record=True`` (``qpos`` (9,), ``qvel`` (9,), ``gripper_open``
    (commanded, 0/1), ``tcp_pose`` (7,) wxyz, ``action`` (8,) sent to ``pd_joint_pos``,
    ``state`` the flat ManiSkill sim state); position_error (m) / rotation_error (rad) of the
    final TCP pose; control_steps executed; method of the plan; timings in seconds.
    """

    reached: bool
    planner_failed: bool
    error: str | None = None
    steps: list[dict[str, np.ndarray]] = field(default_factory=list)
    position_error: float = float("nan")
    rotation_error: float = float("nan")
    control_steps: int = 0
    method: str = "none"
    timings: dict[str, float] = field(default_factory=dict)


def resolve_task_class(task: str | type):
    """The env class of a suite task id (``envs.tasks``); a ``DNActTaskEnv`` subclass passes through.

    Unknown id → ``KeyError`` listing the ids.
    """
    from envs.base import DNActTaskEnv
    from envs.tasks import get_task_class

    if isinstance(task, type):
        if not issubclass(task, DNActTaskEnv):
            raise TypeError(f"expected a task id or a DNActTaskEnv subclass, got {task.__name__}")
        return task
    return get_task_class(task)


class KeyframeSimulator:
    """One task env executed keyframe by keyframe (INTERFACES.md section 2).

    task: env id of the suite (``envs.list_tasks()`` / ``envs.list_generalization_tasks()``) or
    a ``DNActTaskEnv`` subclass;
    config: cameras, image size, bounds, planner time limit, step budget; render: whether
    :meth:`observe` renders the cameras by default (physics-only demo collection passes
    False and renders recorded states later); env_kwargs: extra ManiSkill constructor kwargs.
    """

    def __init__(self, task: str | type, config: EnvConfig | None = None, render: bool = True, env_kwargs: dict[str, Any] | None = None,
                 planner_seed: int | None = 0) -> None:
        self.config = config if config is not None else EnvConfig()
        if not isinstance(self.config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig, got {type(self.config).__name__}")
        cls = resolve_task_class(task)
        self.task = cls.SPEC.env_id
        kwargs = dict(obs_mode="none", control_mode="pd_joint_pos", reward_mode="sparse",
                      sim_backend="physx_cpu" if self.config.sim_backend == "cpu" else "physx_cuda",
                      render_backend=render_backend(),
                      camera_names=tuple(self.config.camera_names), image_size=int(self.config.image_size))
        kwargs.update(env_kwargs or {})
        self.env_kwargs = kwargs
        self._env = cls(**kwargs)
        self.render = bool(render)
        self.camera_names = tuple(self.config.camera_names)
        self.planner = PandaPlanner(self._env, time_limit=self.config.planner_time_limit, seed=planner_seed)
        self._gripper_open = 1.0
        self.keyframe_index = 0
        self._seed: int | None = None

    # ------------------------------------------------------------------ env access
    @property
    def unwrapped(self):
        """The ManiSkill env."""
        return self._env.unwrapped

    @property
    def control_dt(self) -> float:
        return 1.0 / float(self.unwrapped.control_freq)

    @property
    def instruction(self) -> str:
        return str(self.unwrapped.instruction)

    @property
    def variation(self) -> int:
        return int(self.unwrapped.variation)

    @property
    def gripper_open(self) -> float:
        """The commanded gripper state (1 open, 0 closed)."""
        return self._gripper_open

    def close(self) -> None:
        self._env.close()

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None, variation: int | None = None) -> dict[str, Any]:
        """Reset to the scene of ``(task, variation, seed)`` and return :meth:`observe`."""
        options = {} if variation is None else {"variation": variation}
        self._env.reset(seed=seed, options=options)
        self._seed = seed
        self._gripper_open = 1.0
        self.keyframe_index = 0
        return self.observe()

    def success(self) -> bool:
        return bool(np.asarray(to_numpy(self.unwrapped.evaluate()["success"])).reshape(-1)[0])

    def get_state(self) -> np.ndarray:
        """Flat ManiSkill sim state ``(S,)`` float32."""
        return to_numpy(self.unwrapped.get_state())[0].astype(np.float32)

    def set_state(self, state: np.ndarray) -> None:
        import torch

        s = torch.as_tensor(np.asarray(state, dtype=np.float32)).reshape(1, -1)
        self.unwrapped.set_state(s)

    # ------------------------------------------------------------------ observation
    def robot_state(self) -> dict[str, np.ndarray]:
        base = self.unwrapped
        robot = base.agent.robot
        return {
            "qpos": to_numpy(robot.get_qpos())[0].astype(np.float32),
            "qvel": to_numpy(robot.get_qvel())[0].astype(np.float32),
            "tcp_pose": to_numpy(base.agent.tcp.pose.raw_pose)[0].astype(np.float32),
        }

    def proprio(self) -> np.ndarray:
        s = self.robot_state()
        return proprio_vector(s["tcp_pose"], self._gripper_open, s["qpos"], self.keyframe_index, self.config.max_keyframes)

    def observe(self, render: bool | None = None, segmentation: bool = False) -> dict[str, Any]:
        """Observation of the current state: ``PROPRIO``, ``"instruction"`` and, when rendering,
        ``RGB, DEPTH, INTRINSICS, EXTRINSICS, POINT_MAP, POINT_MASK`` (and ``"segmentation"``
        (C, H, W) int16 when asked)."""
        obs: dict[str, Any] = {keys.PROPRIO: self.proprio(), "instruction": self.instruction}
        if self.render if render is None else render:
            images, params = render_cameras(self.unwrapped, self.camera_names, segmentation=segmentation)
            obs.update(camera_observation(images, params, self.camera_names, self.config.bounds))
            if segmentation:
                obs["segmentation"] = np.stack([images[n]["segmentation"][..., 0] for n in self.camera_names])
        return obs

    # ------------------------------------------------------------------ keyframes
    def _step(self, q_arm: np.ndarray, record: bool, steps: list) -> None:
        grip = GRIPPER_OPEN_ACTION if self._gripper_open > 0.5 else GRIPPER_CLOSED_ACTION
        action = np.concatenate([np.asarray(q_arm, dtype=np.float32), [grip]]).astype(np.float32)
        self.unwrapped.step(action)
        if record:
            s = self.robot_state()
            steps.append({
                "qpos": s["qpos"], "qvel": s["qvel"], "tcp_pose": s["tcp_pose"],
                "gripper_open": np.float32(self._gripper_open), "action": action, "state": self.get_state(),
            })

    def _settle(self, q_arm: np.ndarray, budget: int, record: bool, steps: list) -> int:
        calm, n = 0, 0
        while n < budget:
            self._step(q_arm, record, steps)
            n += 1
            qvel = to_numpy(self.unwrapped.agent.robot.get_qvel())[0, :ARM_DOF]
            calm = calm + 1 if float(np.max(np.abs(qvel))) < SETTLE_VELOCITY else 0
            if calm >= SETTLE_STEPS:
                break
        return n

    def _actuate_gripper(self, q_arm: np.ndarray, budget: int, record: bool, steps: list) -> int:
        n = 0
        fingers = to_numpy(self.unwrapped.agent.robot.get_qpos())[0, ARM_DOF:]
        while n < min(budget, GRIPPER_MAX_STEPS):
            self._step(q_arm, record, steps)
            n += 1
            now = to_numpy(self.unwrapped.agent.robot.get_qpos())[0, ARM_DOF:]
            travel = float(np.max(np.abs(now - fingers)))
            fingers = now
            if n >= GRIPPER_MIN_STEPS and travel < GRIPPER_STOP_TRAVEL:
                break
        return n

    def execute_keyframe(self, action: np.ndarray, record: bool = False) -> KeyframeResult:
        """Plan to and execute one 9-d keyframe action; see the module docstring."""
        t0 = time.perf_counter()
        try:
            a = np.asarray(action, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as e:
            return KeyframeResult(False, True, error=f"action is not numeric: {e}")
        self.keyframe_index += 1
        if a.shape != (9,) or not np.all(np.isfinite(a)):
            return KeyframeResult(False, True, error=f"expected a finite keyframe action of shape (9,), got {a.shape} {a}")
        target = a[:7].copy()
        want_open = 1.0 if a[7] > 0.5 else 0.0
        ignore = bool(a[8] > 0.5)
        plan = self.planner.plan(target, ignore_collisions=ignore)
        timings = {"ik": plan.ik_time, "plan": plan.plan_time}
        if not plan.ok:
            return KeyframeResult(False, True, error=plan.error, method=plan.method, timings=timings)
        traj = self.planner.time_parametrize(plan.path, self.control_dt)
        budget = int(self.config.max_control_steps_per_keyframe)
        reserve = SETTLE_STEPS + (GRIPPER_MIN_STEPS + SETTLE_STEPS if want_open != self._gripper_open else 0)
        if len(traj) + reserve > budget:
            return KeyframeResult(False, True, error=f"trajectory needs {len(traj)} control steps, more than "
                                  f"env.max_control_steps_per_keyframe={budget} allows", method=plan.method, timings=timings)
        t1 = time.perf_counter()
        steps: list[dict[str, np.ndarray]] = []
        for q in traj:
            self._step(q, record, steps)
        n = len(traj)
        goal = traj[-1]
        n += self._settle(goal, budget - n, record, steps)
        if want_open != self._gripper_open:
            self._gripper_open = want_open
            n += self._actuate_gripper(goal, budget - n, record, steps)
            n += self._settle(goal, budget - n, record, steps)
        timings["execute"] = time.perf_counter() - t1
        timings["total"] = time.perf_counter() - t0
        tcp = self.robot_state()["tcp_pose"].astype(np.float64)
        q = target[3:] / np.linalg.norm(target[3:])
        pos_err = float(np.linalg.norm(tcp[:3] - target[:3]))
        rot_err = rotation_angle(tcp[3:], q)
        reached = pos_err < REACH_POSITION_TOL and rot_err < REACH_ROTATION_TOL
        return KeyframeResult(reached, False, None, steps, pos_err, rot_err, n, plan.method, timings)
