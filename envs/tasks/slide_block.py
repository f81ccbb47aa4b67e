"""SlideBlock: push a block onto the flat target of the named colour."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import top_down_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec

#: The four target colours (variation v: the block goes to TARGET_COLORS[v]).
TARGET_COLORS: tuple[str, ...] = ("red", "lime", "blue", "yellow")
#: Directions (unit xy) from the block to the four target slots: front, back, left, right.
SLOT_DIRECTIONS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


@register_env("DNAct-SlideBlock-v0", max_episode_steps=2000)
class SlideBlockEnv(DNActTaskEnv):
    """
    **Task Description:**
    A block lies on the table, surrounded by four flat square targets (red, lime, blue,
    yellow), one on each side. The robot must slide (push, not carry) the block onto the
    target whose colour the instruction names: "slide the block to the {color} target".

    **Randomizations:**
    - the block's xy position in x in [-0.12, -0.02], y in [-0.06, 0.06], yaw in [-10, 10] degrees
    - which target colour lies on which side (front / back / left / right) is a random permutation
    - each target's distance from the block is in [0.15, 0.18] m
    - the variation (0..3) decides the colour to slide to

    **Success Conditions:**
    - the block's centre lies within 0.035 m (per axis) of the named target's centre, and the
      block is still flat on the table (z below 0.03 m)
    """

    SPEC = TaskSpec(
        env_id="DNAct-SlideBlock-v0",
        name="slide_block",
        variation_type="color",
        num_variations=len(TARGET_COLORS),
        language_template="slide the block to the {color} target",
        description="push a block onto the target of the named colour",
        expected_keyframes=4,
    )
    block_half = 0.02
    target_half = 0.045
    push_height = 0.018

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"color": TARGET_COLORS[cls.SPEC.check_variation(variation)]}

    def _load_task(self, options: dict) -> None:
        self.block = self._build_box("block", self.block_half, [0.55, 0.35, 0.2, 1.0], density=300.0, friction=0.5)
        self.targets = [
            self._build_box(f"target_{c}", [self.target_half, self.target_half, 0.001], c, body_type="kinematic", add_collision=False)
            for c in TARGET_COLORS
        ]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        bx, by = rng.uniform([-0.12, -0.06], [-0.02, 0.06])
        yaw = rng.uniform(-np.deg2rad(10), np.deg2rad(10))
        self.set_actor_pose(self.block, [bx, by, self.block_half], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        slots = rng.permutation(len(SLOT_DIRECTIONS))
        dists = rng.uniform(0.15, 0.18, size=len(TARGET_COLORS))
        for target, slot, dist in zip(self.targets, slots, dists):
            x, y = np.array([bx, by]) + SLOT_DIRECTIONS[slot] * dist
            self.set_actor_pose(target, [x, y, 0.001])

    def _target(self):
        return self.targets[self.variation]

    def evaluate(self) -> dict:
        block = self.block.pose.p
        target = self._target().pose.p
        inside = (torch.abs(block[..., :2] - target[..., :2]) < 0.035).all(dim=-1)
        flat = block[..., 2] < 0.03
        return {"success": inside & flat, "distance": torch.linalg.norm(block[..., :2] - target[..., :2], dim=-1)}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Close the gripper behind the block, lower it, push through to the target, lift."""
        block, _ = self.actor_pose(self.block)
        target, _ = self.actor_pose(self._target())
        d = target[:2] - block[:2]
        d /= np.linalg.norm(d)
        quat = top_down_quat(float(np.arctan2(d[1], d[0])))
        start = block[:2] - d * (self.block_half + 0.035)
        yield keyframe([*start, 0.10], quat, 0, 0)
        yield keyframe([*start, self.push_height], quat, 0, 0)
        # re-read the block: the descent may have nudged it
        block, _ = self.actor_pose(self.block)
        target, _ = self.actor_pose(self._target())
        d = target[:2] - block[:2]
        dist = np.linalg.norm(d)
        d /= dist
        end = target[:2] - d * (self.block_half + 0.01)
        yield keyframe([*end, self.push_height], quat, 0, 1)
        yield keyframe([*end, 0.10], quat, 0, 0)
