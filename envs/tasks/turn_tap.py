"""TurnTap: turn the left or the right handle of a two-handled tap by a quarter turn."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import quat_yaw, top_down_quat, wrap_angle
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec

SIDES: tuple[str, ...] = ("left", "right")
#: a handle counts as turned beyond this angle (radians, either direction; the expert turns pi/2)
TURNED_ANGLE = 0.8 * np.pi / 2


@register_env("DNAct-TurnTap-v0", max_episode_steps=2000)
class TurnTapEnv(DNActTaskEnv):
    """
    **Task Description:**
    A tap with two handles (a bar on a vertical revolute joint each) stands on the table. The
    robot must turn the handle on the side the instruction names ("turn left tap" / "turn right
    tap"; left is the robot's left, +y) by a quarter turn.

    **Randomizations:**
    - the tap's position: x in [-0.05, 0.05], y in [-0.05, 0.05]; its yaw in [-20, 20] degrees
    - the variation (0 = left, 1 = right) decides which handle to turn

    **Success Conditions:**
    - the named handle's joint angle exceeds 0.8 * pi/2 in magnitude (either direction)
    """

    SPEC = TaskSpec(
        env_id="DNAct-TurnTap-v0",
        name="turn_tap",
        variation_type="placement",
        num_variations=len(SIDES),
        language_template="turn {side} tap",
        description="turn the named handle of a two-handled tap",
        expected_keyframes=3,
    )
    handle_spacing = 0.13  # distance of each handle from the tap's centre (m)
    stem_height = 0.09  # height of the handle joints above the table
    bar_half = (0.045, 0.009, 0.012)
    # the expert grasps the bar this far above its centre, where the fingertips clear the stem under it (docs/experiments.md)
    grasp_above_centre = 0.008

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"side": SIDES[cls.SPEC.check_variation(variation)]}

    def _load_task(self, options: dict) -> None:
        import sapien

        metal = sapien.render.RenderMaterial(base_color=[0.75, 0.75, 0.78, 1.0], metallic=0.8, roughness=0.3)
        builder = self.scene.create_articulation_builder()
        base = builder.create_link_builder()
        base.set_name("tap_base")
        base_half = [0.04, self.handle_spacing + 0.04, 0.02]
        base.add_box_collision(sapien.Pose([0, 0, base_half[2]]), half_size=base_half)
        base.add_box_visual(sapien.Pose([0, 0, base_half[2]]), half_size=base_half, material=metal)
        spout = [0.06, 0.015, 0.015]
        base.add_box_collision(sapien.Pose([-0.05, 0, 0.12]), half_size=spout)
        base.add_box_visual(sapien.Pose([-0.05, 0, 0.12]), half_size=spout, material=metal)
        base.add_cylinder_collision(sapien.Pose([0, 0, 0.07], [0.7071068, 0, 0.7071068, 0]), radius=0.018, half_length=0.05)
        base.add_cylinder_visual(sapien.Pose([0, 0, 0.07], [0.7071068, 0, 0.7071068, 0]), radius=0.018, half_length=0.05, material=metal)
        stem_len = self.stem_height - 2 * base_half[2] - self.bar_half[2]
        for side, sign in zip(SIDES, (1.0, -1.0)):
            y = sign * self.handle_spacing
            stem_pose = sapien.Pose([0, y, 2 * base_half[2] + stem_len / 2], [0.7071068, 0, 0.7071068, 0])
            base.add_cylinder_collision(stem_pose, radius=0.008, half_length=stem_len / 2)
            base.add_cylinder_visual(stem_pose, radius=0.008, half_length=stem_len / 2, material=metal)
            handle = builder.create_link_builder(base)
            handle.set_name(f"{side}_handle")
            color = [0.9, 0.1, 0.1, 1.0] if side == "left" else [0.1, 0.2, 0.9, 1.0]
            handle.add_box_collision(half_size=list(self.bar_half), material=self._physical_material(1.5, 1.5))
            handle.add_box_visual(half_size=list(self.bar_half), material=sapien.render.RenderMaterial(base_color=color))
            handle.add_cylinder_visual(sapien.Pose([0, 0, 0], [0.7071068, 0, 0.7071068, 0]), radius=0.014, half_length=self.bar_half[2] + 0.002, material=metal)
            handle.set_joint_name(f"{side}_joint")
            # joint x axis = world z (rotate the joint frame by +90 deg about y)
            handle.set_joint_properties(
                "revolute",
                limits=[[-np.pi, np.pi]],
                pose_in_parent=sapien.Pose([0, y, self.stem_height], [0.7071068, 0, -0.7071068, 0]),
                pose_in_child=sapien.Pose([0, 0, 0], [0.7071068, 0, -0.7071068, 0]),
                friction=0.05,
                damping=0.5,
            )
        builder.initial_pose = sapien.Pose([0, 0, 0])
        self.tap = builder.build(name="tap", fix_root_link=True)
        self.handles = [self.tap.links_map[f"{s}_handle"] for s in SIDES]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        x, y = rng.uniform([-0.05, -0.05], [0.05, 0.05])
        yaw = rng.uniform(-np.deg2rad(20), np.deg2rad(20))
        self.set_actor_pose(self.tap, [x, y, 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        self.tap.set_qpos(torch.zeros(1, 2))
        self.tap.set_qvel(torch.zeros(1, 2))

    def handle_angles(self) -> torch.Tensor:
        """(1, 2) joint angles of the left and right handles."""
        return self.tap.get_qpos()

    def evaluate(self) -> dict:
        angle = self.handle_angles()[:, self.variation]
        return {"success": angle.abs() > TURNED_ANGLE, "angle": angle}

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Grasp the handle bar across its width from above (its upper part: ``grasp_above_centre``), then rotate
        the wrist a quarter turn about the grasp."""
        handle = self.handles[self.variation]
        p, q = self.actor_pose(handle)

        bar_yaw = quat_yaw(q)  # the bar lies along the handle link's x axis
        grasp_yaw = wrap_angle(bar_yaw)
        grasp_yaw = (grasp_yaw + np.pi / 2) % np.pi - np.pi / 2  # gripper symmetry: nearest to rest
        yield keyframe(p + np.array([0.0, 0.0, 0.10]), top_down_quat(grasp_yaw), 1, 0)
        p, _ = self.actor_pose(handle)
        p = p + np.array([0.0, 0.0, self.grasp_above_centre])
        yield keyframe(p, top_down_quat(grasp_yaw), 0, 1)
        # always a quarter turn counter-clockwise (seen from above), as RLBench's expert: no 180° flip at tap yaw 0
        turn = np.pi / 2
        yield keyframe(p, top_down_quat(grasp_yaw + turn, symmetry=2 * np.pi), 0, 1)
