"""PlaceWine: stand a wine bottle in the left, middle or right slot of a three-slot rack."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import carried_tcp_target, local_to_world, quat_yaw, tilt_angle, top_down_quat, world_to_local, yaw_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec
from envs.tasks._builders import TrayGeometry, build_tray, build_upright_cylinder, place_discs

#: Slot words, in variation order, and the rack slot each names (slot 0 is at the rack's -y,
#: the robot's right).
SLOT_WORDS: tuple[str, ...] = ("left", "middle", "right")
SLOT_OF_WORD: dict[str, int] = {"left": 2, "middle": 1, "right": 0}


@register_env("DNAct-PlaceWine-v0", max_episode_steps=2000)
class PlaceWineEnv(DNActTaskEnv):
    """
    **Task Description:**
    A wine bottle (a cylinder with a neck) stands on the table in front of a wooden rack with
    three square slots in a row, facing the robot. The robot must grasp the bottle by the neck
    and stand it in the slot the instruction names (left / middle / right as the robot sees it):
    "stack the wine bottle to the {slot} of the rack".

    **Randomizations:**
    - the rack's centre in x in [0.06, 0.14], y in [-0.08, 0.08], yaw in [-15, 15] degrees
    - the bottle's xy position in x in [-0.15, -0.02], y in [-0.25, 0.25], at least 3 cm from the rack
    - the variation (0: left, 1: middle, 2: right) decides the slot

    **Success Conditions:**
    - the bottle stands upright (tilt below 12 degrees) on the floor of the named slot, its axis
      within the slot's clearance of the slot centre
    - the bottle is not grasped
    """

    SPEC = TaskSpec(
        env_id="DNAct-PlaceWine-v0",
        name="place_wine",
        variation_type="placement",
        num_variations=len(SLOT_WORDS),
        language_template="stack the wine bottle to the {slot} of the rack",
        description="stand a bottle in the named slot of a wine rack",
        expected_keyframes=6,
    )
    bottle_radius = 0.024
    bottle_half_height = 0.06
    neck = (0.012, 0.05)  # radius, length
    bottle_color = (0.05, 0.3, 0.12, 1.0)
    rack = TrayGeometry(slot_half=(0.036, 0.036), floor=0.01, wall_height=0.05, wall=0.01, num_slots=3)
    rack_color = (0.55, 0.36, 0.2, 1.0)
    rack_region = ((0.06, -0.08), (0.14, 0.08))
    bottle_region = ((-0.15, -0.25), (-0.02, 0.25))
    max_rack_yaw = np.deg2rad(15)

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"slot": SLOT_WORDS[cls.SPEC.check_variation(variation)]}

    @property
    def bottle_height(self) -> float:
        return 2 * self.bottle_half_height + self.neck[1]

    def _load_task(self, options: dict) -> None:
        self.bottle = build_upright_cylinder(self, "bottle", self.bottle_radius, self.bottle_half_height, self.bottle_color, neck=self.neck)
        self.wine_rack = build_tray(self, "wine_rack", self.rack, self.rack_color)

    def _regions(self, rng: np.random.Generator) -> list:
        """Boxes ((x0, y0), (x1, y1)) the rack centre and the bottle are drawn from."""
        return [self.rack_region, self.bottle_region]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        radii = [float(np.hypot(*self.rack.outer_half)), self.bottle_radius]
        (rx, ry), (bx, by) = place_discs(rng, self._regions(rng), radii, gap=0.03)
        self.set_actor_pose(self.wine_rack, [rx, ry, 0.0], yaw_quat(rng.uniform(-1, 1) * self.max_rack_yaw))
        self.set_actor_pose(self.bottle, [bx, by, self.bottle_half_height])

    def _slot(self) -> int:
        return SLOT_OF_WORD[SLOT_WORDS[self.variation]]

    def evaluate(self) -> dict:
        bp, bq = self.actor_pose(self.bottle)
        rp, rq = self.actor_pose(self.wine_rack)
        local = world_to_local(rp, rq, bp) - self.rack.slot_center(self._slot())
        slack = self.rack.slot_half[0] - self.bottle_radius + 0.006
        in_slot = abs(local[0]) <= slack and abs(local[1]) <= slack
        standing = tilt_angle(bq) <= np.deg2rad(12) and local[2] - self.bottle_half_height <= 0.01
        grasped = self.agent.is_grasping(self.bottle)
        ok = torch.tensor([bool(in_slot and standing)], device=grasped.device) & ~grasped
        return {"success": ok, "in_slot": torch.tensor([bool(in_slot)])}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Grasp the neck from above, lift over the rack, lower into the slot, release, retreat."""
        bp, bq = self.actor_pose(self.bottle)
        neck_top = bp[2] - self.bottle_half_height + self.bottle_height
        grasp = np.array([bp[0], bp[1], neck_top - 0.02])
        lift = self.rack.height + 0.05 + (grasp[2] - (bp[2] - self.bottle_half_height))
        yield from self.grasp_keyframes(grasp, top_down_quat(0.0), lift_height=lift - grasp[2])
        rp, rq = self.actor_pose(self.wine_rack)
        slot = local_to_world(rp, rq, self.rack.slot_center(self._slot()))
        bp, bq = self.actor_pose(self.bottle)
        upright = yaw_quat(quat_yaw(bq))
        above = carried_tcp_target((bp, bq), self.tcp_pose(), (np.array([slot[0], slot[1], bp[2]]), upright))
        yield keyframe(*above, 0, 0)
        bp, bq = self.actor_pose(self.bottle)
        seat = carried_tcp_target((bp, bq), self.tcp_pose(), (np.array([slot[0], slot[1], slot[2] + self.bottle_half_height + 0.005]), upright))
        yield keyframe(*seat, 1, 1)
        yield keyframe(seat[0] + np.array([0.0, 0.0, 0.08]), seat[1], 1, 1)
