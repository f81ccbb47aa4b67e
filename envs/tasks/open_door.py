"""OpenDoor: open the left or the right door of a two-door cabinet (the paper's "open fridge")."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch

from mani_skill.utils.registration import register_env

from dnact_rl.geometry import axes_quat, quat_to_matrix
from envs.base import DNActTaskEnv, keyframe
from envs.spec import TaskSpec

SIDES: tuple[str, ...] = ("left", "right")
#: a door counts as open beyond this hinge angle (radians)
OPEN_ANGLE = 1.0
#: hinge angles the expert pulls the handle through
ARC_ANGLES = (0.4, 0.8, 1.2)
#: downward pitch of the expert's approach to the handle (radians)
APPROACH_PITCH = 0.95
#: how far (m) the grasping TCP stays short of the handle bar centre along the approach
GRASP_SETBACK = 0.012


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@register_env("DNAct-OpenDoor-v0", max_episode_steps=2000)
class OpenDoorEnv(DNActTaskEnv):
    """
    **Task Description:**
    A cabinet (fridge-like, built from boxes with SAPIEN's articulation builder) stands on
    the table with its front towards the robot. It has two doors on vertical revolute hinges,
    each with a vertical bar handle near its free edge. The robot must open the door the
    instruction names: "open the left door" / "open the right door" (left = robot's left, +y).

    **Randomizations:**
    - the cabinet's front-centre position: x in [0.08, 0.14], y in [-0.05, 0.05]; yaw in [-10, 10] degrees
    - the variation (0 = left, 1 = right) decides the door to open

    **Success Conditions:**
    - the named door's hinge angle exceeds 1.0 rad (about 57 degrees)
    """

    SPEC = TaskSpec(
        env_id="DNAct-OpenDoor-v0",
        name="open_door",
        variation_type="placement",
        num_variations=len(SIDES),
        language_template="open the {side} door",
        description="open the named door of a cabinet by its handle",
        expected_keyframes=5,
    )
    depth = 0.25
    width = 0.30  # both doors
    height = 0.32
    wall = 0.01
    door_thickness = 0.015
    handle_out = 0.045  # handle bar centre in front of the door's front face
    handle_inset = 0.03  # handle bar distance from the door's free edge
    handle_z = 0.17

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"side": SIDES[cls.SPEC.check_variation(variation)]}

    def _load_task(self, options: dict) -> None:
        import sapien

        white = sapien.render.RenderMaterial(base_color=[0.92, 0.92, 0.9, 1.0], roughness=0.6)
        grey = sapien.render.RenderMaterial(base_color=[0.35, 0.35, 0.38, 1.0], metallic=0.6, roughness=0.3)
        d, w, h, t = self.depth, self.width, self.height, self.wall
        builder = self.scene.create_articulation_builder()
        body = builder.create_link_builder()
        body.set_name("body")
        # local frame: origin at the front-bottom-centre, x into the cabinet, z up
        walls = [
            ([d / 2, 0, t / 2], [d / 2, w / 2, t / 2]),  # bottom
            ([d / 2, 0, h - t / 2], [d / 2, w / 2, t / 2]),  # top
            ([d - t / 2, 0, h / 2], [t / 2, w / 2, h / 2]),  # back
            ([d / 2, w / 2 - t / 2, h / 2], [d / 2, t / 2, h / 2]),  # left side
            ([d / 2, -w / 2 + t / 2, h / 2], [d / 2, t / 2, h / 2]),  # right side
            ([d / 2, 0, h / 2], [d / 2 - t, t / 4, h / 2 - t]),  # middle divider
        ]
        for p, hs in walls:
            body.add_box_collision(sapien.Pose(p), half_size=hs)
            body.add_box_visual(sapien.Pose(p), half_size=hs, material=white)
        door_w = w / 2 - 0.002
        door_h = h - 0.01
        # axis of positive (opening) rotation: left door swings about -z, right door about +z
        to_minus_z = [0.7071068, 0, 0.7071068, 0]
        to_plus_z = [0.7071068, 0, -0.7071068, 0]
        for side, sign, q_axis in (("left", 1.0, to_minus_z), ("right", -1.0, to_plus_z)):
            door = builder.create_link_builder(body)
            door.set_name(f"{side}_door")
            # door frame origin at the hinge (front outer edge), same orientation as the body at angle 0
            door_center = [-self.door_thickness / 2, -sign * door_w / 2, door_h / 2 + 0.005]
            door.add_box_collision(sapien.Pose(door_center), half_size=[self.door_thickness / 2, door_w / 2, door_h / 2])
            door.add_box_visual(sapien.Pose(door_center), half_size=[self.door_thickness / 2, door_w / 2, door_h / 2], material=white)
            hy = -sign * (door_w - self.handle_inset)
            bar = sapien.Pose([-self.handle_out, hy, self.handle_z])
            door.add_box_collision(bar, half_size=[0.008, 0.008, 0.055], material=self._physical_material(1.5, 1.5))
            door.add_box_visual(bar, half_size=[0.008, 0.008, 0.055], material=grey)
            for dz in (-0.045, 0.045):
                standoff = sapien.Pose([-(self.handle_out + self.door_thickness) / 2, hy, self.handle_z + dz])
                half = [(self.handle_out - self.door_thickness) / 2, 0.006, 0.006]
                door.add_box_collision(standoff, half_size=half)
                door.add_box_visual(standoff, half_size=half, material=grey)
            door.set_joint_name(f"{side}_hinge")
            door.set_joint_properties(
                "revolute",
                limits=[[0.0, 1.9]],
                pose_in_parent=sapien.Pose([0, sign * w / 2, 0], q_axis),
                pose_in_child=sapien.Pose([0, 0, 0], q_axis),
                friction=0.05,
                damping=1.0,
            )
        builder.initial_pose = sapien.Pose([0.3, 0, 0])
        self.cabinet = builder.build(name="cabinet", fix_root_link=True)
        self.doors = [self.cabinet.links_map[f"{s}_door"] for s in SIDES]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        x, y = rng.uniform([0.08, -0.05], [0.14, 0.05])
        yaw = rng.uniform(-np.deg2rad(10), np.deg2rad(10))
        self.set_actor_pose(self.cabinet, [x, y, 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        self.cabinet.set_qpos(torch.zeros(1, 2))
        self.cabinet.set_qvel(torch.zeros(1, 2))

    def door_angles(self) -> torch.Tensor:
        """(1, 2) hinge angles of the left and right doors (0 = closed, positive = open)."""
        return self.cabinet.get_qpos()

    def evaluate(self) -> dict:
        angle = self.door_angles()[:, self.variation]
        return {"success": angle > OPEN_ANGLE, "angle": angle}

    def handle_grasp(self, angle: float) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose (position, wxyz) grasping the named door's handle at hinge ``angle``."""
        p, q = self.actor_pose(self.cabinet)
        rc = quat_to_matrix(q)
        sign = 1.0 if self.variation == 0 else -1.0
        hinge = np.array([0.0, sign * self.width / 2, 0.0])
        door_w = self.width / 2 - 0.002
        arm = np.array([-self.handle_out, -sign * (door_w - self.handle_inset), self.handle_z])
        rot = _rot_z(-sign * angle)  # left door opens about -z, right about +z
        local = hinge + rot @ arm
        # approach the vertical bar horizontally but pitched down by APPROACH_PITCH: a level
        # approach would need the Panda's wrist (joint 6) beyond its limit this close to the base
        approach = rc @ rot @ np.array([np.cos(APPROACH_PITCH), 0.0, -np.sin(APPROACH_PITCH)])
        # the bar handle is symmetric under a half turn of the gripper: pick the closing sign that
        # keeps the Panda's wrist (joint 7) inside its range while the door swings
        closing = rc @ rot @ np.array([0.0, -1.0, 0.0])
        # the TCP stops short of the bar centre by GRASP_SETBACK so the fingertips clear the door
        return p + rc @ local - GRASP_SETBACK * approach, axes_quat(approach, closing)

    def expert_keyframes(self) -> Iterator[np.ndarray]:
        """Pre-grasp in front of the handle, grasp it, pull it round the hinge, let go."""
        pos, quat = self.handle_grasp(0.0)
        approach = quat_to_matrix(quat)[:, 2]
        yield keyframe(pos - 0.10 * approach, quat, 1, 0)
        pos, quat = self.handle_grasp(float(self.door_angles()[0, self.variation]))
        yield keyframe(pos, quat, 0, 1)
        for i, angle in enumerate(ARC_ANGLES):
            pos, quat = self.handle_grasp(angle)
            yield keyframe(pos, quat, 1 if i == len(ARC_ANGLES) - 1 else 0, 1)
