"""The paper's tables beside this project's results: Table 1 (final and best checkpoints) and the
generalization table, one row per method, one column per task, in the paper's column order.

The paper's rows are the numbers printed in DNAct (RLBench, 25 episodes per checkpoint × 3 seeds,
mean over seeds); our row is an :class:`~dnact_rl.evaluation.results.EvalResult` of this suite's
tasks under the paper's names, each cell ``mean [95 % Wilson interval over all episodes]`` and, with
several seeds, ``± std``. A task the evaluation did not play is a dash, never a number.
"""
from __future__ import annotations

from collections.abc import Mapping

from dnact_rl.evaluation.report import _pct
from dnact_rl.evaluation.results import EvalResult, EvaluationError

#: Table 1's columns: (env id, the paper's column name).
TABLE1_COLUMNS: tuple[tuple[str, str], ...] = (
    ("DNAct-TurnTap-v0", "turn tap"), ("DNAct-DragStick-v0", "drag stick"), ("DNAct-OpenFridge-v0", "open fridge"),
    ("DNAct-PutInDrawer-v0", "put in drawer"), ("DNAct-SweepToDustpan-v0", "sweep to dustpan"),
    ("DNAct-MeatOffGrill-v0", "meat off grill"), ("DNAct-PhoneOnBase-v0", "phone on base"), ("DNAct-PlaceWine-v0", "place wine"),
    ("DNAct-SlideBlock-v0", "slide block"), ("DNAct-PutInSafe-v0", "put in safe"),
)
#: The generalization table's columns.
GENERALIZATION_COLUMNS: tuple[tuple[str, str], ...] = (
    ("DNAct-PutInDrawerDistractor-v0", "put in drawer (with distractor)"),
    ("DNAct-PlaceWineNewPosition-v0", "place wine (new position)"),
    ("DNAct-SlideBlockLarge-v0", "slide block (larger object)"),
    ("DNAct-MeatOffGrillNewPosition-v0", "meat off grill (new position)"),
    ("DNAct-PutInSafeDistractor-v0", "put in safe (with distractor)"),
)

#: The paper's reported success rates (%), per method: per-column values in column order, then the average.
PAPER_FINAL: dict[str, tuple[float, ...]] = {
    "PerAct": (57.3, 14.7, 4.0, 16.0, 4.0, 77.3, 98.7, 6.7, 29.3, 48.0, 35.6),
    "GNFactor": (56.0, 68.0, 2.7, 12.0, 61.3, 77.3, 96.0, 8.0, 21.3, 30.7, 43.3),
    "DNAct (paper)": (73.3, 97.3, 22.7, 54.7, 24.0, 92.0, 82.7, 65.3, 58.7, 25.3, 59.6),
}
PAPER_BEST: dict[str, tuple[float, ...]] = {
    "PerAct": (66.7, 38.7, 12.0, 30.7, 4.0, 85.3, 100.0, 13.3, 38.7, 62.7, 45.2),
    "GNFactor": (73.3, 92.0, 17.3, 26.7, 68.0, 81.3, 100.0, 29.3, 42.7, 45.3, 57.6),
    "DNAct (paper)": (85.3, 100.0, 28.0, 70.7, 86.7, 96.0, 89.3, 72.0, 84.0, 34.7, 74.7),
}
PAPER_GENERALIZATION: dict[str, tuple[float, ...]] = {
    "PerAct": (5.3, 2.7, 32.0, 66.7, 42.7, 29.8),
    "GNFactor": (18.7, 12.0, 22.7, 72.0, 29.3, 30.9),
    "DNAct (paper)": (52.0, 30.7, 54.7, 93.3, 30.7, 52.3),
}

#: table kind -> (columns, the paper's rows, caption)
TABLES: dict[str, tuple[tuple[tuple[str, str], ...], dict[str, tuple[float, ...]], str]] = {
    "final": (TABLE1_COLUMNS, PAPER_FINAL, "Table 1: multi-task success (%), final checkpoint"),
    "best": (TABLE1_COLUMNS, PAPER_BEST, "Table 1 (best checkpoints): multi-task success (%), best checkpoint"),
    "generalization": (GENERALIZATION_COLUMNS, PAPER_GENERALIZATION, "Generalization to unseen variants: success (%), final checkpoint"),
}


def _our_cell(result: EvalResult, task: str) -> str:
    if not result._counts(task):
        return "–"
    st = result.task_stats(task)
    sd = f" ± {_pct(st.std)}" if st.n_seeds > 1 else ""
    return f"**{_pct(st.mean)}**{sd} [{_pct(st.wilson_low)}, {_pct(st.wilson_high)}]"


def paper_table_markdown(kind: str, ours: Mapping[str, EvalResult]) -> str:
    """The paper's table ``kind`` (``final``, ``best`` or ``generalization``) with a row per method of ``ours``.

    Our average is over the columns the evaluation played (all of them in a full run); the note under
    the table says how many episodes each of our cells holds.
    """
    if kind not in TABLES:
        raise EvaluationError(f"unknown paper table {kind!r}; tables: {sorted(TABLES)}")
    columns, paper, caption = TABLES[kind]
    lines = [f"| Method | " + " | ".join(name for _, name in columns) + " | Average |",
             "|---|" + "---|" * (len(columns) + 1)]
    for method, values in paper.items():
        lines.append(f"| {method} | " + " | ".join(f"{v:.1f}" for v in values[:-1]) + f" | {values[-1]:.1f} |")
    notes = []
    for method, result in ours.items():
        played = [t for t, _ in columns if result._counts(t)]
        if played:
            sub = EvalResult(result.split, tuple(played), result.seeds, [e for e in result.episodes if e.task in played],
                             confidence=result.confidence)
            o = sub.overall()
            avg = f"**{_pct(o.mean)}** [{_pct(o.wilson_low)}, {_pct(o.wilson_high)}]"
            counts = sorted({sub.task_stats(t).episodes for t in played})
            notes.append(f"{method}: {len(sub.episodes)} episodes, {'/'.join(map(str, counts))} per task, "
                         f"{len(played)} of {len(columns)} columns played")
        else:
            avg = "–"
        lines.append(f"| {method} | " + " | ".join(_our_cell(result, t) for t, _ in columns) + f" | {avg} |")
    level = int(round(100 * next(iter(ours.values())).confidence)) if ours else 95
    footer = (f"{caption}. Paper rows: DNAct's reported means (RLBench, 25 episodes × 3 seeds). Our rows: this suite's "
              f"tasks under the paper's names, mean [{level} % Wilson interval over all episodes]")
    return "\n".join(lines) + "\n\n" + footer + ("; " + "; ".join(notes) if notes else "") + ".\n"


def paper_tables_markdown(name: str, final: EvalResult, best: EvalResult, generalization: EvalResult | None) -> str | None:
    """The three paper tables with ``name``'s row, or None when the evaluation played none of the paper's tasks."""
    paper_tasks = {t for t, _ in TABLE1_COLUMNS}
    if not paper_tasks & set(final.tasks):
        return None
    parts = [f"### {TABLES['final'][2]}", "", paper_table_markdown("final", {name: final}),
             f"### {TABLES['best'][2]}", "", paper_table_markdown("best", {f"{name} (best on validation)": best})]
    if generalization is not None:
        parts += [f"### {TABLES['generalization'][2]}", "", paper_table_markdown("generalization", {name: generalization})]
    return "\n".join(parts)
