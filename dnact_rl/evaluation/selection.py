"""Checkpoint selection: the best checkpoint is chosen on the **validation** episodes, never on the
test episodes it is then reported on."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from dnact_rl.evaluation.results import EvalResult, EvaluationError


def checkpoint_step(path: str | Path) -> int | None:
    """The step number of a ``step_000100``-style checkpoint folder, or None."""
    name = Path(path).name
    digits = name.rsplit("_", 1)[-1]
    return int(digits) if digits.isdigit() else None


def best_checkpoint(validation: Mapping[str | Path, EvalResult]) -> Path:
    """The protocol's choice among checkpoints (in training order): the highest mean validation success
    over all tasks; ties go to the later checkpoint. Used by every evaluation path."""
    if not validation:
        raise EvaluationError("best_checkpoint needs at least one validation result")
    best: tuple[float, int] | None = None
    chosen: str | Path | None = None
    for i, (ck, res) in enumerate(validation.items()):
        score = (res.overall().mean, i)
        if best is None or score >= best:
            best, chosen = score, ck
    return Path(chosen)


def validation_curve(validation: Mapping[str | Path, EvalResult]) -> list[tuple[int | None, float]]:
    """``(step, mean validation success)`` of each checkpoint, in training order."""
    return [(checkpoint_step(ck), r.overall().mean) for ck, r in validation.items()]
