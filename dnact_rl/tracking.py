"""Experiment tracking.

Library functions (pretraining, training, evaluation) take an optional ``logger`` that
follows :class:`MetricLogger`; they never import MLflow themselves. The flows pass an
MLflow-backed implementation; tests may pass :class:`MemoryLogger`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class MetricLogger(Protocol):
    """What a stage may report while it runs."""

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None: ...

    def log_params(self, params: dict[str, Any]) -> None: ...

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None: ...


class MemoryLogger:
    """Keeps everything in lists (for tests and for returning curves)."""

    def __init__(self) -> None:
        self.metrics: list[tuple[int | None, dict[str, float]]] = []
        self.params: dict[str, Any] = {}
        self.artifacts: list[tuple[Path, str | None]] = []

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        self.metrics.append((step, {k: float(v) for k, v in metrics.items()}))

    def log_params(self, params: dict[str, Any]) -> None:
        self.params.update(params)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        self.artifacts.append((Path(path), artifact_path))

    def series(self, name: str) -> list[tuple[int | None, float]]:
        return [(s, m[name]) for s, m in self.metrics if name in m]
