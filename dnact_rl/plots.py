"""Pictures a person would rather look at than read: success bars by method, rollout frames.

Matplotlib with the non-interactive Agg backend (no display needed); every function writes
one file and returns its path.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dnact_rl.evaluate import EvalResult


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 100) -> Path:
    """Lay out ``fig``, write it to ``path`` (parent folders made) and close it; returns the path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    _pyplot().close(fig)
    return path


def _short(task: str) -> str:
    """``DNAct-SlideBlock-v0`` -> ``SlideBlock``."""
    parts = task.split("-")
    return parts[1] if len(parts) >= 3 and parts[0] == "DNAct" else task


def success_bar_chart(results: Mapping[str, "EvalResult"], path: str | Path, title: str | None = None) -> Path:
    """Grouped bars: success rate (%) per task (and the average), one bar per method.

    Bar height = mean over seeds; whiskers = the 95% Wilson interval over all episodes.
    """
    if not results:
        raise ValueError("success_bar_chart needs at least one method's results")
    plt = _pyplot()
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
    ax.set_xticklabels([_short(g) for g in groups], rotation=30, ha="right")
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
    plt = _pyplot()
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
    plt = _pyplot()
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


def loss_curve_chart(history: Sequence[Mapping[str, float]], path: str | Path, title: str | None = None) -> Path:
    """One panel per logged ``loss_*`` term (log scale) against the training step, plus the total."""
    rows = [r for r in history if "step" in r]
    if not rows:
        raise ValueError("loss_curve_chart needs at least one logged step")
    terms = sorted({k for r in rows for k in r if k.startswith("loss_")})
    if not terms:
        raise ValueError("the history has no loss_* terms")
    plt = _pyplot()
    cols = min(3, len(terms) + 1)
    nrows = math.ceil((len(terms) + 1) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.0 * cols, 2.8 * nrows), squeeze=False)
    panels = [(t, [(r["step"], r[t]) for r in rows if t in r]) for t in terms]
    panels.append(("total", [(r["step"], sum(r[t] for t in terms if t in r)) for r in rows]))
    for ax, (name, pts) in zip(axes.flat, panels):
        xs, ys = zip(*pts)
        ax.plot(xs, ys, lw=1.2)
        if all(y > 0 for y in ys):
            ax.set_yscale("log")
        ax.set_title(name, fontsize="medium")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, dpi=100)
