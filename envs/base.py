"""Base class of the language-conditioned ManiSkill3 task suite.

A task is a ManiSkill ``BaseEnv`` with a Panda on the ManiSkill table (robot base at
(-0.615, 0, 0), table surface z = 0), the paper's four cameras, a ``TaskSpec`` and a
*variation*. The scene of an episode is a deterministic function of
``(task, variation, seed)``; the variation decides the words of the language instruction.

Subclasses implement

* ``variation_words(variation) -> dict[str, str]`` (classmethod) — fills ``SPEC.language_template``;
* ``_load_task(options)`` — build the task's actors / articulations (once per reconfiguration);
* ``_init_task(rng, variation)`` — place them for an episode (``rng``: ``np.random.Generator``
  seeded from ``(env id, variation, seed)``);
* ``expert_keyframes()`` — generator of 9-d keyframe actions
  ``(x, y, z, qw, qx, qy, qz, open, ignore_collisions)`` computed from the *current* state at
  each ``next()``;
* ``evaluate()`` — ``{"success": bool tensor (1,), ...}``.
"""
from __future__ import annotations

import zlib
from collections.abc import Iterator
from typing import Any

import numpy as np

import dnact_rl  # noqa: F401  (process environment: Vulkan ICD, threads)

from mani_skill.envs.sapien_env import BaseEnv

from dnact_rl.geometry import carried_tcp_target, local_to_world, quat_yaw, top_down_quat

from envs.cameras import CAMERA_NAMES, WRIST_MOUNT_LINK, camera_configs, check_camera_names, human_render_camera_config
from envs.spec import TaskSpec, color_rgba

#: Gripper opening of the Panda (metres, both fingers) — objects to grasp must be narrower.
GRIPPER_MAX_OPENING = 0.08
#: Height of the TCP above a grasp point for the pre-grasp / post-lift keyframes.
PRE_GRASP_HEIGHT = 0.12


def variation_from_seed(seed: int, num_variations: int) -> int:
    """The variation an unspecified reset gets: a deterministic function of the seed."""
    return int(np.random.default_rng([int(seed), 0xDA]).integers(num_variations))


def keyframe(position, quat, open_gripper: bool | float, ignore_collisions: bool | float) -> np.ndarray:
    """A 9-d keyframe action ``(x, y, z, qw, qx, qy, qz, open, ignore_collisions)`` (float32)."""
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    q = np.asarray(quat, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or q.shape != (4,):
        raise ValueError(f"expected position (3,) and wxyz quaternion (4,), got {p.shape} and {q.shape}")
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    return np.concatenate([p, q, [float(open_gripper), float(ignore_collisions)]]).astype(np.float32)


class DNActTaskEnv(BaseEnv):
    """A task of the suite (single env, CPU sim, Panda). See the module docstring."""

    SUPPORTED_ROBOTS = ["panda"]
    SUPPORTED_REWARD_MODES = ("sparse", "none")
    SPEC: TaskSpec
    #: rebuild the scene when the variation changes (for variations that change geometry)
    RECONFIGURE_ON_VARIATION: bool = False

    def __init__(
        self,
        *args: Any,
        robot_uids: str = "panda",
        camera_names: tuple[str, ...] = CAMERA_NAMES,
        image_size: int = 128,
        robot_init_qpos_noise: float = 0.0,
        control_mode: str = "pd_joint_pos",
        num_envs: int = 1,
        **kwargs: Any,
    ) -> None:
        if not hasattr(type(self), "SPEC"):
            raise TypeError(f"{type(self).__name__} must define the class attribute SPEC (an envs.spec.TaskSpec)")
        if num_envs != 1:
            raise ValueError(f"{self.SPEC.env_id} runs one env per process (CPU sim), got num_envs={num_envs}")
        self.camera_names = check_camera_names(camera_names)
        if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or image_size < 1:
            raise ValueError(f"image_size must be a positive int, got {image_size!r}")
        self.image_size = int(image_size)
        if robot_init_qpos_noise < 0:
            raise ValueError(f"robot_init_qpos_noise must be >= 0, got {robot_init_qpos_noise}")
        self.robot_init_qpos_noise = float(robot_init_qpos_noise)
        self._variation: int | None = None
        self._scene_seed: int | None = None
        self._loaded_variation: int | None = None
        self._unseeded_rng = np.random.RandomState(2022)
        super().__init__(*args, robot_uids=robot_uids, control_mode=control_mode, num_envs=num_envs, **kwargs)

    # ------------------------------------------------------------------ variations / language
    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        """Words filling ``SPEC.language_template`` for a variation."""
        raise NotImplementedError(f"{cls.__name__} must implement variation_words")

    @classmethod
    def instruction_for(cls, variation: int) -> str:
        """The language instruction of a variation."""
        v = cls.SPEC.check_variation(variation)
        return cls.SPEC.instruction(cls.variation_words(v))

    @property
    def variation(self) -> int:
        """Variation index of the current episode."""
        if self._variation is None:
            raise RuntimeError(f"{self.SPEC.env_id}: reset the env before asking for its variation")
        return self._variation

    @property
    def scene_seed(self) -> int:
        """Seed of the current episode (with the variation, it decides the whole scene)."""
        if self._scene_seed is None:
            raise RuntimeError(f"{self.SPEC.env_id}: reset the env before asking for its seed")
        return self._scene_seed

    @property
    def instruction(self) -> str:
        """Language instruction of the current episode."""
        return self.instruction_for(self.variation)

    # ------------------------------------------------------------------ reset
    def reset(self, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset to the scene of ``(task, options["variation"], seed)``.

        ``seed=None`` draws one from the env's own generator; ``variation`` missing or None is
        chosen from the seed (``variation_from_seed``); an invalid one raises ``ValueError``.
        """
        options = dict(options or {})
        if seed is None:
            seed = int(self._unseeded_rng.randint(2**31))
        if isinstance(seed, (list, tuple, np.ndarray)):
            if len(seed) != 1:
                raise ValueError(f"{self.SPEC.env_id} is a single env; expected one seed, got {list(seed)}")
            seed = seed[0]
        seed = int(seed)
        variation = options.pop("variation", None)
        variation = variation_from_seed(seed, self.SPEC.num_variations) if variation is None else self.SPEC.check_variation(variation)
        self._variation = variation
        self._scene_seed = seed
        if self.RECONFIGURE_ON_VARIATION and self._loaded_variation is not None and self._loaded_variation != variation:
            options["reconfigure"] = True
        return super().reset(seed=seed, options=options)

    def task_rng(self, stream: int = 0) -> np.random.Generator:
        """A generator seeded from ``(env id, variation, seed, stream)`` — the episode's randomness."""
        key = zlib.crc32(self.SPEC.env_id.encode())
        return np.random.default_rng([key, self.variation, self.scene_seed, int(stream)])

    # ------------------------------------------------------------------ ManiSkill hooks
    @property
    def _default_sensor_configs(self):
        mount = self.agent.robot.links_map[WRIST_MOUNT_LINK] if "wrist" in self.camera_names else None
        return camera_configs(self.camera_names, self.image_size, wrist_mount=mount)

    @property
    def _default_human_render_camera_configs(self):
        return human_render_camera_config(512)

    def _load_agent(self, options: dict):
        import sapien

        super()._load_agent(options, sapien.Pose(p=[-0.615, 0, 0]))

    def _load_scene(self, options: dict):
        from mani_skill.utils.scene_builder.table import TableSceneBuilder

        self.table_scene = TableSceneBuilder(env=self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        self._load_task(options)
        self._loaded_variation = self._variation

    def _initialize_episode(self, env_idx, options: dict):
        self.table_scene.initialize(env_idx)
        self._init_task(self.task_rng(), self.variation)

    def _get_obs_extra(self, info: dict):
        return dict(tcp_pose=self.agent.tcp.pose.raw_pose)

    def compute_sparse_reward(self, obs: Any, action: Any, info: dict):
        return info["success"].float()

    # ------------------------------------------------------------------ task hooks
    def _load_task(self, options: dict) -> None:
        raise NotImplementedError(f"{type(self).__name__} must implement _load_task")

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        raise NotImplementedError(f"{type(self).__name__} must implement _init_task")

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Scripted expert: yields 9-d keyframe actions, each computed from the current state."""
        raise NotImplementedError(f"{type(self).__name__} must implement expert_keyframes")

    def evaluate(self) -> dict:
        raise NotImplementedError(f"{type(self).__name__} must implement evaluate")

    # ------------------------------------------------------------------ helpers for tasks
    def _physical_material(self, static_friction: float = 1.0, dynamic_friction: float = 1.0, restitution: float = 0.0):
        import sapien

        return sapien.pysapien.physx.PhysxMaterial(static_friction, dynamic_friction, restitution)

    def _build_box(
        self,
        name: str,
        half_size,
        color,
        body_type: str = "dynamic",
        density: float = 500.0,
        friction: float = 1.0,
        add_collision: bool = True,
        initial_z: float | None = None,
    ):
        """A box actor; ``color`` is a colour name of the paper's set or an RGBA list."""
        import sapien

        hs = [float(h) for h in np.broadcast_to(np.asarray(half_size, dtype=float), (3,))]
        rgba = color_rgba(color) if isinstance(color, str) else list(color)
        builder = self.scene.create_actor_builder()
        if add_collision:
            builder.add_box_collision(half_size=hs, material=self._physical_material(friction, friction), density=density)
        builder.add_box_visual(half_size=hs, material=sapien.render.RenderMaterial(base_color=rgba))
        builder.initial_pose = sapien.Pose(p=[0.0, 0.0, hs[2] if initial_z is None else initial_z])
        return self._build(builder, name, body_type)

    def _build(self, builder, name: str, body_type: str):
        if body_type == "dynamic":
            return builder.build(name=name)
        if body_type == "static":
            return builder.build_static(name=name)
        if body_type == "kinematic":
            return builder.build_kinematic(name=name)
        raise ValueError(f"body_type must be 'dynamic', 'static' or 'kinematic', got {body_type!r}")

    @staticmethod
    def set_actor_color(actor, color) -> None:
        """Recolour every visual shape of an actor or an articulation link (colour name or RGBA)."""
        import sapien

        rgba = color_rgba(color) if isinstance(color, str) else list(color)
        for obj in actor._objs:
            entity = obj.entity if hasattr(obj, "entity") else obj  # a link's objects are components of an entity
            body = entity.find_component_by_type(sapien.render.RenderBodyComponent)
            for shape in body.render_shapes:
                for part in shape.get_parts() if hasattr(shape, "get_parts") else [shape]:
                    part.material.set_base_color(rgba)

    @staticmethod
    def actor_pose(actor) -> tuple[np.ndarray, np.ndarray]:
        """World ``(position (3,), wxyz quaternion (4,))`` of an actor or link, as numpy."""
        raw = actor.pose.raw_pose.detach().cpu().numpy().reshape(-1, 7)[0].astype(np.float64)
        return raw[:3], raw[3:]

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """World ``(position, wxyz quaternion)`` of the Panda TCP."""
        return self.actor_pose(self.agent.tcp)

    @staticmethod
    def set_actor_pose(actor, position, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        import sapien

        actor.set_pose(sapien.Pose(p=[float(v) for v in position], q=[float(v) for v in quat]))

    def grasp_keyframes(self, position, quat, pre_height: float = PRE_GRASP_HEIGHT, lift_height: float | None = None) -> Iterator[np.ndarray]:
        """Top-down pick: pre-grasp above (collision-checked, open), grasp (close at the end), lift.

        A keyframe's gripper state is applied once its pose is reached (RLBench semantics), so
        the grasp keyframe moves with the gripper open and closes it on arrival.
        """
        p = np.asarray(position, dtype=float)
        yield keyframe(p + np.array([0.0, 0.0, pre_height]), quat, 1, 0)
        yield keyframe(p, quat, 0, 1)
        lift = pre_height if lift_height is None else lift_height
        yield keyframe(p + np.array([0.0, 0.0, lift]), quat, 0, 1)

    def grasp_tool_keyframes(self, tool, grip_offset, carry_height: float) -> Iterator[np.ndarray]:
        """``grasp_keyframes`` of a tool lying on the table (a stick, a broom): top-down at the tool-frame
        point ``grip_offset``, fingers across the tool's local x, lifting the TCP to ``carry_height``."""
        tp, tq = self.actor_pose(tool)
        grip = local_to_world(tp, tq, grip_offset)
        yield from self.grasp_keyframes(grip, top_down_quat(quat_yaw(tq)), lift_height=carry_height - grip[2])

    def held_tool_keyframe(self, tool, origin_xy, quat, z: float | None, ignore_collisions: bool) -> np.ndarray:
        """Keyframe (gripper closed) that moves a held tool's origin to ``(origin_xy, z)`` with orientation
        ``quat``, from the current tool and TCP poses; ``z=None`` keeps the tool's current height."""
        tp, tq = self.actor_pose(tool)
        target = np.array([*np.asarray(origin_xy, dtype=np.float64)[:2], tp[2] if z is None else z])
        p, q = carried_tcp_target((tp, tq), self.tcp_pose(), (target, quat))
        return keyframe(p, q, 0, ignore_collisions)
