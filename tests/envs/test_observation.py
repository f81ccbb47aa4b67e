"""Observation processing: depth units, camera conventions, back-projection, crop, proprio, fused cloud accuracy."""
from __future__ import annotations

import numpy as np
import pytest

from dnact_rl import keys
from dnact_rl.config import EnvConfig
from envs.observation import (
    PROPRIO_DIM,
    PROPRIO_SLICES,
    camera_observation,
    crop_mask,
    depth_from_sensor,
    depth_to_point_map,
    gl_to_cv_cam2world,
    proprio_vector,
    render_cameras,
)

SLIDE_BLOCK = "DNAct-SlideBlock-v0"


def _look_at_cv(eye, target) -> np.ndarray:
    """OpenCV camera-to-world looking from eye at target (world z up)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def test_gl_to_cv_flips_camera_y_and_z_axes():
    gl = np.eye(4)
    gl[:3, 3] = [1.0, 2.0, 3.0]
    cv = gl_to_cv_cam2world(gl[None])[0]
    np.testing.assert_allclose(cv[:3, 0], [1, 0, 0])
    np.testing.assert_allclose(cv[:3, 1], [0, -1, 0])  # OpenCV y is down = -GL y
    np.testing.assert_allclose(cv[:3, 2], [0, 0, -1])  # OpenCV z is forward = -GL z
    np.testing.assert_allclose(cv[:3, 3], [1, 2, 3])
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        gl_to_cv_cam2world(np.eye(3))


def test_depth_from_sensor_converts_millimetres_and_drops_invalid():
    mm = np.array([[[0], [1500]], [[9999], [12000]]], dtype=np.int16)  # (H=2, W=2, 1)
    d = depth_from_sensor(mm, far=10.0)
    assert d.shape == (2, 2) and d.dtype == np.float32
    np.testing.assert_allclose(d, [[0.0, 1.5], [9.999, 0.0]], atol=1e-6)
    with pytest.raises(TypeError, match="integer millimetre"):
        depth_from_sensor(mm.astype(np.float32), far=10.0)


def test_depth_to_point_map_inverts_pinhole_projection():
    rng = np.random.default_rng(0)
    h = w = 24
    k = np.array([[20.0, 0, w / 2], [0, 22.0, h / 2], [0, 0, 1]])
    cam2world = _look_at_cv([0.8, 0.3, 0.6], [0.0, 0.0, 0.0])
    depth = rng.uniform(0.3, 1.5, size=(1, h, w))
    pm = depth_to_point_map(depth, k[None], cam2world[None])[0]
    # project back: world -> camera -> pixel centre
    world2cam = np.linalg.inv(cam2world)
    cam = pm.reshape(-1, 3) @ world2cam[:3, :3].T + world2cam[:3, 3]
    np.testing.assert_allclose(cam[:, 2], depth.reshape(-1), rtol=1e-5)
    uv = cam @ k.T
    uv = uv[:, :2] / uv[:, 2:]
    jj, ii = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    np.testing.assert_allclose(uv[:, 0], jj.reshape(-1), atol=1e-4)
    np.testing.assert_allclose(uv[:, 1], ii.reshape(-1), atol=1e-4)
    with pytest.raises(ValueError, match=r"\(C, H, W\)"):
        depth_to_point_map(depth[0], k[None], cam2world[None])


def test_crop_mask_keeps_valid_points_inside_bounds_only():
    pm = np.array([[[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.1, 0.1, 0.1]]]], dtype=np.float32)  # (1, 1, 3, 3)
    depth = np.array([[[1.0, 1.0, 0.0]]], dtype=np.float32)
    mask = crop_mask(pm, depth, ((-1, -1, -1), (1, 1, 1)))
    assert mask.tolist() == [[[True, False, False]]]
    with pytest.raises(ValueError, match="lower < upper"):
        crop_mask(pm, depth, ((1, 1, 1), (0, 0, 0)))


def test_proprio_vector_layout():
    tcp = np.array([0.1, 0.2, 0.3, -1.0, 0.0, 0.0, 0.0])  # w < 0 gets its sign fixed
    qpos = np.arange(9, dtype=np.float32)
    p = proprio_vector(tcp, 0.0, qpos, keyframe_index=5, max_keyframes=20)
    assert p.shape == (PROPRIO_DIM,) == (18,)
    np.testing.assert_allclose(p[PROPRIO_SLICES["tcp_pos"]], [0.1, 0.2, 0.3], atol=1e-7)
    np.testing.assert_allclose(p[PROPRIO_SLICES["tcp_quat"]], [1, 0, 0, 0])
    assert p[PROPRIO_SLICES["gripper_open"]][0] == 0.0
    np.testing.assert_allclose(p[PROPRIO_SLICES["qpos"]], qpos)
    assert p[PROPRIO_SLICES["keyframe_index"]][0] == pytest.approx(0.25)
    with pytest.raises(ValueError, match=r"qpos of shape \(9,\)"):
        proprio_vector(tcp, 1.0, qpos[:7], 0, 20)


# ----------------------------------------------------------------------------- with the simulator
@pytest.fixture(scope="module")
def sim():
    from envs.simulator import KeyframeSimulator

    s = KeyframeSimulator(SLIDE_BLOCK, EnvConfig(image_size=64), render=True)
    s.reset(seed=3, variation=0)
    yield s
    s.close()


@pytest.mark.sim
def test_point_map_matches_renderer_position_texture(sim):
    """Our depth → world back-projection agrees with SAPIEN's own per-pixel positions (mm quantised)."""
    base = sim.unwrapped
    images, params = render_cameras(base, sim.camera_names)
    obs = camera_observation(images, params, sim.camera_names, sim.config.bounds)
    for c, name in enumerate(sim.camera_names):
        sensor = base._sensors[name]
        pos = sensor.get_obs(rgb=False, depth=False, position=True, segmentation=False)["position"][0].numpy()  # GL camera frame, mm
        cam = pos.astype(np.float64) / 1000.0
        gl = params[name]["cam2world_gl"].astype(np.float64)
        world = cam @ gl[:3, :3].T + gl[:3, 3]
        valid = obs[keys.DEPTH][c] > 0
        assert valid.mean() > 0.5, f"{name}: only {valid.mean():.2f} of the pixels have depth"
        err = np.linalg.norm(world[valid] - obs[keys.POINT_MAP][c][valid], axis=-1)
        assert np.percentile(err, 99) < 0.003, f"{name}: 99th percentile error {np.percentile(err, 99):.4f} m"


@pytest.mark.sim
def test_fused_point_cloud_of_block_lies_where_simulator_says(sim):
    """Every camera's points on the block lie within one 1 cm voxel of the block's true box."""
    obs = sim.observe(segmentation=True)
    block = sim.unwrapped.block
    seg_id = int(block.per_scene_id[0])
    p, q = (np.asarray(v, dtype=np.float64) for v in sim.unwrapped.actor_pose(block))
    from dnact_rl.geometry import quat_to_matrix

    rot = quat_to_matrix(q)
    half = sim.unwrapped.block_half
    total = 0
    for c, name in enumerate(sim.camera_names):
        on_block = (obs["segmentation"][c] == seg_id) & obs[keys.POINT_MASK][c]
        pts = obs[keys.POINT_MAP][c][on_block].astype(np.float64)
        total += len(pts)
        if name == "wrist":
            continue  # the block may be out of the wrist camera's view
        assert len(pts) > 5, f"{name} sees only {len(pts)} block pixels"
        local = (pts - p) @ rot  # into the block frame
        outside = np.max(np.abs(local) - half, axis=-1)
        assert outside.max() < 0.01, f"{name}: a block point lies {outside.max():.4f} m outside the block"
    assert total > 20
    # the mask keeps only in-bounds points
    lo, hi = (np.asarray(b) for b in sim.config.bounds)
    kept = obs[keys.POINT_MAP][obs[keys.POINT_MASK]]
    assert np.all(kept >= lo - 1e-6) and np.all(kept <= hi + 1e-6)
    assert obs[keys.RGB].shape == (4, 64, 64, 3) and obs[keys.EXTRINSICS].shape == (4, 4, 4)
