"""DragStick: use an L-shaped stick to drag a cube onto the target of the named colour."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import quat_yaw, yaw_quat
from envs.base import DNActTaskEnv, keyframe
from envs.spec import COLOR_NAMES, TaskSpec, distinct_colors
from envs.tasks._builders import LToolGeometry, build_l_tool


@register_env("DNAct-DragStick-v0", max_episode_steps=2000)
class DragStickEnv(DNActTaskEnv):
    """
    **Task Description:**
    An L-shaped stick lies beside the workspace, a cube lies at the far side of the table and
    three flat square targets of different colours lie in a row between the cube and the robot.
    The robot must grasp the stick, hook the cube from behind and drag it onto the target whose
    colour the instruction names: "use the stick to drag the cube onto the {color} target".

    **Randomizations:**
    - the cube's xy position in x in [0.1, 0.18], y in [-0.06, 0.06], yaw in [-20, 20] degrees
    - the three targets lie at y about -0.15, 0, 0.15 (each jittered by up to 2 cm) and
      x in [-0.12, -0.08]; which of them has the named colour is random, the other two get two
      other colours of the paper's set
    - the stick lies parallel to the x axis on the robot's left or right (random), near end
      x in [-0.22, -0.16], |y| in [0.24, 0.28], yaw in [-10, 10] degrees
    - the variation (0..19) decides the named colour (the paper's 20 colours, in order)

    **Success Conditions:**
    - the cube's centre lies over the named target (within its 0.045 m half size per axis)
    - the cube is still on the table (centre below 0.03 m)
    """

    SPEC = TaskSpec(
        env_id="DNAct-DragStick-v0",
        name="drag_stick",
        variation_type="color",
        num_variations=len(COLOR_NAMES),
        language_template="use the stick to drag the cube onto the {color} target",
        description="grasp a stick and drag a cube with it onto the target of the named colour",
        expected_keyframes=6,
    )
    num_targets = 3
    cube_half = 0.02
    cube_color = (0.92, 0.86, 0.72, 1.0)
    target_half = 0.045
    tool = LToolGeometry(handle_length=0.26, hook_reach=0.07, width=0.025, height=0.03)
    tool_color = (0.3, 0.33, 0.4, 1.0)
    grip_x = 0.05  # where along the handle the gripper holds the stick (tool frame)
    carry_height = 0.10  # TCP height while carrying the stick
    hook_gap = 0.012  # clearance between the hook and the cube when the hook comes down
    drag_clearance = 0.003  # stick bottom above the table while dragging

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"color": COLOR_NAMES[cls.SPEC.check_variation(variation)]}

    # ------------------------------------------------------------------ scene
    def _load_task(self, options: dict) -> None:
        self.cube = self._build_box("cube", self.cube_half, self.cube_color, density=400.0, friction=1.0)
        self.stick = build_l_tool(self, "stick", self.tool, self.tool_color)
        self.targets = [
            self._build_box(f"target_{i}", [self.target_half, self.target_half, 0.0005], "gray", body_type="kinematic", add_collision=False)
            for i in range(self.num_targets)
        ]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        cx, cy = rng.uniform([0.1, -0.06], [0.18, 0.06])
        self.set_actor_pose(self.cube, [cx, cy, self.cube_half], yaw_quat(rng.uniform(-1, 1) * np.deg2rad(20)))
        ys = np.linspace(-0.15, 0.15, self.num_targets) + rng.uniform(-0.02, 0.02, size=self.num_targets)
        xs = rng.uniform(-0.12, -0.08, size=self.num_targets)
        for target, x, y in zip(self.targets, xs, ys):
            self.set_actor_pose(target, [x, y, 0.0005])
        side = rng.choice([-1.0, 1.0])
        sx, sy = rng.uniform([-0.22, 0.24], [-0.16, 0.28])
        self.set_actor_pose(self.stick, [sx, side * sy, self.tool.height / 2], yaw_quat(rng.uniform(-1, 1) * np.deg2rad(10)))
        target = COLOR_NAMES[variation]
        self.target_index = int(rng.integers(self.num_targets))
        others = iter(distinct_colors(target, self.num_targets - 1, offset=int(rng.integers(1000))))
        self.target_colors = [target if i == self.target_index else next(others) for i in range(self.num_targets)]
        for t, color in zip(self.targets, self.target_colors):
            self.set_actor_color(t, color)

    # ------------------------------------------------------------------ success
    def evaluate(self) -> dict:
        cube = self.cube.pose.p
        target = self.targets[self.target_index].pose.p
        on_target = (torch.abs(cube[..., :2] - target[..., :2]) <= self.target_half).all(dim=-1)
        on_table = cube[..., 2] < 0.03
        return {"success": on_target & on_table, "distance": torch.linalg.norm(cube[..., :2] - target[..., :2], dim=-1)}

    # ------------------------------------------------------------------ expert
    def _hook_pose(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(stick origin xy, stick quaternion, drag direction) that put the hook just behind the
        cube, its inner face perpendicular to the cube → target direction."""
        cube, cq = self.actor_pose(self.cube)
        target, _ = self.actor_pose(self.targets[self.target_index])
        d = target[:2] - cube[:2]
        d /= np.linalg.norm(d)
        heading = float(np.arctan2(-d[1], -d[0]))  # the stick points from the target past the cube
        rel = quat_yaw(cq) - heading
        extent = self.cube_half * (abs(np.cos(rel)) + abs(np.sin(rel)))  # cube half extent along d
        local = np.array([self.tool.hook_inner_x - extent - self.hook_gap, self.tool.hook_mid_y])
        c, s = np.cos(heading), np.sin(heading)
        origin = cube[:2] - np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
        return origin, yaw_quat(heading), d

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Grasp the handle, carry the stick over the cube, lower the hook behind it, drag."""
        yield from self.grasp_tool_keyframes(self.stick, [self.grip_x, 0.0, 0.0], self.carry_height)
        origin, q, d = self._hook_pose()
        yield self.held_tool_keyframe(self.stick, origin, q, None, False)
        low = self.held_tool_keyframe(self.stick, origin, q, self.tool.height / 2 + self.drag_clearance, True)
        yield low
        cube, _ = self.actor_pose(self.cube)
        target, _ = self.actor_pose(self.targets[self.target_index])
        dist = float(np.dot(target[:2] - cube[:2], d)) + self.hook_gap
        tcp_p, tcp_q = self.tcp_pose()
        yield keyframe([*(tcp_p[:2] + d * dist), low[2]], tcp_q, 0, 1)
