"""Where every stage writes, under one run folder (``--workdir``)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class RunPaths:
    """Layout of a run folder::

        <root>/demos/          demo store (one file per episode, see storage.demo_store)
        <root>/features/       2D feature cache (storage.feature_cache)
        <root>/pretrain/       3D encoder checkpoints, PSNR curves, rendered-view PNGs
        <root>/train/<name>/   policy checkpoints (one folder per method / ablation)
        <root>/eval/<name>/    evaluation results (JSON, Markdown, CSV, PNG)
        <root>/mlflow.db       MLflow tracking store (SQLite), artifacts in <root>/mlartifacts
    """

    root: Path

    @classmethod
    def at(cls, root: str | Path) -> "RunPaths":
        return cls(Path(root).expanduser().resolve())

    @property
    def demos(self) -> Path:
        return self.root / "demos"

    @property
    def features(self) -> Path:
        return self.root / "features"

    @property
    def pretrain(self) -> Path:
        return self.root / "pretrain"

    def train(self, name: str = "dnact") -> Path:
        return self.root / "train" / name

    def eval(self, name: str = "dnact") -> Path:
        return self.root / "eval" / name

    @property
    def mlflow_db(self) -> Path:
        return self.root / "mlflow.db"

    @property
    def tracking_uri(self) -> str:
        return f"sqlite:///{self.mlflow_db}"

    @property
    def artifacts(self) -> Path:
        return self.root / "mlartifacts"
