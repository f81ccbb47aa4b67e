"""Synthetic episodes in the demo-store format, for tests that must not need a simulator.

Two cameras look straight down at a table plane 1 m below them, so every pixel back-projects
inside the workspace; joint velocities have known stops and gripper changes.
"""
from __future__ import annotations

import numpy as np

from dnact_rl import keys

BOUNDS = ((-0.45, -0.5, -0.05), (0.55, 0.5, 0.95))


def camera_tensors(K: int, C: int = 2, size: int = 16):
    intr = np.array([[2 * size, 0, size / 2], [0, 2 * size, size / 2], [0, 0, 1]], np.float32)
    extr = np.eye(4, dtype=np.float32)
    extr[:3, :3] = np.diag([1.0, -1.0, -1.0])  # OpenCV z forward = world -z (looking down)
    extr[:3, 3] = [0.0, 0.0, 1.0]
    intrinsics = np.broadcast_to(intr, (K, C, 3, 3)).copy()
    extrinsics = np.broadcast_to(extr, (K, C, 4, 4)).copy()
    for c in range(C):
        extrinsics[:, c, 0, 3] = 0.1 * c
    depth = np.ones((K, C, size, size), np.float32)
    depth[:, :, 0, 0] = 0.0  # one invalid pixel per camera
    return depth, intrinsics, extrinsics


def synthetic_episode(env_id: str = "Synthetic-A-v0", seed: int = 0, task_id: int = 0, variation: int = 0,
                      num_keyframes: int = 3, C: int = 2, size: int = 16, action_seq_len: int = 4) -> dict:
    """Keyword arguments for ``DemoStore.write_episode`` of one synthetic episode."""
    rng = np.random.default_rng(seed + 1000 * (task_id + 1))
    seg = 10
    S = seg * (num_keyframes + 1)
    qvel = np.zeros((S, 9), np.float32)
    for k in range(num_keyframes):
        qvel[seg * k + 1: seg * k + 6, :7] = 0.5  # move, then rest: a stop at seg*k + 6
    gripper = np.ones(S, np.float32)
    tcp = np.zeros((S, 7), np.float32)
    tcp[:, :3] = rng.uniform(-0.2, 0.2, (S, 3))
    tcp[:, 3] = 1.0
    kf_frames = [seg * k + 6 for k in range(num_keyframes - 1)] + [S - 1]
    sample_frames = [0] + kf_frames[:-1]
    K = len(sample_frames)
    action = np.concatenate([tcp[kf_frames], gripper[kf_frames, None], np.zeros((K, 1), np.float32)], 1)
    action[-1, 7] = 0.0
    depth, intr, extr = camera_tensors(K, C, size)
    keyframes = {
        keys.RGB: rng.integers(0, 256, (K, C, size, size, 3), dtype=np.uint8),
        keys.DEPTH: depth,
        keys.INTRINSICS: intr,
        keys.EXTRINSICS: extr,
        keys.PROPRIO: rng.standard_normal((K, 18)).astype(np.float32),
        keys.KEYFRAME_INDEX: np.arange(K, dtype=np.int64),
        keys.ACTION: action,
        "frame": np.asarray(sample_frames, np.int64),
    }
    steps = {
        "qpos": rng.standard_normal((S, 9)).astype(np.float32),
        "qvel": qvel,
        "gripper_open": gripper,
        "tcp_pose": tcp,
        "action": rng.standard_normal((S, 8)).astype(np.float32),
        "state": rng.standard_normal((S, 40)).astype(np.float32),
        "keyframe_action": np.zeros((S, 9), np.float32),
    }
    meta = {
        "env_id": env_id, "task": env_id.split("-")[1], "task_id": task_id, "env_kwargs": {"camera_names": ["front", "wrist"][:C]},
        "seed": seed, "variation": variation, "instruction": f"do task {task_id} variation {variation}",
        "bounds": BOUNDS, "action_seq_len": action_seq_len, "max_keyframes": 12, "source": "synthetic",
    }
    return {"episode_id": f"{env_id}/seed{seed:06d}", "meta": meta, "steps": steps, "keyframes": keyframes}
