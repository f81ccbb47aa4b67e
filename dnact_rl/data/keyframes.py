"""Keyframe extraction from a demonstration (paper §3.1, PerAct's heuristic made exact).

The paper: "a frame is considered a keyframe if the joint velocities approach zero and the
gripper maintains a consistent open state", plus the frames where the gripper state changes
and the last frame. PerAct implements the "stopped" part with a 4-frame cool-down counter;
that rate-limits stops but still emits a keyframe every 5 frames during a long slow stretch,
and it looks at ``demo[i - 1]`` at ``i = 0`` (wrapping to the last frame). The rule here is
the same idea stated so that every slow stretch yields exactly one keyframe:

Given per-frame joint velocities ``qvel (S, J)`` and gripper open states ``gripper_open (S,)``:

1. **still** frames: ``max_j |qvel[i, j]| < velocity_threshold``. Runs of still frames
   separated by at most ``stopped_buffer`` moving frames are merged into one *still stretch*
   ``[a, b]`` (velocity noise around the threshold does not split a stop).
2. **gripper change**: every frame ``i ≥ 1`` with ``gripper_open[i] != gripper_open[i-1]`` is
   a keyframe.
3. **stop**: every still stretch gives one keyframe, at its *stillest* frame (smallest
   ``max_j |qvel|``, the earliest on ties) — the first still frame is still decelerating and
   the last one already accelerating towards the next target, both a few millimetres off the
   settled pose — unless
   * the stretch starts at frame 0 (the robot resting at reset), or
   * a gripper change lies in ``[a - stopped_buffer, b + stopped_buffer]``: the arm stopped to
     actuate the gripper, and the change is that stop's keyframe ("arrive and close" is one
     keyframe, however long the arm settles first), or
   * the stretch reaches the last frame (that stop is the last frame).
4. **last frame** ``S - 1`` is a keyframe.
5. Keyframes made redundant by the last frame are dropped: a gripper change after which the
   arm stays still until the end with no further change (the last frame has the same pose and
   gripper state), and a keyframe at ``S - 2`` (PerAct: "if the last two keyframes are
   adjacent, the earlier is dropped").

Frame 0 is never a keyframe: it is the initial observation whose target is the first keyframe.
The result is sorted and always ends with ``S - 1``.
"""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["arrival_frames", "extract_keyframes", "still_stretches"]


def _as_numpy(x: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    try:
        return np.asarray(x)
    except Exception as e:  # noqa: BLE001
        raise TypeError(f"{name} must be array-like, got {type(x).__name__}") from e


def still_stretches(qvel: np.ndarray | torch.Tensor, velocity_threshold: float = 0.1, stopped_buffer: int = 4) -> list[tuple[int, int]]:
    """Inclusive ``(start, end)`` frame ranges of the still stretches (rule 1 of the module docstring)."""
    v = _as_numpy(qvel, "qvel")
    if v.ndim != 2:
        raise ValueError(f"expected qvel of shape (S, J), got {v.shape}")
    still = np.abs(v).max(axis=1) < velocity_threshold if v.shape[1] else np.ones(len(v), bool)
    runs: list[list[int]] = []
    for i, s in enumerate(still):
        if not s:
            continue
        if runs and i - runs[-1][1] - 1 <= stopped_buffer:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return [(a, b) for a, b in runs]


def extract_keyframes(
    qvel: np.ndarray | torch.Tensor,
    gripper_open: np.ndarray | torch.Tensor,
    velocity_threshold: float = 0.1,
    stopped_buffer: int = 4,
) -> list[int]:
    """Keyframe frame indices of one demonstration (rules in the module docstring).

    Args:
        qvel: ``(S, J)`` joint velocities (rad/s) of every control step (J = 7 arm joints).
        gripper_open: ``(S,)`` gripper open state per step (compared exactly; bools, 0/1 or ±1).
        velocity_threshold: ``|qvel|`` below this on every joint counts as still.
        stopped_buffer: frames of cool-down / gap tolerance around a stop.

    Returns:
        Sorted frame indices in ``[1, S - 1]``, ending with ``S - 1``.
    """
    v = _as_numpy(qvel, "qvel")
    g = _as_numpy(gripper_open, "gripper_open")
    if v.ndim != 2:
        raise ValueError(f"expected qvel of shape (S, J), got {v.shape}")
    if g.shape != (v.shape[0],):
        raise ValueError(f"expected gripper_open of shape ({v.shape[0]},) to match qvel {v.shape}, got {g.shape}")
    if not (velocity_threshold > 0):
        raise ValueError(f"velocity_threshold must be > 0, got {velocity_threshold!r}")
    if not (isinstance(stopped_buffer, (int, np.integer)) and stopped_buffer >= 0):
        raise ValueError(f"stopped_buffer must be an int >= 0, got {stopped_buffer!r}")
    S = v.shape[0]
    if S < 2:
        raise ValueError(f"a demonstration needs at least 2 frames to have a keyframe, got {S}")
    if not np.isfinite(v).all():
        raise ValueError("qvel contains non-finite values")

    changes = [i for i in range(1, S) if g[i] != g[i - 1]]
    stretches = still_stretches(v, velocity_threshold, stopped_buffer)
    change_arr = np.asarray(changes, dtype=np.int64)

    speed = np.abs(v).max(axis=1) if v.shape[1] else np.zeros(S)
    keyframes = set(changes)
    for start, end in stretches:
        if start == 0 or end == S - 1:
            continue
        if change_arr.size and np.any((change_arr >= start - stopped_buffer) & (change_arr <= end + stopped_buffer)):
            continue
        keyframes.add(start + int(np.argmin(speed[start: end + 1])))
    keyframes.add(S - 1)

    # rule 5: drop keyframes made redundant by the last frame
    last_change = changes[-1] if changes else 0
    final = stretches[-1] if stretches and stretches[-1][1] == S - 1 else None
    out = []
    for k in sorted(keyframes):
        # arm still from k to the end and no gripper change after k: the same as the last frame
        redundant = final is not None and k < S - 1 and k >= final[0] and k >= last_change
        if not redundant:
            out.append(k)
    if len(out) > 1 and out[-2] == S - 2:
        out.pop(-2)
    return out


def arrival_frames(qvel: np.ndarray | torch.Tensor, keyframes: list[int], velocity_threshold: float = 0.1, stopped_buffer: int = 4) -> list[int]:
    """For each keyframe, the frame at which the arm arrived there: the first frame of the still
    stretch containing it, or the keyframe itself when the arm was moving.

    The stillest frame of a stop may already belong to the *next* motion's first control steps;
    what the motion *to* a keyframe was (e.g. its ignore_collisions flag) is read at its arrival.
    """
    stretches = still_stretches(qvel, velocity_threshold, stopped_buffer)
    out = []
    for k in keyframes:
        a = next((start for start, end in stretches if start <= k <= end), k)
        out.append(int(a))
    return out
