"""The four RGB-D cameras of the paper (front, left shoulder, right shoulder, wrist).

Placement follows RLBench's relative to the robot (Panda base at x = -0.615 facing +x, table
surface at z = 0, objects in about x in [-0.3, 0.3], y in [-0.35, 0.35]):

* ``front`` stands across the table and looks back at the robot and the workspace;
* ``left_shoulder`` / ``right_shoulder`` sit above and behind the robot base, to the robot's
  left (+y) and right (-y), looking down at the workspace;
* ``wrist`` is fixed to the Panda hand (at the pose of the RealSense ``camera_link`` of
  ManiSkill's ``panda_v3`` model) and looks along the gripper's approach axis.

Poses are SAPIEN camera poses (x forward, y left, z up); the OpenCV extrinsics the observation
code needs are derived from them by ManiSkill (``extrinsic_cv`` / ``cam2world_gl``).
"""
from __future__ import annotations

from typing import Any

import numpy as np

#: Fixed cameras: name -> (eye, target, vertical field of view in radians).
FIXED_CAMERAS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float], float]] = {
    "front": ((0.95, 0.0, 0.65), (-0.05, 0.0, 0.05), 0.9),
    "left_shoulder": ((-0.55, 0.6, 0.75), (0.05, -0.05, 0.0), 1.1),
    "right_shoulder": ((-0.55, -0.6, 0.75), (0.05, 0.05, 0.0), 1.1),
}
#: Wrist camera field of view (radians).
WRIST_FOV: float = 1.3
#: Link of the ``panda`` agent the wrist camera is mounted on (``panda_v2`` has no camera link).
WRIST_MOUNT_LINK: str = "panda_hand"
CAMERA_NAMES: tuple[str, ...] = ("front", "left_shoulder", "right_shoulder", "wrist")
NEAR: float = 0.01
FAR: float = 10.0


def wrist_camera_pose():
    """Pose of the wrist camera in the ``panda_hand`` frame (panda_v3's ``camera_link``).

    panda_v3: panda_hand -> camera_base_link: xyz (0.035, 0, 0.036), rpy (0, -pi/2, pi);
    camera_base_link -> camera_link: xyz (0, 0.02, 0.0115). The camera's x (forward) axis is the
    hand's z (approach) axis.
    """
    import sapien
    from transforms3d.euler import euler2quat

    base = sapien.Pose(p=[0.035, 0.0, 0.036], q=euler2quat(0.0, -np.pi / 2, np.pi, "sxyz"))
    return base * sapien.Pose(p=[0.0, 0.02, 0.0115])


def check_camera_names(camera_names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Validate camera names (known, unique, at least one) and return them as a tuple."""
    names = tuple(camera_names)
    if not names:
        raise ValueError(f"expected at least one camera name out of {CAMERA_NAMES}, got none")
    unknown = [n for n in names if n not in CAMERA_NAMES]
    if unknown:
        raise ValueError(f"unknown camera name(s) {unknown}; valid cameras: {', '.join(CAMERA_NAMES)}")
    if len(set(names)) != len(names):
        raise ValueError(f"camera names must be unique, got {names}")
    return names


def camera_configs(camera_names: tuple[str, ...], image_size: int, wrist_mount: Any | None = None) -> list:
    """ManiSkill ``CameraConfig``s for the named cameras, square ``image_size`` images.

    ``wrist_mount`` is the link the wrist camera is attached to (the Panda agent's
    ``robot.links_map["panda_hand"]``); it is required when ``"wrist"`` is requested.
    """
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils

    names = check_camera_names(camera_names)
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or image_size < 1:
        raise ValueError(f"image_size must be a positive int, got {image_size!r}")
    size = int(image_size)
    configs = []
    for name in names:
        if name == "wrist":
            if wrist_mount is None:
                raise ValueError("the wrist camera needs wrist_mount= (the Panda hand link) to be attached to")
            configs.append(
                CameraConfig(name, pose=wrist_camera_pose(), width=size, height=size, fov=WRIST_FOV, near=NEAR, far=FAR, mount=wrist_mount)
            )
        else:
            eye, target, fov = FIXED_CAMERAS[name]
            pose = sapien_utils.look_at(eye=list(eye), target=list(target))
            configs.append(CameraConfig(name, pose=pose, width=size, height=size, fov=fov, near=NEAR, far=FAR))
    return configs


def human_render_camera_config(image_size: int = 512):
    """A three-quarter view of the whole scene for videos and PNGs (not an observation)."""
    from mani_skill.sensors.camera import CameraConfig
    from mani_skill.utils import sapien_utils

    pose = sapien_utils.look_at(eye=[0.75, 0.85, 0.75], target=[-0.1, 0.0, 0.1])
    return CameraConfig("render_camera", pose=pose, width=image_size, height=image_size, fov=1.0, near=NEAR, far=FAR)
