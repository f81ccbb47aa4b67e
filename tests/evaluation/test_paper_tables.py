"""The paper's tables: transcribed rows are self-consistent, our row is the evaluation's episodes."""
from __future__ import annotations

import numpy as np
import pytest

from dnact_rl.config import PAPER_TASKS
from dnact_rl.evaluation.paper_tables import (GENERALIZATION_COLUMNS, TABLE1_COLUMNS, TABLES, paper_table_markdown,
                                              paper_tables_markdown)
from dnact_rl.evaluation.results import EpisodeOutcome, EvalResult, EvaluationError


def _result(split: str, successes: dict[str, int], n: int = 25) -> EvalResult:
    eps = [EpisodeOutcome(t, 0, 0, e, 10_000 + e, e < k, 3, 0, e >= k) for t, k in successes.items() for e in range(n)]
    return EvalResult(split, tuple(successes), (0,), eps)


def test_columns_are_the_papers_tasks_and_variants():
    from envs.tasks import GENERALIZATION, TASKS

    assert tuple(t for t, _ in TABLE1_COLUMNS) == PAPER_TASKS
    for t, _ in GENERALIZATION_COLUMNS:
        assert GENERALIZATION[t].SPEC.generalization_of in PAPER_TASKS
    assert set(PAPER_TASKS) <= set(TASKS)


@pytest.mark.parametrize("kind", sorted(TABLES))
def test_paper_rows_average_to_the_printed_average(kind):
    columns, rows, _ = TABLES[kind]
    for method, values in rows.items():
        assert len(values) == len(columns) + 1, method
        assert np.mean(values[:-1]) == pytest.approx(values[-1], abs=0.1), method  # the paper truncates (PerAct 29.88 → 29.8)


def test_our_row_holds_the_evaluations_rates_and_intervals():
    ours = _result("test", {t: k for (t, _), k in zip(TABLE1_COLUMNS, range(0, 25, 2))})
    md = paper_table_markdown("final", {"ours": ours})
    row = next(line for line in md.splitlines() if line.startswith("| ours |"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert cells[0].startswith("**0.0** [0.0, 13.3]")  # 0/25, Wilson upper bound 13.3 %
    assert cells[1].startswith("**8.0** [")  # 2/25
    mean = np.mean([k / 25 for k in range(0, 20, 2)])
    assert cells[-1].startswith(f"**{100 * mean:.1f}**")
    assert "250 episodes, 25 per task, 10 of 10 columns played" in md
    assert "| DNAct (paper) | 73.3 |" in md


def test_unplayed_columns_are_dashes_and_the_average_is_over_played_ones():
    ours = _result("test", {"DNAct-TurnTap-v0": 25, "DNAct-SlideBlock-v0": 0})
    md = paper_table_markdown("final", {"ours": ours})
    row = next(line for line in md.splitlines() if line.startswith("| ours |"))
    cells = [c.strip() for c in row.strip("|").split("|")][1:]
    assert cells.count("–") == 8 and cells[-1].startswith("**50.0**")
    assert "2 of 10 columns played" in md


def test_all_three_tables_or_none():
    final = _result("test", {"DNAct-TurnTap-v0": 20})
    gen = _result("test", {"DNAct-SlideBlockLarge-v0": 5})
    md = paper_tables_markdown("dnact", final, final, gen)
    assert md.count("| PerAct |") == 3 and "| dnact (best on validation) |" in md
    assert paper_tables_markdown("dnact", _result("test", {"DNAct-LiftCylinder-v0": 3}), final, None) is None
    with pytest.raises(EvaluationError, match="unknown paper table 'huge'"):
        paper_table_markdown("huge", {"ours": final})
