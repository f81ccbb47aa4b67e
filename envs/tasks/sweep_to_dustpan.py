"""SweepToDustpan: sweep a cluster of dirt particles with a broom onto the short or the tall dustpan (size variation)."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import local_to_world, quat_yaw, world_to_local, yaw_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import SIZES, TaskSpec
from envs.tasks._builders import DustpanGeometry, LToolGeometry, build_dustpan, build_l_tool, place_discs

#: Handle heights (m above the table) of the short and the tall dustpan, in the order of ``envs.spec.SIZES``.
HANDLE_HEIGHTS: tuple[float, float] = (0.07, 0.17)


def _pan(handle_height: float) -> DustpanGeometry:
    return DustpanGeometry(floor_half=(0.06, 0.075), floor=0.003, ramp=0.035, back_height=0.035, side_height=0.02,
                           side_depth=0.035, wall=0.006, handle_height=handle_height)


@register_env("DNAct-SweepToDustpan-v0", max_episode_steps=2000)
class SweepToDustpanEnv(DNActTaskEnv):
    """
    **Task Description:**
    Five small dirt particles lie in a cluster on the table; beyond them (as seen from the
    robot) two dustpans of the same colour lie side by side, each open towards the dirt: a flat
    pan with a thin ramp at the front, a back wall, low side walls at the back and a handle
    post behind, one short (7 cm) and one tall (17 cm). A T-shaped broom (handle and a 12.5 cm
    wide head) lies beside the workspace. The robot must grasp the broom and sweep the dirt onto
    the dustpan the instruction names: "sweep dirt to the {size} dustpan".

    **Randomizations:**
    - the dirt cluster's centre in x in [-0.10, -0.05], y in [-0.02, 0.02]; the five particles
      (1.6 cm cubes) lie within 3 cm (per axis) of it, footprints at least 1 mm apart, random yaws
    - one dustpan lies on the robot's left, one on its right: each at 0.25 to 0.28 m from the
      cluster's centre, at a bearing of 28 to 34 degrees left / right of the x axis, facing the
      cluster (its axis within 2 degrees of the bearing); which of the two (short / tall) lies on
      the left is random
    - the broom lies parallel to the x axis on the robot's left or right (random), handle end
      x in [-0.26, -0.20], |y| in [0.25, 0.29], yaw in [-10, 10] degrees
    - the variation (0: short, 1: tall) decides the dustpan to sweep to

    **Success Conditions:**
    - every one of the five particles' centres lies over the named dustpan's floor plate (its
      12 x 15 cm footprint, the ramp excluded), below the top of its back wall: as in RLBench,
      all the dirt must be in the pan, so none is in the other dustpan or left on the table
    """

    SPEC = TaskSpec(
        env_id="DNAct-SweepToDustpan-v0",
        name="sweep_to_dustpan",
        variation_type="size",
        num_variations=len(SIZES),
        language_template="sweep dirt to the {size} dustpan",
        description="grasp a broom and sweep the dirt onto the short or the tall dustpan",
        expected_keyframes=6,
    )
    num_particles = 5
    particle_half = 0.008
    particle_color = (0.12, 0.1, 0.08, 1.0)
    cluster_region = ((-0.10, -0.02), (-0.05, 0.02))
    cluster_half = 0.03
    pans = tuple(_pan(h) for h in HANDLE_HEIGHTS)
    pan_color = (0.2, 0.45, 0.75, 1.0)
    pan_handle_color = (0.12, 0.12, 0.14, 1.0)
    broom = LToolGeometry(handle_length=0.18, hook_reach=0.05, width=0.025, height=0.03, hook_back=0.05)
    broom_color = (0.2, 0.65, 0.3, 1.0)
    grip_x = 0.07  # where along the handle the gripper holds the broom (tool frame)
    carry_height = 0.10  # TCP height while carrying the broom
    sweep_clearance = 0.008  # broom bottom above the table while sweeping (over the 3 mm pan floor)
    start_gap = 0.015  # between the head and the nearest particle when the head comes down
    end_offset = -0.015  # where the head's front face stops, along the pan's axis, from the named pan's centre
    max_shift = 0.01  # how far (m) the head's middle may be off the named pan's axis

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"size": SIZES[cls.SPEC.check_variation(variation)]}

    # ------------------------------------------------------------------ scene
    def _load_task(self, options: dict) -> None:
        self.particles = [
            self._build_box(f"dirt_{i}", self.particle_half, self.particle_color, density=300.0, friction=0.4)
            for i in range(self.num_particles)
        ]
        self.broom_tool = build_l_tool(self, "broom", self.broom, self.broom_color)
        self.dustpans = [build_dustpan(self, f"dustpan_{size}", g, self.pan_color, self.pan_handle_color) for size, g in zip(SIZES, self.pans)]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        c = rng.uniform(*self.cluster_region)
        h = self.cluster_half
        radius = self.particle_half * np.sqrt(2.0)
        xy = place_discs(rng, [((c[0] - h, c[1] - h), (c[0] + h, c[1] + h))] * self.num_particles, [radius] * self.num_particles, gap=0.001)
        for particle, (x, y) in zip(self.particles, xy):
            self.set_actor_pose(particle, [x, y, self.particle_half], yaw_quat(rng.uniform(-np.pi / 4, np.pi / 4)))
        self.left_index = int(rng.integers(len(self.dustpans)))  # which dustpan (0 short, 1 tall) lies on the robot's left (+y)
        for k, pan in enumerate(self.dustpans):
            side = 1.0 if k == self.left_index else -1.0
            bearing, dist = side * np.deg2rad(rng.uniform(28.0, 34.0)), rng.uniform(0.25, 0.28)
            xy = c + dist * np.array([np.cos(bearing), np.sin(bearing)])
            self.set_actor_pose(pan, [*xy, 0.0], yaw_quat(bearing + np.deg2rad(rng.uniform(-2.0, 2.0))))
        side = rng.choice([-1.0, 1.0])
        sx, sy = rng.uniform([-0.26, 0.25], [-0.20, 0.29])
        self.set_actor_pose(self.broom_tool, [sx, side * sy, self.broom.height / 2], yaw_quat(rng.uniform(-1, 1) * np.deg2rad(10)))

    # ------------------------------------------------------------------ success
    def particles_in(self, pan_index: int) -> list[bool]:
        """Per particle: whether its centre lies over dustpan ``pan_index``'s floor plate (0 short, 1 tall)."""
        pp, pq = self.actor_pose(self.dustpans[pan_index])
        geometry = self.pans[pan_index]
        return [geometry.inside(world_to_local(pp, pq, self.actor_pose(p)[0])) for p in self.particles]

    def evaluate(self) -> dict:
        named = self.particles_in(self.variation)
        other = self.particles_in(1 - self.variation)
        return {"success": torch.tensor([all(named)]), "in_named": torch.tensor([sum(named)]), "in_other": torch.tensor([sum(other)])}

    # ------------------------------------------------------------------ expert
    def _stroke(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(broom origin xy, broom quaternion, stroke direction): the stroke runs along the named
        pan's axis, the head's front face starts ``start_gap`` behind the dirt, its middle on the
        middle of the dirt (at most ``max_shift`` off the pan's axis)."""
        dirt = np.array([self.actor_pose(p)[0][:2] for p in self.particles])
        pan, pq = self.actor_pose(self.dustpans[self.variation])
        yaw = quat_yaw(pq)
        d, n = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        along, across = (dirt - pan[:2]) @ d, (dirt - pan[:2]) @ n
        shift = float(np.clip((across.min() + across.max()) / 2.0, -self.max_shift, self.max_shift))
        face = pan[:2] + d * (along.min() - self.particle_half * np.sqrt(2.0) - self.start_gap) + n * shift
        return face - d * self.broom.handle_length, yaw_quat(yaw), d

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Grasp the broom's handle, carry it behind the dirt, lower the head, sweep onto the named pan."""
        yield from self.grasp_tool_keyframes(self.broom_tool, [self.grip_x, 0.0, 0.0], self.carry_height)
        origin, q, d = self._stroke()
        yield self.held_tool_keyframe(self.broom_tool, origin, q, None, False)
        low = self.held_tool_keyframe(self.broom_tool, origin, q, self.broom.height / 2 + self.sweep_clearance, True)
        yield low
        bp, bq = self.actor_pose(self.broom_tool)
        face = local_to_world(bp, bq, [self.broom.handle_length, 0.0, 0.0])
        pan, _ = self.actor_pose(self.dustpans[self.variation])
        dist = float(np.dot(pan[:2] - face[:2], d)) + self.end_offset
        tcp_p, tcp_q = self.tcp_pose()
        yield keyframe([*(tcp_p[:2] + d * dist), low[2]], tcp_q, 0, 1)
