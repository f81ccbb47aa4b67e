"""Keyframe extraction on synthetic trajectories whose stops and gripper changes are known."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from dnact_rl.data.keyframes import arrival_frames, extract_keyframes, still_stretches

MOVING = 0.5


def _trajectory(S: int, moving: list[tuple[int, int]], settled: tuple[int, ...] = (), noise: float = 0.02, seed: int = 0) -> np.ndarray:
    """(S, 7) joint velocities: MOVING inside the [a, b) ranges, else 0.5..1 x noise, exactly 0 at ``settled``."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(0.5 * noise, noise, (S, 7)) * np.sign(rng.standard_normal((S, 7)))
    for a, b in moving:
        v[a:b] = MOVING * np.sign(rng.standard_normal((b - a, 7)))
    v[list(settled)] = 0.0
    return v


def test_known_stops_and_gripper_changes_are_exactly_the_keyframes():
    S = 140
    v = _trajectory(S, [(10, 30), (40, 60), (70, 90), (93, 95), (100, 120)], settled=(35, 64, 97, 125))
    g = np.ones(S)
    g[66:130] = 0  # close at 66 (the arm rests from 60 to 69), open again at 130 (resting from 120 to the end)
    # 35: the stillest frame of the stop 30..39; 66: arrive+close is one keyframe; 97: the stop 90..99
    # (the 2-frame flicker at 93 does not split it); 130 (release) and the stop 120.. are the last frame
    assert extract_keyframes(v, g) == [35, 66, 97, 139]


def test_stop_keyframe_is_the_stillest_frame_of_the_stretch():
    S = 60
    v = _trajectory(S, [(0, 10), (30, 60)])
    v[10:30] = np.linspace(0.09, 0.001, 20)[:, None]  # decelerating through the whole stretch
    v[25:30] = np.linspace(0.03, 0.08, 5)[:, None]  # and accelerating again from 25: 24 is the stillest
    assert extract_keyframes(v, np.ones(S)) == [24, 59]


def test_long_slow_stretch_gives_one_keyframe():
    S = 100
    v = _trajectory(S, [(0, 20), (70, 90)], settled=(44,))  # still from 20 to 69: 50 frames
    g = np.ones(S)
    assert extract_keyframes(v, g) == [44, 99]


def test_gripper_change_while_moving_and_far_from_stops():
    S = 80
    v = _trajectory(S, [(0, 30), (40, 80)], settled=(33,))
    g = np.ones(S)
    g[55:] = 0  # closes mid-motion
    assert extract_keyframes(v, g) == [33, 55, 79]


def test_stop_right_after_gripper_change_is_merged_into_it():
    S = 80
    v = _trajectory(S, [(0, 33), (45, 80)], settled=(40,))
    g = np.ones(S)
    g[30:] = 0  # change at 30, the arm comes to rest at 33 (within the 4-frame buffer)
    assert extract_keyframes(v, g) == [30, 79]
    # with no buffer the stop counts on its own
    assert extract_keyframes(v, g, stopped_buffer=0) == [30, 40, 79]


def test_long_settle_before_gripper_change_is_one_keyframe():
    S = 80
    v = _trajectory(S, [(0, 20), (45, 80)], settled=(25,))
    g = np.ones(S)
    g[35:] = 0  # still from 20, the gripper closes 15 frames later
    assert extract_keyframes(v, g) == [35, 79]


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
    g = np.ones(S)
    g[50:] = 0  # and releasing while waiting
    assert extract_keyframes(v, np.ones(S)) == [59]
    assert extract_keyframes(v, g) == [59]


def test_threshold_is_strict_and_configurable():
    S = 40
    v = np.full((S, 7), 0.1)  # exactly the threshold: moving
    v[10:20] = 0.05
    v[12] = 0.0
    assert extract_keyframes(v, np.ones(S)) == [12, 39]
    assert extract_keyframes(v, np.ones(S), velocity_threshold=0.2) == [39]


def test_torch_and_bool_inputs():
    S = 50
    v = torch.from_numpy(_trajectory(S, [(0, 20), (30, 50)], settled=(22,)))
    g = torch.ones(S, dtype=torch.bool)
    assert extract_keyframes(v, g) == [22, 49]


def test_still_stretches_merge_short_gaps():
    v = _trajectory(30, [(5, 8), (15, 25)])
    assert still_stretches(v, 0.1, 4) == [(0, 14), (25, 29)]
    assert still_stretches(v, 0.1, 2) == [(0, 4), (8, 14), (25, 29)]


def test_arrival_frames_are_stretch_starts():
    S = 80
    v = _trajectory(S, [(0, 30), (40, 80)], settled=(38,))
    g = np.ones(S)
    g[55:] = 0
    kfs = extract_keyframes(v, g)
    assert kfs == [38, 55, 79]
    assert arrival_frames(v, kfs) == [30, 55, 79]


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
