"""StackBlocks: stack n blocks of the named colour (among distractor blocks of other colours)."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import quat_yaw, top_down_quat, wrap_angle
from envs.base import DNActTaskEnv, keyframe
from envs.spec import COLOR_NAMES, TaskSpec, distinct_colors

#: stack heights the instruction can ask for (variation v: colour v % 20, height STACK_HEIGHTS[v // 20])
STACK_HEIGHTS: tuple[int, ...] = (2, 3)
NUM_TARGET_BLOCKS = 3
NUM_DISTRACTORS = 3


def _quarter_turn(a: float) -> float:
    """``a`` reduced modulo pi/2 into [-pi/4, pi/4) (a square block's yaw symmetry)."""
    return float((a + np.pi / 4) % (np.pi / 2) - np.pi / 4)


@register_env("DNAct-StackBlocks-v0", max_episode_steps=4000)
class StackBlocksEnv(DNActTaskEnv):
    """
    **Task Description:**
    Six blocks lie on the table: three of the target colour and three distractors of other
    colours. The robot must build a stack of n blocks of the target colour:
    "stack {n} {color} blocks" (n = 2 or 3).

    **Randomizations:**
    - block positions: x in [-0.2, 0.15], y in [-0.22, 0.22], at least 0.1 m apart; yaw in [-45, 45] degrees
    - which blocks carry the target colour, and the distractor colours (3 distinct colours of
      the paper's 20 other than the target, from a random offset in the colour list)
    - the variation v decides the target colour (COLORS[v % 20]) and the height n (2 + v // 20)

    **Success Conditions:**
    - n blocks of the target colour form a column: one on the table, the others each one block
      higher, centres within 0.02 m in xy of the bottom block's; none is held by the gripper
    """

    SPEC = TaskSpec(
        env_id="DNAct-StackBlocks-v0",
        name="stack_blocks",
        variation_type="color",
        num_variations=len(COLOR_NAMES) * len(STACK_HEIGHTS),
        language_template="stack {n} {color} blocks",
        description="stack n blocks of the named colour among distractors",
        expected_keyframes=9,  # 6 for n = 2, 12 for n = 3
    )
    half = 0.02

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        v = cls.SPEC.check_variation(variation)
        return {"n": str(cls.stack_height(v)), "color": COLOR_NAMES[v % len(COLOR_NAMES)]}

    @classmethod
    def stack_height(cls, variation: int) -> int:
        return STACK_HEIGHTS[cls.SPEC.check_variation(variation) // len(COLOR_NAMES)]

    def _load_task(self, options: dict) -> None:
        self.blocks = [
            self._build_box(f"block_{i}", self.half, "white", density=400.0, friction=1.0)
            for i in range(NUM_TARGET_BLOCKS + NUM_DISTRACTORS)
        ]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        color = COLOR_NAMES[variation % len(COLOR_NAMES)]
        colors = [color] * NUM_TARGET_BLOCKS + distinct_colors(color, NUM_DISTRACTORS, offset=int(rng.integers(len(COLOR_NAMES))))
        order = rng.permutation(len(self.blocks))
        self.target_blocks = [self.blocks[i] for i in order[:NUM_TARGET_BLOCKS]]
        self.block_colors = {}
        positions: list[np.ndarray] = []
        while len(positions) < len(self.blocks):
            p = rng.uniform([-0.2, -0.22], [0.15, 0.22])
            if all(np.linalg.norm(p - q) >= 0.1 for q in positions):
                positions.append(p)
        for k, i in enumerate(order):
            block = self.blocks[i]
            self.set_actor_color(block, colors[k])
            self.block_colors[block.name] = colors[k]
            yaw = rng.uniform(-np.pi / 4, np.pi / 4)
            self.set_actor_pose(block, [*positions[k], self.half], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])

    def evaluate(self) -> dict:
        n = self.stack_height(self.variation)
        pos = torch.stack([b.pose.p[0] for b in self.target_blocks])  # (3, 3)
        grasped = torch.stack([self.agent.is_grasping(b)[0] for b in self.target_blocks]).any()
        level = (pos[:, 2] - self.half) / (2 * self.half)
        best = torch.zeros((), dtype=torch.long)
        for i in range(len(self.target_blocks)):
            if abs(float(level[i])) > 0.25:
                continue
            near = torch.linalg.norm(pos[:, :2] - pos[i, :2], dim=-1) < 0.02
            height = 1
            for k in range(1, n):
                if not bool((near & ((level - k).abs() < 0.25)).any()):
                    break
                height += 1
            best = torch.maximum(best, torch.tensor(height))
        success = (best >= n) & ~grasped
        return {"success": success.reshape(1), "stack_height": best.reshape(1)}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Pick each further target block and place it on top of the first (6 keyframes a block)."""
        n = self.stack_height(self.variation)
        centre = np.array([-0.05, 0.0])
        base = min(self.target_blocks, key=lambda b: np.linalg.norm(self.actor_pose(b)[0][:2] - centre))
        others = sorted((b for b in self.target_blocks if b is not base), key=lambda b: np.linalg.norm(self.actor_pose(b)[0][:2] - self.actor_pose(base)[0][:2]))
        for level, block in enumerate(others[: n - 1], start=1):
            p, q = self.actor_pose(block)
            grasp_yaw = _quarter_turn(quat_yaw(q))
            quat = top_down_quat(grasp_yaw, symmetry=np.pi / 2)
            grasp = p + np.array([0.0, 0.0, 0.005])
            carry_z = self.half * 2 * (level + 1) + 0.10
            yield keyframe(grasp + [0, 0, 0.10], quat, 1, 0)
            yield keyframe(grasp, quat, 0, 1)
            yield keyframe([grasp[0], grasp[1], carry_z], quat, 0, 1)
            # align the carried block with the base block: turn the wrist by the yaw difference
            bp, bq = self.actor_pose(base)
            _, cq = self.actor_pose(block)
            place_yaw = grasp_yaw + _quarter_turn(quat_yaw(bq) - quat_yaw(cq))
            place_quat = top_down_quat(wrap_angle(place_yaw), symmetry=2 * np.pi)
            place_z = bp[2] + 2 * self.half * level + 0.008
            yield keyframe([bp[0], bp[1], carry_z], place_quat, 0, 0)
            yield keyframe([bp[0], bp[1], place_z], place_quat, 1, 1)
            yield keyframe([bp[0], bp[1], place_z + 0.08], place_quat, 1, 1)
