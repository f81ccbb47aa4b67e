"""Shadowed rollouts (``dnact_rl.diagnose.rollouts``): the expert answers from the states the policy made, the first
keyframe off its path is found and counted by kind. On the evaluation tests' toy env, in milliseconds."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModuleBase

sys.path.insert(0, str(Path(__file__).parent / "evaluation"))
from toy_suite import TOY_TASKS, TOY_VARIATIONS, RecordingFactory, small_cfg  # noqa: E402

from dnact_rl import keys  # noqa: E402
from dnact_rl.diagnose.data import DiagnoseError  # noqa: E402
from dnact_rl.diagnose.rollouts import (  # noqa: E402
    ExpertShadow,
    KeyframeShadow,
    format_shadow,
    plot_shadow,
    quaternion_angle_deg,
    shadow_rollouts,
    summarise_shadow,
    write_shadow_csv,
)
from dnact_rl.evaluation import OraclePolicy  # noqa: E402


class PerturbedOracle(TensorDictModuleBase):
    """The oracle, with its keyframe ``at`` moved by ``shift`` (m) in x, or its gripper flag flipped there."""

    in_keys = [keys.KEYFRAME_INDEX]
    out_keys = [keys.ACTION]

    def __init__(self, at: int, shift: float = 0.0, flip_open: bool = False) -> None:
        super().__init__()
        self.oracle, self.at, self.shift, self.flip_open = OraclePolicy(), at, shift, flip_open

    def bind_env(self, env) -> None:
        self.oracle.bind_env(env)

    def forward(self, td):
        td = self.oracle(td)
        if int(td[keys.KEYFRAME_INDEX]) == self.at:
            a = td[keys.ACTION].clone()
            a[..., 0] += self.shift
            if self.flip_open:
                a[..., 7] = 1.0 - a[..., 7]
            td[keys.ACTION] = a
        return td


def _shadow(policy, split="validation", **kw):
    return shadow_rollouts(policy, small_cfg(), list(TOY_TASKS), split, env_factory=RecordingFactory(),
                           num_variations=TOY_VARIATIONS, **kw)


def test_the_oracle_stays_on_its_own_path_in_every_episode():
    eps = _shadow(OraclePolicy())
    assert len(eps) == 2 * 2 * 2 and all(e.success for e in eps)  # 2 tasks x 2 seeds x 2 validation episodes
    assert all(len(e.keyframes) == 3 and e.first_off(3.0, 10.0) is None for e in eps)
    assert all(kf.trans_cm == 0.0 and kf.rot_deg == 0.0 for e in eps for kf in e.keyframes)
    rows = summarise_shadow(eps)
    assert [r["task"] for r in rows] == [*TOY_TASKS, "all"]
    assert rows[-1]["on_path"] == rows[-1]["on_path_successes"] == 8 and rows[-1]["first_off"] == {}


def test_a_keyframe_moved_5cm_is_the_first_off_and_the_expert_answers_from_the_new_state():
    eps = _shadow(PerturbedOracle(at=1, shift=0.05))
    for e in eps:
        assert e.first_off(3.0, 10.0) == (1, "trans")
        assert e.keyframes[1].trans_cm == pytest.approx(5.0, abs=1e-4)
        # the waypoint was missed, so the expert asks for it again at k2 (its answer from the state the policy made)
        np.testing.assert_allclose(e.keyframes[2].expert, e.keyframes[1].expert)
        assert e.success and len(e.keyframes) == 4
    assert all(e.first_off(6.0, 10.0) is None for e in eps)  # inside a wider tolerance
    row = summarise_shadow(eps)[-1]
    assert row["first_off"] == {1: {"trans": 8}} and row["on_path"] == 0 and row["off_successes"] == 8
    assert set(row["trans_cm"]) == {0, 1}  # medians over the keyframes up to the first off one


def test_a_flipped_gripper_command_is_off_by_its_kind_first():
    eps = _shadow(PerturbedOracle(at=0, shift=0.05, flip_open=True))
    assert all(e.first_off(3.0, 10.0) == (0, "open") for e in eps)


def test_rotation_angle_ignores_the_quaternion_sign_and_summaries_reject_bad_tolerances():
    q = np.array([1.0, 0.0, 0.0, 0.0])
    half = np.array([np.cos(np.pi / 8), 0.0, 0.0, np.sin(np.pi / 8)])  # 45 degrees about z
    assert quaternion_angle_deg(q, -q) == pytest.approx(0.0, abs=1e-6)
    assert quaternion_angle_deg(q, half) == pytest.approx(45.0) == quaternion_angle_deg(q, -half)
    a = np.concatenate([[0.0, 0.0, 0.0], half, [1.0, 0.0]]).astype(np.float32)
    kf = KeyframeShadow(0, a, np.concatenate([[0.0, 0.0, 0.0], q, [1.0, 0.0]]).astype(np.float32))
    assert kf.off(3.0, 10.0) == "rot" and kf.off(3.0, 50.0) is None
    assert KeyframeShadow(1, a, None).off(3.0, 10.0) is None  # the expert had no keyframe left
    with pytest.raises(DiagnoseError, match="tolerances"):
        summarise_shadow([], trans_tol_cm=0.0)
    with pytest.raises(DiagnoseError, match="zero quaternion"):
        quaternion_angle_deg(np.zeros(4), q)


def test_an_unbound_shadow_says_so_and_the_reports_are_written(tmp_path):
    from tensordict import TensorDict

    with pytest.raises(DiagnoseError, match="bind_env"):
        ExpertShadow(OraclePolicy())(TensorDict({keys.KEYFRAME_INDEX: torch.tensor(0)}, batch_size=[]))
    eps = _shadow(PerturbedOracle(at=2, shift=0.1))
    rows = summarise_shadow(eps)
    text = format_shadow(rows)
    assert "ReachA" in text and "k2: 4 (trans 4)" in text
    csv_path = write_shadow_csv(eps, tmp_path / "r.csv")
    lines = csv_path.read_text().splitlines()
    assert len(lines) == 1 + sum(len(e.keyframes) for e in eps) and lines[0].startswith("task,variation,env_seed")
    assert plot_shadow(rows, tmp_path / "r.png").stat().st_size > 0


def test_the_train_split_replays_the_stored_demos_scenes(tmp_path):
    """``split="train"``: the first N demos of each task in the store, each played from its own env seed and
    variation (the scenes the policy was trained on); without a store, or for a task it lacks, a clear error."""
    import importlib.util

    from storage.demo_store import DemoStore

    spec = importlib.util.spec_from_file_location("synthetic_demos", Path(__file__).parent / "storage" / "synthetic_demos.py")
    synthetic = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(synthetic)
    store = DemoStore(tmp_path / "store")
    stored = {"Toy-ReachA-v0": [(3, 1), (7, 0), (9, 1)], "Toy-ReachB-v0": [(4, 2), (5, 0)]}
    for t, (task, demos) in enumerate(stored.items()):
        for seed, variation in demos:
            store.write_episode(**synthetic.synthetic_episode(env_id=task, seed=seed, task_id=t, variation=variation))
    eps = _shadow(OraclePolicy(), episodes=2, split="train", demos=tmp_path / "store")
    assert [(e.task, e.env_seed, e.variation) for e in eps] == [
        ("Toy-ReachA-v0", 3, 1), ("Toy-ReachA-v0", 7, 0), ("Toy-ReachB-v0", 4, 2), ("Toy-ReachB-v0", 5, 0)]
    assert all(e.success and e.first_off(3.0, 10.0) is None for e in eps)
    with pytest.raises(DiagnoseError, match="demo store"):
        _shadow(OraclePolicy(), episodes=2, split="train")
    empty = DemoStore(tmp_path / "empty")
    empty.write_episode(**synthetic.synthetic_episode(env_id="Toy-ReachA-v0", seed=0))
    with pytest.raises(DiagnoseError, match="no demos of Toy-ReachB-v0"):
        _shadow(OraclePolicy(), episodes=2, split="train", demos=tmp_path / "empty")
