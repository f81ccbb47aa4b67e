"""OpenDoor: open the left or the right door of a two-door cabinet (a two-door take on the paper's "open fridge",
which envs/tasks/open_fridge.py builds on this module's :class:`HingedDoorEnv`)."""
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


class HingedDoorEnv(DNActTaskEnv):
    """Shared by the tasks whose door turns on a vertical revolute hinge and opens by a vertical bar handle near
    its free edge (OpenDoor, OpenFridge): building the cabinet and its doors, the success check and the expert.

    The articulation ``self.cabinet`` has its frame at the front-bottom-centre of its body (x into the cabinet, z up);
    a subclass builds it in ``_load_task`` with :meth:`_start_cabinet`, :meth:`_add_box_walls`, :meth:`_add_door`
    and :meth:`_finish_cabinet`, and names the door to open with :meth:`_target_door`.
    """

    door_thickness = 0.015
    handle_out = 0.045  # handle bar centre in front of the door's front face
    handle_inset = 0.03  # handle bar distance from the door's free edge
    handle_z = 0.17
    #: downward pitch of the expert's approach to the handle (radians)
    approach_pitch = APPROACH_PITCH

    def _target_door(self) -> tuple[int, float, float, float]:
        """The door to open: (joint index, sign (+1: opens about -z, hinge on the body's +y side; -1: about +z),
        hinge y in the body frame, door width)."""
        raise NotImplementedError(f"{type(self).__name__} must implement _target_door")

    # ------------------------------------------------------------------ scene
    def _start_cabinet(self):
        """(articulation builder, its root link "body", white material, grey metal material)."""
        import sapien

        white = sapien.render.RenderMaterial(base_color=[0.92, 0.92, 0.9, 1.0], roughness=0.6)
        grey = sapien.render.RenderMaterial(base_color=[0.35, 0.35, 0.38, 1.0], metallic=0.6, roughness=0.3)
        builder = self.scene.create_articulation_builder()
        body = builder.create_link_builder()
        body.set_name("body")
        return builder, body, white, grey

    @staticmethod
    def _add_box_walls(link, walls, material) -> None:
        """Add ``(centre, half size)`` boxes to a link, each a collision and a visual shape."""
        import sapien

        for p, hs in walls:
            link.add_box_collision(sapien.Pose(p), half_size=hs)
            link.add_box_visual(sapien.Pose(p), half_size=hs, material=material)

    @staticmethod
    def _shell_walls(depth: float, width: float, height: float, wall: float) -> list:
        """``(centre, half size)`` of the bottom, top, back and side walls of a box open at the front (local -x)."""
        d, w, h, t = depth, width, height, wall
        return [
            ([d / 2, 0, t / 2], [d / 2, w / 2, t / 2]),  # bottom
            ([d / 2, 0, h - t / 2], [d / 2, w / 2, t / 2]),  # top
            ([d - t / 2, 0, h / 2], [t / 2, w / 2, h / 2]),  # back
            ([d / 2, w / 2 - t / 2, h / 2], [d / 2, t / 2, h / 2]),  # left side
            ([d / 2, -w / 2 + t / 2, h / 2], [d / 2, t / 2, h / 2]),  # right side
        ]

    def _add_door(self, builder, body, name: str, sign: float, hinge_y: float, door_w: float, door_h: float, white, grey) -> None:
        """A door link ``{name}_door`` (joint ``{name}_hinge``) of width ``door_w`` and height ``door_h`` (from 5 mm
        above the body's bottom) hinged at ``(0, hinge_y)`` in front of the body, its free edge towards ``-sign * y``,
        with a vertical bar handle on two standoffs ``handle_inset`` from that edge at height ``handle_z``."""
        import sapien

        # axis of positive (opening) rotation: a door hinged on the +y side swings about -z, on the -y side about +z
        q_axis = [0.7071068, 0, 0.7071068, 0] if sign > 0 else [0.7071068, 0, -0.7071068, 0]
        door = builder.create_link_builder(body)
        door.set_name(f"{name}_door")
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
        door.set_joint_name(f"{name}_hinge")
        door.set_joint_properties(
            "revolute",
            limits=[[0.0, 1.9]],
            pose_in_parent=sapien.Pose([0, hinge_y, 0], q_axis),
            pose_in_child=sapien.Pose([0, 0, 0], q_axis),
            friction=0.05,
            damping=1.0,
        )

    def _finish_cabinet(self, builder, name: str):
        import sapien

        builder.initial_pose = sapien.Pose([0.3, 0, 0])
        return builder.build(name=name, fix_root_link=True)

    def _place_cabinet(self, rng: np.random.Generator, low, high, max_yaw_deg: float) -> None:
        """Front-centre (x, y) uniform in [low, high], yaw uniform within +-max_yaw_deg; every door closed and still."""
        x, y = rng.uniform(low, high)
        yaw = rng.uniform(-np.deg2rad(max_yaw_deg), np.deg2rad(max_yaw_deg))
        self.set_actor_pose(self.cabinet, [x, y, 0.0], [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
        dof = self.cabinet.get_qpos().shape[-1]
        self.cabinet.set_qpos(torch.zeros(1, dof))
        self.cabinet.set_qvel(torch.zeros(1, dof))

    # ------------------------------------------------------------------ success and expert
    def door_angle(self) -> torch.Tensor:
        """(1,) hinge angle of the door to open (0 = closed, positive = open)."""
        return self.cabinet.get_qpos()[:, self._target_door()[0]]

    def evaluate(self) -> dict:
        angle = self.door_angle()
        return {"success": angle > OPEN_ANGLE, "angle": angle}

    def handle_grasp(self, angle: float) -> tuple[np.ndarray, np.ndarray]:
        """TCP pose (position, wxyz) grasping the handle of the door to open at hinge ``angle``."""
        p, q = self.actor_pose(self.cabinet)
        rc = quat_to_matrix(q)
        _, sign, hinge_y, door_w = self._target_door()
        hinge = np.array([0.0, hinge_y, 0.0])
        arm = np.array([-self.handle_out, -sign * (door_w - self.handle_inset), self.handle_z])
        rot = _rot_z(-sign * angle)  # a door hinged on the +y side opens about -z, on the -y side about +z
        local = hinge + rot @ arm
        # approach the vertical bar horizontally but pitched down by approach_pitch: a level
        # approach would need the Panda's wrist (joint 6) beyond its limit this close to the base
        approach = rc @ rot @ np.array([np.cos(self.approach_pitch), 0.0, -np.sin(self.approach_pitch)])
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
        pos, quat = self.handle_grasp(float(self.door_angle()[0]))
        yield keyframe(pos, quat, 0, 1)
        for i, angle in enumerate(ARC_ANGLES):
            pos, quat = self.handle_grasp(angle)
            yield keyframe(pos, quat, 1 if i == len(ARC_ANGLES) - 1 else 0, 1)


@register_env("DNAct-OpenDoor-v0", max_episode_steps=2000)
class OpenDoorEnv(HingedDoorEnv):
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

    @classmethod
    def variation_words(cls, variation: int) -> dict[str, str]:
        return {"side": SIDES[cls.SPEC.check_variation(variation)]}

    def _load_task(self, options: dict) -> None:
        builder, body, white, grey = self._start_cabinet()
        d, w, h, t = self.depth, self.width, self.height, self.wall
        # local frame: origin at the front-bottom-centre, x into the cabinet, z up
        divider = ([d / 2, 0, h / 2], [d / 2 - t, t / 4, h / 2 - t])  # middle divider
        self._add_box_walls(body, [*self._shell_walls(d, w, h, t), divider], white)
        for side, sign in (("left", 1.0), ("right", -1.0)):
            self._add_door(builder, body, side, sign, sign * w / 2, w / 2 - 0.002, h - 0.01, white, grey)
        self.cabinet = self._finish_cabinet(builder, "cabinet")
        self.doors = [self.cabinet.links_map[f"{s}_door"] for s in SIDES]

    def _init_task(self, rng: np.random.Generator, variation: int) -> None:
        self._place_cabinet(rng, [0.08, -0.05], [0.14, 0.05], 10)

    def door_angles(self) -> torch.Tensor:
        """(1, 2) hinge angles of the left and right doors (0 = closed, positive = open)."""
        return self.cabinet.get_qpos()

    def _target_door(self) -> tuple[int, float, float, float]:
        sign = 1.0 if self.variation == 0 else -1.0
        return self.variation, sign, sign * self.width / 2, self.width / 2 - 0.002
