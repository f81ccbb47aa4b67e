"""Keyframe extraction on synthetic trajectories whose stops and gripper changes are known."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnact_rl.data.keyframes import extract_keyframes, still_stretches

MOVING = 0.5


def _trajectory(S: int, moving: list[tuple[int, int]], noise: float = 0.02, seed: int = 0) -> np.ndarray:
    """(S, 7) joint velocities: |v| <= noise everywhere except MOVING inside the [a, b) ranges."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-noise, noise, (S, 7))
    for a, b in moving:
        v[a:b] = MOVING * np.sign(rng.standard_normal((b - a, 7)))
    return v


def test_known_stops_and_gripper_changes_are_exactly_the_keyframes():
    S = 140
    v = _trajectory(S, [(10, 30), (40, 60), (70, 90), (93, 95), (100, 120)])
    g = np.ones(S)
    g[62:130] = 0  # close at 62 (2 frames after arriving at 60), open again at 130
    # 30: stop; 62: arrive+close is one keyframe; 90: stop (the 2-frame flicker at 93 does not
    # split it); 120: stop; 130: release, redundant with the last frame (still until the end); 139: last
    assert extract_keyframes(v, g) == [30, 62, 90, 120, 139]


def test_long_slow_stretch_gives_one_keyframe():
    S = 100
    v = _trajectory(S, [(0, 20), (70, 90)])  # still from 20 to 69: 50 frames
    g = np.ones(S)
    assert extract_keyframes(v, g) == [20, 99]


def test_gripper_change_while_moving_and_far_from_stops():
    S = 80
    v = _trajectory(S, [(0, 30), (40, 80)])
    g = np.ones(S)
    g[55:] = 0  # closes mid-motion
    assert extract_keyframes(v, g) == [30, 55, 79]


def test_stop_right_after_gripper_change_is_merged_into_it():
    S = 80
    v = _trajectory(S, [(0, 33), (45, 80)])
    g = np.ones(S)
    g[30:] = 0  # change at 30, the arm comes to rest at 33 (within the 4-frame buffer)
    assert extract_keyframes(v, g) == [30, 79]
    # with no buffer the stop counts on its own
    assert extract_keyframes(v, g, stopped_buffer=0) == [30, 33, 79]


def test_rest_at_reset_is_not_a_keyframe():
    S = 50
    v = _trajectory(S, [(15, 50)])
    assert extract_keyframes(v, np.ones(S)) == [49]


def test_adjacent_last_two_keyframes_drop_the_earlier():
    S = 60
    v = _trajectory(S, [(0, 60)])
    g = np.ones(S)
    g[58:] = 0  # change at S - 2
    assert extract_keyframes(v, g) == [59]


def test_arriving_and_waiting_until_the_end_keeps_only_the_last_frame():
    S = 60
    v = _trajectory(S, [(0, 40)])
    assert extract_keyframes(v, np.ones(S)) == [59]


def test_threshold_is_strict_and_configurable():
    S = 40
    v = np.full((S, 7), 0.1)  # exactly the threshold: moving
    v[10:20] = 0.0
    assert extract_keyframes(v, np.ones(S)) == [10, 39]
    assert extract_keyframes(v, np.ones(S), velocity_threshold=0.2) == [39]


def test_torch_and_bool_inputs():
    S = 50
    v = torch.from_numpy(_trajectory(S, [(0, 20), (30, 50)]))
    g = torch.ones(S, dtype=torch.bool)
    assert extract_keyframes(v, g) == [20, 49]


def test_still_stretches_merge_short_gaps():
    v = _trajectory(30, [(5, 8), (15, 25)])
    assert still_stretches(v, 0.1, 4) == [(0, 14), (25, 29)]
    assert still_stretches(v, 0.1, 2) == [(0, 4), (8, 14), (25, 29)]


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match=r"expected qvel of shape \(S, J\)"):
        extract_keyframes(np.zeros(10), np.ones(10))
    with pytest.raises(ValueError, match=r"expected gripper_open of shape \(10,\)"):
        extract_keyframes(np.zeros((10, 7)), np.ones(9))
    with pytest.raises(ValueError, match="at least 2 frames"):
        extract_keyframes(np.zeros((1, 7)), np.ones(1))
    with pytest.raises(ValueError, match="non-finite"):
        extract_keyframes(np.full((5, 7), np.nan), np.ones(5))
    with pytest.raises(ValueError, match="stopped_buffer"):
        extract_keyframes(np.zeros((5, 7)), np.ones(5), stopped_buffer=-1)
