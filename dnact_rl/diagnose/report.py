"""The diagnostic's summary rows presented: plain-text table, CSV (written and read back), PNG bars
and MLflow metrics ``diag/<split>/<metric>/<task>/k<k>``."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from dnact_rl.diagnose.metrics import METRICS, SELECTION_RADIUS

_COLUMNS = ("split", "task", "keyframe", "n", "swap_n", *METRICS)


# ----------------------------------------------------------------------------- presentation
def _short(task: str) -> str:
    from dnact_rl.evaluation.report import short_task_name

    return short_task_name(task)


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """A plain-text table of the summary rows (percentages for the accuracies)."""
    heads = ["split", "task", "k", "n", "err cm", "med cm", "select", "wrong", "rot", "rot±1", "rot°", "yaw", "yaw±1",
             "open", "coll", "swap→", "swap="]
    names = ["trans_err_cm", "trans_err_median_cm", "selection", "wrong_target", "rot_exact", "rot_within1", "rot_err_deg", "yaw_exact",
             "yaw_within1", "open_acc", "collision_acc", "swap_selection", "swap_stayed"]

    def fmt(name: str, v: float) -> str:
        if not isinstance(v, float) or math.isnan(v):
            return "–"
        return f"{v:.1f}" if name.endswith(("_cm", "_deg")) else f"{100 * v:.0f}%"

    body = [[r["split"], _short(r["task"]), str(r["keyframe"]), str(r["n"])] + [fmt(n, r[n]) for n in names] for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(heads)]
    line = lambda cells: "  ".join(c.rjust(w) if i >= 2 else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))  # noqa: E731
    out = [line(heads), line(["-" * w for w in widths])]
    prev = None
    for b, r in zip(body, rows):
        if prev is not None and (r["split"], r["task"]) != prev:
            out.append("")
        prev = (r["split"], r["task"])
        out.append(line(b))
    legend = ("select: within 3 cm of the instructed target and nearer to it than to other variations' targets; "
              "swap→ / swap=: with another variation's instruction, lands at its target / stays")
    return "\n".join(out) + "\n" + legend


def write_csv(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """The summary rows as CSV (columns :data:`_COLUMNS`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(_COLUMNS))
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in _COLUMNS})
    return path


def read_csv(path: str | Path) -> list[dict[str, Any]]:
    """Summary rows back from :func:`write_csv` (numbers as floats / ints)."""
    rows = []
    with Path(path).open(newline="") as f:
        for r in csv.DictReader(f):
            row: dict[str, Any] = {"split": r["split"], "task": r["task"], "keyframe": r["keyframe"],
                                   "n": int(r["n"]), "swap_n": int(r["swap_n"] or 0)}
            row.update({name: float(r[name]) if r.get(name) not in (None, "") else float("nan") for name in METRICS})
            rows.append(row)
    return rows


def plot_diagnosis(rows: Sequence[Mapping[str, Any]], path: str | Path, title: str | None = None) -> Path:
    """Bars per task × keyframe, one colour per split: selection accuracy (top), instruction-swap
    selection (middle) and mean translation error (bottom)."""
    from dnact_rl.plots import pyplot, save_figure

    plt = pyplot()
    cells = [r for r in rows if r["task"] != "all" and r["keyframe"] != "all"]
    labels = list(dict.fromkeys(f"{_short(r['task'])}\nk{r['keyframe']}" for r in cells))
    splits = list(dict.fromkeys(r["split"] for r in cells))
    x = np.arange(len(labels))
    width = 0.8 / max(len(splits), 1)
    fig, axes = plt.subplots(3, 1, figsize=(max(6.0, 0.7 * len(labels) + 2), 8), sharex=True)
    panels = (("selection", "selection", 100.0), ("swap_selection", "swap → other target", 100.0), ("trans_err_cm", "error (cm)", 1.0))
    for ax, (name, ylabel, scale) in zip(axes, panels):
        for s_i, split in enumerate(splits):
            vals = {f"{_short(r['task'])}\nk{r['keyframe']}": r[name] for r in cells if r["split"] == split}
            y = [scale * vals.get(lab, float("nan")) for lab in labels]
            ax.bar(x + (s_i - (len(splits) - 1) / 2) * width, np.nan_to_num(y), width, label=split)
        ax.set_ylabel(ylabel)
        if scale == 100.0:
            ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    axes[-1].axhline(100 * SELECTION_RADIUS, color="k", lw=0.8, ls="--")
    axes[0].legend(fontsize=8)
    axes[-1].set_xticks(x)
    axes[-1].set_xticklabels(labels, fontsize=7)
    if title:
        fig.suptitle(title, fontsize=9)
    return save_figure(fig, path, dpi=100)


def metric_dict(rows: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """``{"diag/<split>/<metric>/<task>/k<k>": value}`` (``all`` for the task / keyframe aggregates); NaN left out."""
    out = {}
    for r in rows:
        k = "all" if r["keyframe"] == "all" else f"k{r['keyframe']}"
        for name in METRICS:
            v = r.get(name)
            if isinstance(v, float) and math.isfinite(v):
                out[f"diag/{r['split']}/{name}/{_short(r['task'])}/{k}"] = v
    return out


def log_diagnosis(logger: Any, rows: Sequence[Mapping[str, Any]], files: Sequence[str | Path] = (), step: int | None = None) -> None:
    """Log :func:`metric_dict` and the files (CSV, PNG) as artifacts under ``diagnose/`` to a
    :class:`dnact_rl.tracking.MetricLogger` (e.g. the train stage's MLflow run)."""
    logger.log_metrics(metric_dict(rows), step=step)
    for f in files:
        logger.log_artifact(f, "diagnose")
