"""Pictures: matplotlib on its non-interactive Agg backend, one way to save a figure, and the training curves.

:func:`pyplot` and :func:`save_figure` are what every picture of the project is drawn and written
with (evaluation reports, pretraining views, diagnosis); :func:`loss_curve_chart` is the policy
training's loss curves, :func:`pretrain_curves_chart` the 3D-encoder pretraining's. Every chart
writes one file and returns its path. matplotlib is imported when the first picture is drawn.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["loss_curve_chart", "pretrain_curves_chart", "pyplot", "save_figure"]


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (no display needed)."""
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
    pyplot().close(fig)
    return path


def loss_curve_chart(history: Sequence[Mapping[str, float]], path: str | Path, title: str | None = None) -> Path:
    """One panel per logged ``loss_*`` term (log scale) against the training step, plus the total."""
    rows = [r for r in history if "step" in r]
    if not rows:
        raise ValueError("loss_curve_chart needs at least one logged step")
    terms = sorted({k for r in rows for k in r if k.startswith("loss_")})
    if not terms:
        raise ValueError("the history has no loss_* terms")
    plt = pyplot()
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


def pretrain_curves_chart(history: Sequence[Mapping[str, float]], path: str | Path) -> Path:
    """3D-encoder pretraining: rendering loss and PSNR, and held-out PSNR, against the step."""
    plt = pyplot()
    train = [h for h in history if "train/loss" in h]
    held = [h for h in history if "eval/psnr" in h]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))
    if train:
        steps = [h["step"] for h in train]
        a.plot(steps, [h["train/loss_rgb"] for h in train], label="loss_rgb")
        a.plot(steps, [h["train/loss_feature"] for h in train], label="loss_feature (×λ)")
        if "train/loss_depth" in train[0]:
            a.plot(steps, [h["train/loss_depth"] for h in train], label="loss_depth (×λ_depth)")
        a.plot(steps, [h["train/loss"] for h in train], label="total")
        a.set_yscale("log")
        b.plot(steps, [h["train/psnr"] for h in train], label="train PSNR (batch)")
    if held:
        b.plot([h["step"] for h in held], [h["eval/psnr"] for h in held], "o-", label="evaluation PSNR (fixed rays)")
    a.set_xlabel("step"), a.set_title("rendering loss"), a.legend(fontsize=8)
    b.set_xlabel("step"), b.set_ylabel("dB"), b.set_title("PSNR"), b.legend(fontsize=8)
    return save_figure(fig, path, dpi=90)
