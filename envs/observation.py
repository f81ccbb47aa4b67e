"""Camera images → the policy's observation: depth, point map, crop mask, camera matrices, proprio.

Everything here is plain numpy on already rendered sensor data, so it can be tested without a
simulator and reused by the demo store when it re-renders recorded states.

Conventions (see :mod:`dnact_rl.keys`):

* depth is metres along the camera's optical axis, 0 where invalid;
* intrinsics are 3×3 pinhole matrices in pixels, and pixel ``(row i, column j)`` is sampled at
  its centre ``(u, v) = (j + 0.5, i + 0.5)`` (SAPIEN puts the principal point of a W-wide
  image at ``W / 2``, the border between the two middle pixels);
* extrinsics are **camera-to-world, OpenCV** (x right, y down, z forward). ManiSkill reports
  ``cam2world_gl`` (OpenGL: x right, y up, z backward); :func:`gl_to_cv_cam2world` converts.

ManiSkill's shaders return depth as int16 **millimetres** (``-position.z``); 0 marks pixels
that saw nothing. :func:`depth_from_sensor` converts to metres and drops 0 and anything at or
beyond the camera's far plane.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from dnact_rl import keys
from dnact_rl.geometry import to_numpy

#: Proprioception layout (indices into keys.PROPRIO), P = 18.
PROPRIO_SLICES: dict[str, slice] = {
    "tcp_pos": slice(0, 3),
    "tcp_quat": slice(3, 7),
    "gripper_open": slice(7, 8),
    "qpos": slice(8, 17),
    "keyframe_index": slice(17, 18),
}
PROPRIO_DIM = 18

# OpenGL camera axes (x right, y up, z back) → OpenCV (x right, y down, z forward).
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def gl_to_cv_cam2world(cam2world_gl: np.ndarray) -> np.ndarray:
    """OpenGL camera-to-world ``(..., 4, 4)`` → OpenCV camera-to-world ``(..., 4, 4)`` (float32)."""
    m = np.asarray(cam2world_gl, dtype=np.float64)
    if m.shape[-2:] != (4, 4):
        raise ValueError(f"expected camera-to-world matrices of shape (..., 4, 4), got {m.shape}")
    return (m @ _GL_TO_CV).astype(np.float32)


def depth_from_sensor(depth_mm: np.ndarray, far: float) -> np.ndarray:
    """ManiSkill int16 millimetre depth ``(..., H, W)`` or ``(..., H, W, 1)`` → metres ``(..., H, W)``.

    Pixels with depth 0 (nothing hit) or ``>= far`` metres become 0 (invalid).
    """
    d = np.asarray(depth_mm)
    if d.ndim >= 3 and d.shape[-1] == 1:
        d = d[..., 0]
    if not np.issubdtype(d.dtype, np.integer):
        raise TypeError(f"expected integer millimetre depth (ManiSkill int16), got dtype {d.dtype}")
    if far <= 0:
        raise ValueError(f"far must be > 0, got {far}")
    metres = d.astype(np.float32) / 1000.0
    valid = (d > 0) & (metres < far)
    return np.where(valid, metres, 0.0).astype(np.float32)


def pixel_rays(intrinsics: np.ndarray, height: int, width: int) -> np.ndarray:
    """Camera-frame (OpenCV) directions with z = 1 through every pixel centre: ``(..., H, W, 3)``."""
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape[-2:] != (3, 3):
        raise ValueError(f"expected intrinsics of shape (..., 3, 3), got {k.shape}")
    j, i = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5, indexing="xy")  # (H, W)
    fx, fy = k[..., 0, 0, None, None], k[..., 1, 1, None, None]
    cx, cy = k[..., 0, 2, None, None], k[..., 1, 2, None, None]
    x = (j - cx) / fx
    y = (i - cy) / fy
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def depth_to_point_map(depth: np.ndarray, intrinsics: np.ndarray, cam2world: np.ndarray) -> np.ndarray:
    """Back-project depth to world points.

    depth: ``(C, H, W)`` metres (z along the optical axis); intrinsics ``(C, 3, 3)``;
    cam2world ``(C, 4, 4)`` OpenCV. Returns ``(C, H, W, 3)`` float32 world xyz (pixels with
    depth 0 land on the camera centre; use the mask).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 3:
        raise ValueError(f"expected depth of shape (C, H, W), got {depth.shape}")
    c, h, w = depth.shape
    k = np.asarray(intrinsics, dtype=np.float64)
    t = np.asarray(cam2world, dtype=np.float64)
    if k.shape != (c, 3, 3):
        raise ValueError(f"expected intrinsics of shape ({c}, 3, 3), got {k.shape}")
    if t.shape != (c, 4, 4):
        raise ValueError(f"expected cam2world of shape ({c}, 4, 4), got {t.shape}")
    cam_points = pixel_rays(k, h, w) * depth[..., None]  # (C, H, W, 3)
    world = np.einsum("cij,chwj->chwi", t[:, :3, :3], cam_points) + t[:, None, None, :3, 3]
    return world.astype(np.float32)


def crop_mask(point_map: np.ndarray, depth: np.ndarray, bounds) -> np.ndarray:
    """``(C, H, W)`` bool: valid depth and inside the workspace ``bounds`` ((lo xyz), (hi xyz))."""
    lo = np.asarray(bounds[0], dtype=np.float32)
    hi = np.asarray(bounds[1], dtype=np.float32)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
        raise ValueError(f"expected bounds ((x0, y0, z0), (x1, y1, z1)) with lower < upper, got {bounds!r}")
    if point_map.shape[:-1] != depth.shape or point_map.shape[-1] != 3:
        raise ValueError(f"expected point_map (C, H, W, 3) matching depth {depth.shape}, got {point_map.shape}")
    inside = np.all((point_map >= lo) & (point_map <= hi), axis=-1)
    return inside & (depth > 0)


def proprio_vector(tcp_pose: np.ndarray, gripper_open: float, qpos: np.ndarray, keyframe_index: int, max_keyframes: int) -> np.ndarray:
    """The ``(18,)`` proprioception vector (layout in :data:`PROPRIO_SLICES` / ``keys.PROPRIO``).

    tcp_pose: ``(7,)`` world position + wxyz quaternion (sign fixed to ``w >= 0``);
    gripper_open: the commanded gripper state (1 open, 0 closed); qpos: ``(9,)`` 7 arm + 2
    finger joints; keyframe_index / max_keyframes: the normalised time in ``[0, 1]``.
    """
    tcp_pose = np.asarray(tcp_pose, dtype=np.float32).reshape(-1)
    qpos = np.asarray(qpos, dtype=np.float32).reshape(-1)
    if tcp_pose.shape != (7,):
        raise ValueError(f"expected tcp_pose of shape (7,), got {tcp_pose.shape}")
    if qpos.shape != (9,):
        raise ValueError(f"expected qpos of shape (9,) (7 arm + 2 finger joints), got {qpos.shape}")
    if max_keyframes <= 0:
        raise ValueError(f"max_keyframes must be > 0, got {max_keyframes}")
    quat = tcp_pose[3:] / max(float(np.linalg.norm(tcp_pose[3:])), 1e-12)
    if quat[0] < 0:
        quat = -quat
    out = np.empty(PROPRIO_DIM, dtype=np.float32)
    out[PROPRIO_SLICES["tcp_pos"]] = tcp_pose[:3]
    out[PROPRIO_SLICES["tcp_quat"]] = quat
    out[PROPRIO_SLICES["gripper_open"]] = float(gripper_open)
    out[PROPRIO_SLICES["qpos"]] = qpos
    out[PROPRIO_SLICES["keyframe_index"]] = min(float(keyframe_index) / float(max_keyframes), 1.0)
    return out


def render_cameras(env: Any, camera_names: tuple[str, ...], segmentation: bool = False) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict[str, np.ndarray]]]:
    """Render the named sensors of a ManiSkill env now (any ``obs_mode``), once each.

    Hides the env's hidden objects (goal markers) first, as ManiSkill does. Returns
    ``(images, params)``: ``images[name]`` has ``rgb`` (H, W, 3) uint8, ``depth`` (H, W, 1)
    int16 mm (and ``segmentation`` (H, W, 1) int16 when asked); ``params[name]`` has
    ``intrinsic_cv`` (3, 3), ``cam2world_gl`` (4, 4) and ``far``.
    """
    base = env.unwrapped
    sensors = base._sensors
    missing = [n for n in camera_names if n not in sensors]
    if missing:
        raise KeyError(f"camera(s) {missing} not in the env's sensors {sorted(sensors)}")
    for obj in getattr(base, "_hidden_objects", []):
        obj.hide_visual()
    base.scene.update_render(update_sensors=True, update_human_render_cameras=False)
    images: dict[str, dict[str, np.ndarray]] = {}
    params: dict[str, dict[str, np.ndarray]] = {}
    for name in camera_names:
        sensors[name].capture()
    for name in camera_names:
        sensor = sensors[name]
        obs = sensor.get_obs(rgb=True, depth=True, position=False, segmentation=segmentation)
        images[name] = {k: to_numpy(v)[0] for k, v in obs.items()}
        p = sensor.get_params()
        params[name] = {
            "intrinsic_cv": to_numpy(p["intrinsic_cv"])[0].astype(np.float32),
            "cam2world_gl": to_numpy(p["cam2world_gl"])[0].astype(np.float32),
            "far": np.float32(sensor.config.far),
        }
    return images, params


def camera_observation(images: dict[str, dict[str, np.ndarray]], params: dict[str, dict[str, np.ndarray]], camera_names: tuple[str, ...], bounds) -> dict[str, np.ndarray]:
    """Stack per-camera renders into the observation arrays (keys from :mod:`dnact_rl.keys`).

    Returns ``RGB (C,H,W,3) uint8, DEPTH (C,H,W) float32 m, INTRINSICS (C,3,3),
    EXTRINSICS (C,4,4) OpenCV cam-to-world, POINT_MAP (C,H,W,3) world xyz, POINT_MASK (C,H,W)``.
    """
    if not camera_names:
        raise ValueError("expected at least one camera name, got none")
    rgb = np.stack([images[n]["rgb"][..., :3] for n in camera_names]).astype(np.uint8)
    depth = np.stack([depth_from_sensor(images[n]["depth"], float(params[n]["far"])) for n in camera_names])
    intr = np.stack([params[n]["intrinsic_cv"] for n in camera_names]).astype(np.float32)
    extr = gl_to_cv_cam2world(np.stack([params[n]["cam2world_gl"] for n in camera_names]))
    point_map = depth_to_point_map(depth, intr, extr)
    mask = crop_mask(point_map, depth, bounds)
    return {
        keys.RGB: rgb,
        keys.DEPTH: depth,
        keys.INTRINSICS: intr,
        keys.EXTRINSICS: extr,
        keys.POINT_MAP: point_map,
        keys.POINT_MASK: mask,
    }
