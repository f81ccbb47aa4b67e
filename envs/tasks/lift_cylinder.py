"""LiftCylinder: pick up the short or the tall one of two cylinders (size variation)."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import top_down_quat
from envs.base import DNActTaskEnv
from envs.spec import SIZES, TaskSpec
from envs.tasks._builders import build_upright_cylinder

#: Half heights (m) of the short and the tall cylinder, in the order of ``envs.spec.SIZES``.
HALF_HEIGHTS: tuple[float, float] = (0.03, 0.07)


@register_env("DNAct-LiftCylinder-v0", max_episode_steps=2000)
class LiftCylinderEnv(DNActTaskEnv):
    """
    **Task Description:**
    Two upright cylinders of the same colour and radius stand on the table, a short one (6 cm)
    and a tall one (14 cm). The robot must pick up the one the instruction names and lift it:
    "pick up the {size} cylinder".

    **Randomizations:**
    - the two cylinders' xy positions in x in [-0.12, 0.14], y in [-0.2, 0.2], at least 0.14 m apart
    - which of the two stands where is random (the positions are drawn independently of the size)
    - the variation (0: short, 1: tall) decides which cylinder to lift

    **Success Conditions:**
    - the bottom of the named cylinder is at least 0.07 m above the table
    - the other cylinder still stands on the table (its bottom below 0.01 m)
    """

    SPEC = TaskSpec(
        env_id="DNAct-LiftCylinder-v0",
        name="lift_cylinder",
        variation_type="size",
        num_variations=len(SIZES),
        language_template="pick up the {size} cylinder",
        description="pick up the short or the tall cylinder",
        expected_keyframes=3,
    )
    radius = 0.022
    half_heights = HALF_HEIGHTS
    color = (0.1, 0.45, 0.85, 1.0)
    region = ((-0.12, -0.2), (0.14, 0.2))
    min_separation = 0.14
    lift_height = 0.07

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"size": SIZES[cls.SPEC.check_variation(variation)]}

    def _load_task(self, options: dict) -> None:
        self.cylinders = [
            build_upright_cylinder(self, f"cylinder_{size}", self.radius, h, self.color)
            for size, h in zip(SIZES, self.half_heights)
        ]

    def _sample_positions(self, rng: np.random.Generator, count: int) -> np.ndarray:
        (x0, y0), (x1, y1) = self.region
        for _ in range(1000):
            xy = rng.uniform([x0, y0], [x1, y1], size=(count, 2))
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(count)
            if d.min() >= self.min_separation:
                return xy
        raise RuntimeError(f"{self.SPEC.env_id}: could not place {count} cylinders {self.min_separation} m apart in {self.region}")

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        xy = self._sample_positions(rng, len(self.cylinders))
        for cylinder, h, (x, y) in zip(self.cylinders, self.half_heights, xy):
            self.set_actor_pose(cylinder, [x, y, h])

    def _target_index(self) -> int:
        return self.variation

    def evaluate(self) -> dict:
        i = self._target_index()
        bottoms = [c.pose.p[..., 2] - h for c, h in zip(self.cylinders, self.half_heights)]
        lifted = bottoms[i] > self.lift_height
        others_down = torch.stack([b < 0.01 for k, b in enumerate(bottoms) if k != i]).all(dim=0)
        return {"success": lifted & others_down, "target_height": bottoms[i]}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Pre-grasp above the named cylinder's top, descend, close, lift."""
        i = self._target_index()
        p, _ = self.actor_pose(self.cylinders[i])
        grasp = np.array([p[0], p[1], p[2] + self.half_heights[i] - 0.025])
        yield from self.grasp_keyframes(grasp, top_down_quat(0.0), lift_height=self.lift_height + 0.06)
