"""MeatOffGrill: take the steak or the chicken off the grill and put it on the table beside it."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import carried_tcp_target, local_to_world, quat_yaw, top_down_quat, world_to_local, yaw_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec
from envs.tasks._builders import GrillGeometry, build_grill, build_lying_capsule

#: Meat words in variation order.
MEATS: tuple[str, ...] = ("steak", "chicken")


@register_env("DNAct-MeatOffGrill-v0", max_episode_steps=2000)
class MeatOffGrillEnv(DNActTaskEnv):
    """
    **Task Description:**
    A grill (a dark box with bars on top) holds a steak (a flat box) on one half and a chicken
    drumstick (a capsule) on the other. The robot must pick up the piece the instruction names
    and put it down on the table beside the grill: "take the {meat} off the grill".

    **Randomizations:**
    - the grill's centre in x in [0.0, 0.1], y in [-0.06, 0.06], yaw in [-15, 15] degrees
    - which half of the grill (left / right) holds the steak is random; each piece lies at
      grill-frame x in [-0.03, 0.03], |y| in [0.05, 0.08], yaw within 30 degrees of the grill's
    - the variation (0: steak, 1: chicken) decides which piece to take off

    **Success Conditions:**
    - the named piece lies on the table (centre below 0.04 m) outside the grill's footprint
    - the other piece is still on the grill
    - the named piece is not grasped
    """

    SPEC = TaskSpec(
        env_id="DNAct-MeatOffGrill-v0",
        name="meat_off_grill",
        variation_type="category",
        num_variations=len(MEATS),
        language_template="take the {meat} off the grill",
        description="take the named piece of meat off the grill",
        expected_keyframes=5,
    )
    grill = GrillGeometry(half=(0.09, 0.13), height=0.05)
    steak_half = (0.04, 0.028, 0.01)
    steak_color = (0.55, 0.2, 0.15, 1.0)
    chicken_radius = 0.018
    chicken_half_length = 0.03
    chicken_color = (0.86, 0.63, 0.36, 1.0)
    grill_region = ((0.0, -0.06), (0.1, 0.06))
    max_grill_yaw = np.deg2rad(15)
    place_margin = 0.08  # where the piece is put down: this far beyond the grill's side edge

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"meat": MEATS[cls.SPEC.check_variation(variation)]}

    def _load_task(self, options: dict) -> None:
        self.grill_body = build_grill(self, "grill", self.grill)
        self.steak = self._build_box("steak", self.steak_half, self.steak_color, density=800.0, friction=1.0)
        self.chicken = build_lying_capsule(self, "chicken", self.chicken_radius, self.chicken_half_length, self.chicken_color)
        self.meats = [self.steak, self.chicken]
        self.rest_heights = [self.steak_half[2], self.chicken_radius]  # centre above the surface it lies on

    def _grill_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        (x0, y0), (x1, y1) = self.grill_region
        return rng.uniform([x0, y0], [x1, y1]), float(rng.uniform(-1, 1) * self.max_grill_yaw)

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        xy, yaw = self._grill_pose(rng)
        gq = yaw_quat(yaw)
        self.set_actor_pose(self.grill_body, [*xy, 0.0], gq)
        sides = rng.permutation([-1.0, 1.0])
        for meat, rest, side in zip(self.meats, self.rest_heights, sides):
            local = [rng.uniform(-0.03, 0.03), side * rng.uniform(0.05, 0.08), self.grill.height + rest + 0.001]
            self.set_actor_pose(meat, local_to_world([*xy, 0.0], gq, local), yaw_quat(yaw + rng.uniform(-1, 1) * np.deg2rad(30)))

    def _on_grill(self, index: int) -> tuple[bool, bool]:
        """(centre over the grill's footprint, centre above the grill's top) of piece ``index``."""
        gp, gq = self.actor_pose(self.grill_body)
        p, _ = self.actor_pose(self.meats[index])
        local = world_to_local(gp, gq, p)
        over = abs(local[0]) <= self.grill.half[0] + 0.01 and abs(local[1]) <= self.grill.half[1] + 0.01
        return bool(over), bool(local[2] > self.grill.height)

    def evaluate(self) -> dict:
        i = self.variation
        over, _ = self._on_grill(i)
        p, _ = self.actor_pose(self.meats[i])
        off = (not over) and p[2] < 0.04
        other_on = all(self._on_grill(k)[1] for k in range(len(self.meats)) if k != i)
        grasped = self.agent.is_grasping(self.meats[i])
        ok = torch.tensor([bool(off and other_on)], device=grasped.device) & ~grasped
        return {"success": ok, "off_grill": torch.tensor([bool(off)])}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Grasp the named piece from above, carry it past the grill's nearer side edge, release low, retreat."""
        meat = self.meats[self.variation]
        p, q = self.actor_pose(meat)
        grasp = p + np.array([0.0, 0.0, 0.004])
        yield from self.grasp_keyframes(grasp, top_down_quat(quat_yaw(q)), lift_height=0.1)
        gp, gq = self.actor_pose(self.grill_body)
        p, q = self.actor_pose(meat)
        local = world_to_local(gp, gq, p)
        side = 1.0 if local[1] >= 0 else -1.0
        dest = local_to_world(gp, gq, [local[0], side * (self.grill.half[1] + self.place_margin), 0.0])
        dest[2] = self.rest_heights[self.variation] + 0.02
        place = carried_tcp_target((p, q), self.tcp_pose(), (dest, yaw_quat(quat_yaw(q))))
        yield keyframe(*place, 1, 0)
        yield keyframe(place[0] + np.array([0.0, 0.0, 0.08]), place[1], 1, 1)
