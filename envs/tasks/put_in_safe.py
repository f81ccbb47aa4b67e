"""PutInSafe: slide a banknote into the bottom, middle or top shelf of a safe."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import axes_quat, carried_tcp_target, local_to_world, quat_yaw, tilt_angle, world_to_local, yaw_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec
from envs.tasks._builders import ShelfGeometry, build_shelf_unit

#: Shelf words in variation order (shelf index = variation, 0 = bottom).
SHELF_WORDS: tuple[str, ...] = ("bottom", "middle", "top")


@register_env("DNAct-PutInSafe-v0", max_episode_steps=2000)
class PutInSafeEnv(DNActTaskEnv):
    """
    **Task Description:**
    A safe with three shelves stands on a plinth across the table, its open side facing the
    robot; in front of it a banknote (a flat 10 x 6 x 1.2 cm box) lies on a low stand,
    overhanging the stand's edge towards the robot. The robot must take the note from the stand
    (approaching horizontally, fingers closing across it), raise it to the shelf the instruction
    names and slide it in: "put the money away in the safe on the {shelf} shelf".

    **Randomizations:**
    - the safe's centre in x in [0.12, 0.17], y in [-0.15, 0.15], yaw in [-12, 12] degrees
    - the stand 0.13 to 0.17 m in front of the safe's opening, up to 3 cm to either side of its
      axis, its yaw within 10 degrees of the safe's
    - the variation (0: bottom, 1: middle, 2: top) decides the shelf

    **Success Conditions:**
    - the note's centre is inside the named shelf's compartment (behind the opening, between
      its floor and the next board)
    - the note lies roughly flat (tilt below 20 degrees) and is not grasped
    """

    SPEC = TaskSpec(
        env_id="DNAct-PutInSafe-v0",
        name="put_in_safe",
        variation_type="placement",
        num_variations=len(SHELF_WORDS),
        language_template="put the money away in the safe on the {shelf} shelf",
        description="slide a banknote onto the named shelf of a safe",
        expected_keyframes=6,
    )
    money_half = (0.05, 0.03, 0.006)
    money_color = (0.4, 0.68, 0.42, 1.0)
    stand_half = (0.035, 0.05, 0.02)
    stand_color = (0.72, 0.62, 0.46, 1.0)
    money_setback = 0.02  # note centre in front of the stand centre (so it overhangs by 3.5 cm)
    safe = ShelfGeometry(inner_half=(0.06, 0.1), gap=0.045, board=0.012, num_shelves=3, lift=0.058)
    safe_color = (0.33, 0.36, 0.42, 1.0)
    safe_region = ((0.12, -0.15), (0.17, 0.15))
    max_safe_yaw = np.deg2rad(12)
    stand_distance = (0.13, 0.17)  # stand centre in front of the safe's opening
    stand_offset = 0.03  # max sideways offset of the stand from the safe's axis
    grip_depth = 0.018  # how far behind the note's near edge the TCP holds it, along the approach
    insert_lift = 0.022  # note centre above the shelf floor while it is pushed in
    grasp_standoff = 0.08  # TCP distance behind the grasp pose for the approach
    insert_standoff = 0.13  # note distance in front of its final pose before it is pushed in (clears the opening)

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"shelf": SHELF_WORDS[cls.SPEC.check_variation(variation)]}

    def _load_task(self, options: dict) -> None:
        self.money = self._build_box("money", self.money_half, self.money_color, density=400.0, friction=1.0)
        self.stand = self._build_box("stand", self.stand_half, self.stand_color, body_type="kinematic")
        self.safe_unit = build_shelf_unit(self, "safe", self.safe, self.safe_color)
        self._load_extra(options)

    def _load_extra(self, options: dict) -> None:
        """Hook for variants that add objects."""

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        (x0, y0), (x1, y1) = self.safe_region
        safe_xy = rng.uniform([x0, y0], [x1, y1])
        safe_yaw = rng.uniform(-1, 1) * self.max_safe_yaw
        self.set_actor_pose(self.safe_unit, [*safe_xy, 0.0], yaw_quat(safe_yaw))
        front = -self.safe.outer_half[0] - rng.uniform(*self.stand_distance)
        stand = local_to_world([*safe_xy, 0.0], yaw_quat(safe_yaw), [front, rng.uniform(-1, 1) * self.stand_offset, self.stand_half[2]])
        stand_yaw = safe_yaw + rng.uniform(-1, 1) * np.deg2rad(10)
        self.set_actor_pose(self.stand, stand, yaw_quat(stand_yaw))
        money = local_to_world(stand, yaw_quat(stand_yaw), [-self.money_setback, 0.0, self.stand_half[2] + self.money_half[2]])
        self.set_actor_pose(self.money, money, yaw_quat(stand_yaw))
        self._place_extra(rng)

    def _place_extra(self, rng: np.random.Generator) -> None:
        """Hook for variants that add objects (after the safe, stand and note are placed)."""

    def evaluate(self) -> dict:
        mp, mq = self.actor_pose(self.money)
        sp, sq = self.actor_pose(self.safe_unit)
        inside = self.safe.inside(world_to_local(sp, sq, mp), self.variation)
        flat = tilt_angle(mq) <= np.deg2rad(20)
        grasped = self.agent.is_grasping(self.money)
        ok = torch.tensor([bool(inside and flat)], device=grasped.device) & ~grasped
        return {"success": ok, "inside": torch.tensor([bool(inside)])}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Approach the note's overhang horizontally, close, lift it off the stand, raise it in
        front of the named shelf, push it in and let go, back out."""
        mp, mq = self.actor_pose(self.money)
        heading = quat_yaw(mq)
        fwd = np.array([np.cos(heading), np.sin(heading), 0.0])
        quat = axes_quat(fwd, [np.sin(heading), -np.cos(heading), 0.0])
        grasp = mp - fwd * (self.money_half[0] - self.grip_depth)
        yield keyframe(grasp - fwd * self.grasp_standoff, quat, 1, 0)
        yield keyframe(grasp, quat, 0, 0)  # collision-checked: a detour must not sweep through the note
        yield keyframe(grasp + np.array([0.0, 0.0, 0.04]), quat, 0, 1)
        sp, sq = self.actor_pose(self.safe_unit)
        c = self.safe.compartment_center(self.variation)
        inner = local_to_world(sp, sq, [c[0] - 0.005, 0.0, c[2] + self.insert_lift])
        into = local_to_world(sp, sq, [1.0, 0.0, 0.0]) - sp
        target_q = yaw_quat(quat_yaw(sq))
        mp, mq = self.actor_pose(self.money)
        front = carried_tcp_target((mp, mq), self.tcp_pose(), (inner - into * self.insert_standoff, target_q))
        yield keyframe(*front, 0, 0)
        mp, mq = self.actor_pose(self.money)
        push = carried_tcp_target((mp, mq), self.tcp_pose(), (inner, target_q))
        yield keyframe(*push, 1, 1)
        yield keyframe(push[0] - into * self.grasp_standoff, push[1], 1, 1)
