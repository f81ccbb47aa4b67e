"""What an evaluation played and what happened: episode specs and outcomes, :class:`EvalResult`
(aggregation, metric names, merge over seeds, JSON)."""
from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dnact_rl.errors import DNActError
from dnact_rl.evaluation.stats import SuccessStats, stats_from_rates, success_stats


class EvaluationError(DNActError, RuntimeError):
    """Evaluation cannot run as asked (bad split, overlapping seeds, env mismatch, ...)."""


@dataclass(frozen=True)
class EpisodeSpec:
    """What one evaluation episode plays: task, variation, evaluation seed, episode index, env seed."""

    task: str
    variation: int
    seed: int
    episode: int
    env_seed: int


@dataclass
class EpisodeOutcome:
    """What happened in one episode."""

    task: str
    variation: int
    seed: int
    episode: int
    env_seed: int
    success: bool
    keyframes: int  # keyframe actions executed
    planner_failures: int  # keyframes whose motion plan failed
    truncated: bool  # ended by the keyframe budget
    wall_s: float = 0.0

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EpisodeOutcome":
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


@dataclass
class EvalResult:
    """All episodes of one evaluation (one policy or one set of per-seed policies, one split)."""

    split: str
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: list[EpisodeOutcome]
    checkpoint: str | None = None
    confidence: float = 0.95
    info: dict[str, Any] = field(default_factory=dict)

    # -- aggregation
    def _counts(self, task: str | None = None, variation: int | None = None) -> dict[int, tuple[int, int]]:
        out: dict[int, list[int]] = {}
        for ep in self.episodes:
            if (task is not None and ep.task != task) or (variation is not None and ep.variation != variation):
                continue
            c = out.setdefault(ep.seed, [0, 0])
            c[0] += int(ep.success)
            c[1] += 1
        return {s: (k, n) for s, (k, n) in out.items()}

    def task_stats(self, task: str) -> SuccessStats:
        counts = self._counts(task)
        if not counts:
            raise KeyError(f"no episodes of task {task!r}; tasks evaluated: {list(self.tasks)}")
        return success_stats(counts, self.confidence)

    def variations(self, task: str) -> list[int]:
        return sorted({ep.variation for ep in self.episodes if ep.task == task})

    def variation_stats(self, task: str, variation: int) -> SuccessStats:
        counts = self._counts(task, variation)
        if not counts:
            raise KeyError(f"no episodes of task {task!r} variation {variation}; variations: {self.variations(task)}")
        return success_stats(counts, self.confidence)

    def overall(self) -> SuccessStats:
        """The average over tasks: per seed, the mean of the per-task rates; Wilson over all episodes."""
        if not self.episodes:
            raise EvaluationError("no episodes were evaluated")
        per_task = {t: self._counts(t) for t in self.tasks if self._counts(t)}
        seeds = sorted({s for c in per_task.values() for s in c})
        rates = {s: float(np.mean([c[s][0] / c[s][1] for c in per_task.values() if s in c])) for s in seeds}
        k = sum(int(ep.success) for ep in self.episodes)
        return stats_from_rates(rates, k, len(self.episodes), self.confidence)

    def planner_failures(self, task: str | None = None) -> int:
        return sum(ep.planner_failures for ep in self.episodes if task is None or ep.task == task)

    def metrics(self, prefix: str = "") -> dict[str, float]:
        """Flat metric dict with names identical for every method.

        ``success/mean`` (and ``/std``, ``/ci_low``, ``/ci_high`` = Wilson), ``success/<task>``,
        ``success/<task>/v<k>``, ``planner_failures/<task>``, ``planner_failures/total``.
        """
        out: dict[str, float] = {}
        o = self.overall()
        out["success/mean"] = o.mean
        out["success/mean/ci_low"] = o.wilson_low
        out["success/mean/ci_high"] = o.wilson_high
        if o.n_seeds > 1:
            out["success/mean/std"] = o.std
        for t in self.tasks:
            if not self._counts(t):
                continue
            st = self.task_stats(t)
            out[f"success/{t}"] = st.mean
            if st.n_seeds > 1:
                out[f"success/{t}/std"] = st.std
            for v in self.variations(t):
                out[f"success/{t}/v{v}"] = self.variation_stats(t, v).mean
            out[f"planner_failures/{t}"] = float(self.planner_failures(t))
        out["planner_failures/total"] = float(self.planner_failures())
        out["episodes"] = float(len(self.episodes))
        return {f"{prefix}{k}": v for k, v in out.items()}

    # -- combination and storage
    @classmethod
    def merge(cls, results: Sequence["EvalResult"]) -> "EvalResult":
        """Concatenate evaluations of the same split (e.g. one per separately trained seed)."""
        if not results:
            raise EvaluationError("merge needs at least one EvalResult")
        splits = {r.split for r in results}
        if len(splits) != 1:
            raise EvaluationError(f"cannot merge results of different splits {sorted(splits)}")
        seen: set[tuple[str, int, int]] = set()
        episodes: list[EpisodeOutcome] = []
        for r in results:
            for ep in r.episodes:
                key = (ep.task, ep.seed, ep.episode)
                if key in seen:
                    raise EvaluationError(f"episode {key} (task, seed, episode) appears in more than one result")
                seen.add(key)
                episodes.append(ep)
        tasks = tuple(dict.fromkeys(t for r in results for t in r.tasks))
        seeds = tuple(sorted({s for r in results for s in r.seeds}))
        ckpts = [r.checkpoint for r in results if r.checkpoint]
        return cls(split=results[0].split, tasks=tasks, seeds=seeds, episodes=episodes,
                   checkpoint=";".join(dict.fromkeys(ckpts)) or None, confidence=results[0].confidence,
                   info={"merged": [r.info for r in results]})

    def to_dict(self) -> dict[str, Any]:
        summary: dict[str, Any] = {"overall": self.overall().to_dict() if self.episodes else None, "tasks": {}}
        for t in self.tasks:
            if self._counts(t):
                summary["tasks"][t] = {"stats": self.task_stats(t).to_dict(), "planner_failures": self.planner_failures(t),
                                       "variations": {str(v): self.variation_stats(t, v).to_dict() for v in self.variations(t)}}
        return {"split": self.split, "tasks": list(self.tasks), "seeds": list(self.seeds), "checkpoint": self.checkpoint,
                "confidence": self.confidence, "info": self.info, "summary": summary,
                "episodes": [dataclasses.asdict(e) for e in self.episodes]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EvalResult":
        try:
            return cls(split=d["split"], tasks=tuple(d["tasks"]), seeds=tuple(d["seeds"]),
                       episodes=[EpisodeOutcome.from_dict(e) for e in d["episodes"]], checkpoint=d.get("checkpoint"),
                       confidence=float(d.get("confidence", 0.95)), info=dict(d.get("info", {})))
        except (KeyError, TypeError) as e:
            raise EvaluationError(f"not an EvalResult dict: missing or bad field {e}") from e

    def save(self, path: str | Path) -> Path:
        from storage.atomic import atomic_write_text

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(nan_to_none(self.to_dict()), indent=1, default=json_default))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "EvalResult":
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except json.JSONDecodeError as e:
            raise EvaluationError(f"evaluation result {path} is not valid JSON: {e}") from e


def json_default(o: Any) -> Any:
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and math.isnan(o):
        return None
    raise TypeError(f"cannot serialise {type(o).__name__}")


def nan_to_none(o: Any) -> Any:
    if isinstance(o, float) and math.isnan(o):
        return None
    if isinstance(o, dict):
        return {k: nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [nan_to_none(v) for v in o]
    return o
