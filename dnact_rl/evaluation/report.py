"""What an evaluation reports: tables (Markdown, CSV, JSON) and its pictures.

Tables show ``mean ± std`` over seeds and the 95% Wilson interval over episodes, per task and
the average over tasks. :func:`write_report` is the one way results are written, charted and
logged (the evaluate stage, ``dnact evaluate`` and ``dnact compare`` all call it). The pictures
— success bars by method, rollout frames, validation curves, a stored demo — are drawn with
:func:`dnact_rl.plots.pyplot` (matplotlib's non-interactive Agg backend), where the training and
pretraining curves are too; every function writes one file and returns its path.
"""
from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dnact_rl import keys
from dnact_rl.evaluation.results import EvalResult, EvaluationError, json_default, nan_to_none
from dnact_rl.evaluation.stats import SuccessStats
from dnact_rl.plots import pyplot, save_figure


# ============================================================================ tables
def _pct(x: float) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _cell(st: SuccessStats) -> str:
    sd = f" ± {_pct(st.std)}" if st.n_seeds > 1 else ""
    return f"{_pct(st.mean)}{sd} [{_pct(st.wilson_low)}, {_pct(st.wilson_high)}]"


def results_rows(results: Mapping[str, EvalResult]) -> list[dict[str, Any]]:
    """Long-format rows (method, task, variation, statistics) for CSV; ``task="average"`` is the mean over tasks."""
    rows: list[dict[str, Any]] = []

    def row(method: str, task: str, variation: str, st: SuccessStats, pf: int | str) -> dict[str, Any]:
        return {"method": method, "task": task, "variation": variation, "mean": st.mean, "std": st.std, "n_seeds": st.n_seeds,
                "ci_low_t": st.t_low, "ci_high_t": st.t_high, "ci_low_wilson": st.wilson_low, "ci_high_wilson": st.wilson_high,
                "successes": st.successes, "episodes": st.episodes, "planner_failures": pf,
                "per_seed": ";".join(f"{s}:{r:.4f}" for s, r in st.per_seed.items())}

    for m, res in results.items():
        for t in res.tasks:
            if not res._counts(t):
                continue
            rows.append(row(m, t, "", res.task_stats(t), res.planner_failures(t)))
            for v in res.variations(t):
                rows.append(row(m, t, str(v), res.variation_stats(t, v), ""))
        rows.append(row(m, "average", "", res.overall(), res.planner_failures()))
    return rows


def format_results_markdown(results: Mapping[str, EvalResult], title: str | None = None) -> str:
    """Task × method table: ``mean ± std [95% Wilson CI]`` in percent, plus an ``Average`` row."""
    if not results:
        raise EvaluationError("no results to tabulate")
    methods = list(results)
    tasks = list(dict.fromkeys(t for r in results.values() for t in r.tasks))
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append("| Task | " + " | ".join(methods) + " |")
    lines.append("|---|" + "---|" * len(methods))
    for t in tasks:
        cells = [(_cell(results[m].task_stats(t)) if results[m]._counts(t) else "–") for m in methods]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    lines.append("| **Average** | " + " | ".join(f"**{_cell(results[m].overall())}**" for m in methods) + " |")
    any_r = next(iter(results.values()))
    eps = {m: len(r.episodes) for m, r in results.items()}
    pf = {m: r.planner_failures() for m, r in results.items()}
    seeds = {m: list(r.seeds) for m, r in results.items()}
    # one list when every column played the same seeds, else each column's (a comparison's units of several seeds)
    seeds_text = str(seeds[methods[0]]) if all(v == seeds[methods[0]] for v in seeds.values()) else f"per method {seeds}"
    lines += ["", f"Success rate (%) on the {any_r.split} split: mean ± std over seeds {seeds_text} "
                  f"[{int(round(100 * any_r.confidence))}% Wilson interval over all episodes]. "
                  f"Episodes per method: {eps}. Planner failures (keyframes): {pf}."]
    return "\n".join(lines) + "\n"


#: The short metric names of a run's headline (:func:`headline_metrics`): on the pipeline's parent run and each compared
#: method's run (a comparison's own run has them per method, ``success_final/<method>``).
HEADLINE = ("success_final", "success_best", "generalization", "wall_minutes")


def headline_metrics(final: EvalResult, best: EvalResult | None = None, generalization: EvalResult | None = None,
                     wall_seconds: float | None = None) -> dict[str, float]:
    """The numbers a run is judged by, under the short names of :data:`HEADLINE`; parts not given are left out.

    ``success_final``: mean success (fraction, as ``success/mean``) of the final checkpoints on the test split;
    ``success_best``: of the checkpoints chosen on validation; ``generalization``: of the final checkpoints on
    the generalization variants; ``wall_minutes``: the run's wall-clock time.
    """
    out = {"success_final": final.overall().mean}
    if best is not None:
        out["success_best"] = best.overall().mean
    if generalization is not None:
        out["generalization"] = generalization.overall().mean
    if wall_seconds is not None:
        out["wall_minutes"] = wall_seconds / 60
    return out


def headline_line(name: str, final: EvalResult, best: EvalResult | None = None,
                  generalization: EvalResult | None = None) -> str:
    """One Markdown line: ``**name**: success 86.7 % [77.2, 92.6] final · 86.7 % best · 24.0 % generalization (75 test episodes)``."""
    o = final.overall()
    parts = [f"success {_pct(o.mean)} % [{_pct(o.wilson_low)}, {_pct(o.wilson_high)}] final"]
    if best is not None:
        parts.append(f"{_pct(best.overall().mean)} % best")
    if generalization is not None:
        parts.append(f"{_pct(generalization.overall().mean)} % generalization")
    return f"**{name}**: " + " · ".join(parts) + f" ({len(final.episodes)} test episodes)"


def log_evaluation_headline(tracker: Any, name: str, final: EvalResult, best: EvalResult | None = None,
                            generalization: EvalResult | None = None, *, wall_seconds: float | None = None,
                            pictures: Sequence[str | Path] = (), table: str | None = None) -> None:
    """One method's headline on ``tracker``'s current run (``MLflowTracker.log_headline``): :func:`headline_metrics`,
    a description (:func:`headline_line`, the wall time, then ``table`` — default the final checkpoints' table)
    and ``pictures`` (success charts, rendered views) as top-level artifacts."""
    wall = f"; {wall_seconds / 60:.1f} min" if wall_seconds is not None else ""
    note = f"{headline_line(name, final, best, generalization)}{wall}\n\n{table or format_results_markdown({name: final})}"
    tracker.log_headline(headline_metrics(final, best, generalization, wall_seconds), note, pictures)


def write_results(results: Mapping[str, EvalResult], out_dir: str | Path, title: str | None = None,
                  extra: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write ``results.md``, ``results.csv`` and ``results.json`` into ``out_dir``; return their paths."""
    import csv
    import io

    from storage.atomic import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = format_results_markdown(results, title)
    rows = results_rows(results)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()})
    doc = {"title": title, "results": {m: r.to_dict() for m, r in results.items()}, **(dict(extra) if extra else {})}
    paths = {"md": out / "results.md", "csv": out / "results.csv", "json": out / "results.json"}
    atomic_write_text(paths["md"], md)
    atomic_write_text(paths["csv"], buf.getvalue())
    atomic_write_text(paths["json"], json.dumps(nan_to_none(doc), indent=1, default=json_default))
    return paths


def write_report(tables: Mapping[str, tuple[Mapping[str, EvalResult], str]], out_dir: str | Path, *,
                 extra: Mapping[str, Any] | None = None, logger: Any = None) -> dict[str, dict[str, Path]]:
    """Write, chart and log every table of an evaluation.

    ``tables`` maps a report kind (``final``, ``best``, ``generalization``) to ``({method: result}, title)``.
    Each kind gets ``<out_dir>/<kind>/results.{md,csv,json}`` (:func:`write_results`, ``extra`` in the JSON)
    and the bar chart ``<out_dir>/success_<kind>.png``; a ``logger`` (``MetricLogger``) receives the tables
    as artifacts under ``results/<kind>`` and the charts under ``plots``. Returns
    ``{kind: {"md", "csv", "json", "png"}}``.
    """
    out = Path(out_dir)
    files: dict[str, dict[str, Path]] = {}
    for kind, (results, title) in tables.items():
        paths = write_results(results, out / kind, title=title, extra=extra)
        paths["png"] = success_bar_chart(results, out / f"success_{kind}.png", title=title)
        files[kind] = paths
        if logger is not None:
            for k in ("md", "csv", "json"):
                logger.log_artifact(paths[k], f"results/{kind}")
            logger.log_artifact(paths["png"], "plots")
    return files


# ============================================================================ pictures
def short_task_name(task: str) -> str:
    """``DNAct-SlideBlock-v0`` -> ``SlideBlock``."""
    parts = task.split("-")
    return parts[1] if len(parts) >= 3 and parts[0] == "DNAct" else task


def success_bar_chart(results: Mapping[str, EvalResult], path: str | Path, title: str | None = None) -> Path:
    """Grouped bars: success rate (%) per task (and the average), one bar per method.

    Bar height = mean over seeds; whiskers = the 95% Wilson interval over all episodes.
    """
    if not results:
        raise ValueError("success_bar_chart needs at least one method's results")
    plt = pyplot()
    methods = list(results)
    tasks = list(dict.fromkeys(t for r in results.values() for t in r.tasks))
    groups = tasks + ["average"]
    x = np.arange(len(groups))
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(groups) * max(1, len(methods)) ** 0.5 + 2), 4.2))
    for i, m in enumerate(methods):
        r = results[m]
        stats = [r.task_stats(t) if r._counts(t) else None for t in tasks] + [r.overall()]
        means = np.array([100 * s.mean if s else np.nan for s in stats])
        lo = np.array([100 * (s.mean - s.wilson_low) if s else 0.0 for s in stats])
        hi = np.array([100 * (s.wilson_high - s.mean) if s else 0.0 for s in stats])
        bars = ax.bar(x - 0.4 + width * (i + 0.5), means, width, yerr=np.stack([lo, hi]), capsize=2, label=m)
        ax.bar_label(bars, labels=[f"{v:.0f}" if np.isfinite(v) else "" for v in means], fontsize=6, padding=1)
    ax.set_xticks(x)
    ax.set_xticklabels([short_task_name(g) for g in groups], rotation=30, ha="right")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize="small", ncol=min(len(methods), 4))
    any_r = next(iter(results.values()))
    ax.set_title(title or f"success on the {any_r.split} split (mean over seeds {list(any_r.seeds)}, 95% Wilson CI)",
                 fontsize="medium")
    return save_figure(fig, path, dpi=110)


def _check_frames(frames: Sequence[np.ndarray]) -> list[np.ndarray]:
    if not frames:
        raise ValueError("expected at least one frame")
    out = []
    for i, f in enumerate(frames):
        a = np.asarray(f)
        if a.ndim != 3 or a.shape[-1] != 3:
            raise ValueError(f"expected frames of shape (H, W, 3), frame {i} has shape {a.shape}")
        if a.dtype != np.uint8:
            a = np.clip(a * (255.0 if a.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
        out.append(a)
    return out


def save_frame_strip(frames: Sequence[np.ndarray], path: str | Path, title: str | None = None, max_frames: int = 12) -> Path:
    """One PNG with the rollout's frames side by side (keyframe index under each)."""
    frames = _check_frames(frames)
    idx = np.linspace(0, len(frames) - 1, min(len(frames), max_frames)).round().astype(int)
    plt = pyplot()
    cols = len(idx)
    fig, axes = plt.subplots(1, cols, figsize=(1.6 * cols, 2.0), squeeze=False)
    for ax, i in zip(axes[0], idx):
        ax.imshow(frames[i])
        ax.set_title(f"k={i}", fontsize="small")
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize="small")
    return save_figure(fig, path, dpi=100)


def save_gif(frames: Sequence[np.ndarray], path: str | Path, seconds_per_frame: float = 0.6) -> Path:
    """An animated GIF of the rollout's frames."""
    from PIL import Image

    frames = _check_frames(frames)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 * seconds_per_frame), loop=0)
    return path


def validation_curve_chart(curves: Mapping[str, Sequence[tuple[int | None, float]]], path: str | Path,
                           best: Mapping[str, int | None] | None = None) -> Path:
    """Validation success (%) against checkpoint step, one line per method/seed; the chosen step marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for name, pts in curves.items():
        pts = [(s if s is not None else i, v) for i, (s, v) in enumerate(pts)]
        if not pts:
            continue
        xs, ys = zip(*pts)
        ax.plot(xs, [100 * y for y in ys], marker="o", label=name)
        if best and best.get(name) is not None:
            b = best[name]
            yb = dict(pts).get(b, math.nan)
            ax.scatter([b], [100 * yb], s=120, facecolors="none", edgecolors="k")
    ax.set_xlabel("checkpoint step")
    ax.set_ylabel("validation success (%)")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    return save_figure(fig, path, dpi=110)


def episode_png(episode: Any, path: str | Path, scale: int = 2) -> Path:
    """A picture of a stored episode: one column per keyframe sample, one row per camera, the
    target (gripper state, collision flag) in each column title."""
    plt = pyplot()
    kf = episode.keyframes
    rgb = kf[keys.RGB].numpy()
    K, C, H, W, _ = rgb.shape
    names = episode.meta.get("camera_names") or [str(c) for c in range(C)]
    fig, axes = plt.subplots(C, K, figsize=(scale * K, scale * C + 0.6), squeeze=False)
    frames = kf["frame"].tolist() if "frame" in kf.keys() else list(range(K))
    for j in range(K):
        a = kf[keys.ACTION][j].tolist()
        for c in range(C):
            ax = axes[c][j]
            ax.imshow(rgb[j, c])
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_title(f"k{j} f{frames[j]}\n→ {'open' if a[7] > 0.5 else 'close'}{' ign' if a[8] > 0.5 else ''}", fontsize=7)
            if j == 0:
                ax.set_ylabel(str(names[c]), fontsize=7)
    fig.suptitle(f"{episode.episode_id}: {episode.meta.get('instruction', '')}", fontsize=8)
    return save_figure(fig, path, dpi=100)
