"""PutInBowl: put the cube into the bowl of the named colour (one of three)."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import quat_yaw, top_down_quat, world_to_local
from envs.base import DNActTaskEnv, keyframe
from envs.spec import COLOR_NAMES, TaskSpec, color_rgba, distinct_colors
from envs.tasks._builders import TrayGeometry, build_tray, place_discs


@register_env("DNAct-PutInBowl-v0", max_episode_steps=2000)
class PutInBowlEnv(DNActTaskEnv):
    """
    **Task Description:**
    A cube and three square bowls of different colours are on the table. The robot must pick
    the cube up and drop it into the bowl whose colour the instruction names:
    "put the cube in the {color} bowl".

    **Randomizations:**
    - the bowls' xy positions in x in [-0.1, 0.15], y in [-0.25, 0.25] and the cube's in
      x in [-0.15, 0.08], y in [-0.15, 0.15], footprints at least 2 cm apart; yaws in [-30, 30] degrees
    - which of the three bowls has the named colour is random; the other two bowls get two
      other colours of the paper's set (a random rotation of the set)
    - the variation (0..19) decides the named colour (the paper's 20 colours, in order)

    **Success Conditions:**
    - the cube's centre lies inside the named bowl (over its floor, below its wall tops)
    - the cube is not grasped
    """

    SPEC = TaskSpec(
        env_id="DNAct-PutInBowl-v0",
        name="put_in_bowl",
        variation_type="color",
        num_variations=len(COLOR_NAMES),
        language_template="put the cube in the {color} bowl",
        description="pick a cube and put it into the bowl of the named colour",
        expected_keyframes=5,
    )
    num_bowls = 3
    cube_half = 0.02
    cube_color = (0.92, 0.86, 0.72, 1.0)
    bowl = TrayGeometry(slot_half=(0.055, 0.055), floor=0.006, wall_height=0.03, wall=0.008)
    bowl_region = ((-0.1, -0.25), (0.15, 0.25))
    cube_region = ((-0.15, -0.15), (0.08, 0.15))
    max_yaw = np.deg2rad(30)

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"color": COLOR_NAMES[cls.SPEC.check_variation(variation)]}

    # ------------------------------------------------------------------ scene
    def _load_task(self, options: dict) -> None:
        self.cube = self._build_box("cube", self.cube_half, self.cube_color, density=500.0)
        self.bowls = [build_tray(self, f"bowl_{i}", self.bowl, color_rgba("gray")) for i in range(self.num_bowls)]
        self._load_extra(options)

    def _load_extra(self, options: dict) -> None:
        """Hook for variants that add objects (built once, placed by ``_place_extra``)."""

    def _footprints(self) -> tuple[list, list[float]]:
        bowl_r = float(np.hypot(*self.bowl.outer_half))
        regions = [self.cube_region] + [self.bowl_region] * self.num_bowls
        radii = [self.cube_half * np.sqrt(2)] + [bowl_r] * self.num_bowls
        return regions, radii

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        regions, radii = self._footprints()
        xy = place_discs(rng, regions, radii, gap=0.02)
        yaws = rng.uniform(-self.max_yaw, self.max_yaw, size=len(xy))
        self.set_actor_pose(self.cube, [*xy[0], self.cube_half], [np.cos(yaws[0] / 2), 0, 0, np.sin(yaws[0] / 2)])
        for bowl, (x, y), yaw in zip(self.bowls, xy[1:], yaws[1:]):
            self.set_actor_pose(bowl, [x, y, 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        target = COLOR_NAMES[variation]
        self.target_bowl = int(rng.integers(self.num_bowls))
        others = iter(distinct_colors(target, self.num_bowls - 1, offset=int(rng.integers(1000))))
        self.bowl_colors = [target if i == self.target_bowl else next(others) for i in range(self.num_bowls)]
        for bowl, color in zip(self.bowls, self.bowl_colors):
            self.set_actor_color(bowl, color)
        self._place_extra(rng, xy)

    def _place_extra(self, rng: np.random.Generator, occupied: np.ndarray) -> None:
        """Hook for variants that add objects; ``occupied`` are the xy of cube and bowls."""

    # ------------------------------------------------------------------ success
    def _cube_in_bowl(self, index: int) -> bool:
        cube, _ = self.actor_pose(self.cube)
        p, q = self.actor_pose(self.bowls[index])
        return self.bowl.inside_slot(world_to_local(p, q, cube), 0)

    def evaluate(self) -> dict:
        inside = self._cube_in_bowl(self.target_bowl)
        grasped = self.agent.is_grasping(self.cube)
        success = torch.tensor([inside], device=grasped.device) & ~grasped
        return {"success": success, "cube_in_target": torch.tensor([inside])}

    # ------------------------------------------------------------------ expert
    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Grasp the cube from above, carry it over the named bowl, open."""
        cube, cq = self.actor_pose(self.cube)
        quat = top_down_quat(quat_yaw(cq), symmetry=np.pi / 2)
        lift = self.bowl.height + 0.06
        yield from self.grasp_keyframes(cube, quat, lift_height=lift)
        cube, _ = self.actor_pose(self.cube)
        tcp, tq = self.tcp_pose()
        bowl, _ = self.actor_pose(self.bowls[self.target_bowl])
        held = tcp[2] - cube[2]  # TCP above the cube centre while holding it
        drop_z = self.bowl.height + self.cube_half + 0.015 + held
        yield keyframe([bowl[0], bowl[1], drop_z], tq, 1, 0)
