"""Checkpoint selection: the highest mean validation success wins, ties go to the later checkpoint."""
from __future__ import annotations

import pytest

from dnact_rl.evaluation.results import EvaluationError
from dnact_rl.evaluation.selection import best_checkpoint, checkpoint_step, validation_curve
from toy_suite import synthetic


def test_best_checkpoint_is_the_highest_validation_mean_and_ties_go_to_the_later_one(tmp_path):
    val = {tmp_path / "step_000002": synthetic({0: [True, False]}), tmp_path / "step_000004": synthetic({0: [True, True]}),
           tmp_path / "step_000006": synthetic({0: [True, True]}), tmp_path / "step_000008": synthetic({0: [False, False]})}
    assert best_checkpoint(val) == tmp_path / "step_000006"
    assert validation_curve(val) == [(2, 0.5), (4, 1.0), (6, 1.0), (8, 0.0)]
    with pytest.raises(EvaluationError, match="at least one"):
        best_checkpoint({})


def test_checkpoint_step_reads_the_folder_name():
    assert checkpoint_step("runs/x/checkpoints/step_001500") == 1500
    assert checkpoint_step("runs/x/encoder") is None
