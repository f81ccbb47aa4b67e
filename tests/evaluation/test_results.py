"""Evaluation results: merging over seeds, JSON round trip, corrupt files named."""
from __future__ import annotations

import pytest

from dnact_rl.evaluation.results import EvalResult, EvaluationError
from toy_suite import synthetic


def test_merge_combines_seeds_and_rejects_duplicates():
    r0 = synthetic({0: [True, False, True, True]})
    r1 = synthetic({1: [False, False, True, False]})
    m = EvalResult.merge([r0, r1])
    st = m.task_stats("T-A")
    assert st.per_seed == {0: 0.75, 1: 0.25} and st.mean == 0.5 and st.episodes == 8
    with pytest.raises(EvaluationError, match="more than one"):
        EvalResult.merge([r0, r0])


def test_corrupt_result_file_is_reported(tmp_path):
    p = tmp_path / "r.json"
    p.write_text("{not json")
    with pytest.raises(EvaluationError, match="not valid JSON"):
        EvalResult.load(p)
    r = synthetic({0: [True]})
    assert EvalResult.load(r.save(tmp_path / "ok.json")).overall().mean == 1.0
