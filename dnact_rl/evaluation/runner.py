"""The one evaluation protocol for trained policies, fanned out over checkpoints × tasks: :func:`run`.

For each trained policy (:class:`PolicyRun`: its checkpoints in training order, the evaluation
seeds it plays):

1. every checkpoint on that policy's **validation** episodes → its best checkpoint
   (:func:`~dnact_rl.evaluation.selection.best_checkpoint`), never chosen on test episodes
   (skipped for a policy with one checkpoint);
2. the final and the best checkpoint on the **test** episodes, reported separately;
3. the final checkpoint on the generalization variants of the evaluated tasks
   (:func:`~dnact_rl.evaluation.protocol.generalization_tasks`, ``eval.generalization``).

Results merge over policies (mean ± std over seeds, Wilson interval over episodes). The work
is cut into units — one checkpoint × task × split with all of that policy's seeds, since
building a simulator is the costly part, or ``eval.unit_episodes`` episodes of it so that long
and short tasks share the workers evenly — that ``run_units`` executes (default:
``eval.workers`` spawned processes); a finished unit's JSON is reused while the config,
policies and ``fingerprint`` stay the same. The pipeline's evaluate stage
(``dnact_rl.pipeline.evaluate_stage``; the stage runner adds its manifest), ``dnact evaluate`` and
``dnact compare`` all evaluate through here.

Output folder: ``{final,best,generalization}/results.{md,csv,json}``, ``success_<kind>.png``,
``evaluation.json`` (both results, the chosen checkpoints, validation curves), ``paper_tables.md`` (the paper's
tables with this row, when paper tasks were played), ``units/`` and
``frames/`` (the first test episode of each task, PNG strip + GIF).
"""
from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dnact_rl.config import DNActConfig
from dnact_rl.evaluation.policies import REFERENCE_POLICIES, load_actor
from dnact_rl.evaluation.protocol import default_tasks, episode_chunks, generalization_tasks
from dnact_rl.evaluation.paper_tables import paper_tables_markdown
from dnact_rl.evaluation.report import write_report
from dnact_rl.evaluation.results import EvalResult, EvaluationError
from dnact_rl.evaluation.rollout import evaluate_policy
from dnact_rl.evaluation.selection import best_checkpoint, checkpoint_step, validation_curve
from dnact_rl.runtime import RunUnits, default_workers, keep_render_system_alive, run_units_in_processes
from storage.atomic import atomic_write_text

REPORTS = ("final", "best", "generalization")
#: The paper's Table 1 (final, best) and generalization table with this evaluation's row, where it played paper tasks.
PAPER_TABLES_MD = "paper_tables.md"
EVALUATION_JSON = "evaluation.json"


@dataclass(frozen=True)
class PolicyRun:
    """One trained policy: ``checkpoints`` in training order (the last is the final one; checkpoint
    folders or names of :data:`~dnact_rl.evaluation.policies.REFERENCE_POLICIES`), the evaluation
    ``seeds`` it plays, and the ``name`` the outputs key it by (its train stage folder, a checkpoint)."""

    name: str
    checkpoints: tuple[str, ...]
    seeds: tuple[int, ...]

    def __post_init__(self) -> None:
        if not self.checkpoints:
            raise EvaluationError(f"policy {self.name!r} has no checkpoint to evaluate")
        if not self.seeds:
            raise EvaluationError(f"policy {self.name!r} plays no evaluation seed")


@dataclass
class Evaluation:
    """Everything the paper reports for one method: final and best checkpoints, generalization."""

    final: EvalResult
    best: EvalResult
    generalization: EvalResult | None
    seeds: dict[str, list[int]]  # policy name -> evaluation seeds
    final_checkpoints: dict[str, str]
    best_checkpoints: dict[str, str]
    validation_curves: dict[str, list[tuple[int | None, float]]] = field(default_factory=dict)
    files: dict[str, dict[str, Path]] = field(default_factory=dict)

    def metrics(self) -> dict[str, float]:
        """``success/...`` (final), ``best/success/...`` and ``generalization/success/...``."""
        out = {**self.final.metrics(), **self.best.metrics("best/")}
        if self.generalization is not None:
            out.update(self.generalization.metrics("generalization/"))
        return out

    def extra(self) -> dict[str, Any]:
        """The selection's record (in every results JSON, ``evaluation.json`` and the stage manifest)."""
        return {"train_dirs": {str(s): name for name, seeds in self.seeds.items() for s in seeds},
                "final_checkpoints": dict(self.final_checkpoints), "best_checkpoints": dict(self.best_checkpoints),
                "validation_curves": {k: list(v) for k, v in self.validation_curves.items()}}

    @classmethod
    def load(cls, out_dir: str | Path) -> "Evaluation":
        """The evaluation :func:`run` wrote into ``out_dir``."""
        out = Path(out_dir)
        try:
            doc = json.loads((out / EVALUATION_JSON).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise EvaluationError(f"no readable {EVALUATION_JSON} in {out}: {e}") from e
        rebase = _rebaser(doc.get("out_dir"), out)
        doc["train_dirs"] = {s: rebase(n) for s, n in doc.get("train_dirs", {}).items()}
        for k in ("final_checkpoints", "best_checkpoints", "validation_curves"):
            doc[k] = {rebase(a): (rebase(b) if isinstance(b, str) else b) for a, b in doc.get(k, {}).items()}
        gen_json = out / "generalization" / "results.json"
        gen = None
        if gen_json.is_file():
            gen = EvalResult.from_dict(next(iter(json.loads(gen_json.read_text())["results"].values())))
        seeds: dict[str, list[int]] = {}
        for s, name in doc.get("train_dirs", {}).items():
            seeds.setdefault(name, []).append(int(s))
        files = {k: {ext: out / k / f"results.{ext}" for ext in ("md", "csv", "json")} | {"png": out / f"success_{k}.png"}
                 for k in REPORTS if (out / k / "results.json").is_file()}
        return cls(final=EvalResult.from_dict(doc["final"]), best=EvalResult.from_dict(doc["best"]), generalization=gen,
                   seeds=seeds, final_checkpoints=doc.get("final_checkpoints", {}),
                   best_checkpoints=doc.get("best_checkpoints", {}),
                   validation_curves={k: [tuple(p) for p in v] for k, v in doc.get("validation_curves", {}).items()},
                   files=files)


def _rebaser(recorded_out: str | None, out: Path) -> Callable[[str], str]:
    """Maps a path recorded when the evaluation was written in ``recorded_out`` to where it lies now that it is
    read from ``out``: paths inside the old workdir (the folder's grandparent) move with it."""
    if not recorded_out or Path(recorded_out) == out.absolute():
        return lambda p: p
    old_wd, new_wd = Path(recorded_out).parent.parent, out.absolute().parent.parent

    def rebase(p: str) -> str:
        q = Path(p)
        if q.is_absolute() and (q == old_wd or old_wd in q.parents):
            return str(new_wd / q.relative_to(old_wd))
        return p
    return rebase


def eval_workers(cfg: DNActConfig) -> int:
    """Processes for evaluation units: ``eval.workers``, or ``runtime.default_workers()`` when 0."""
    return int(cfg.eval.workers) or default_workers()


def eval_unit(unit: dict[str, Any], load_fn: Callable[[str], Any] | None = None, **eval_kwargs: Any) -> str:
    """Evaluate one checkpoint on one task, split and seed set; writes and returns an EvalResult JSON path.

    ``load_fn(checkpoint) -> actor`` defaults to :func:`~dnact_rl.evaluation.policies.load_actor` under the
    unit's config and inference overrides; ``eval_kwargs`` go to :func:`evaluate_policy` (e.g. ``env_factory``).
    """
    out = Path(unit["out"])
    if out.exists():
        return str(out)  # units are deterministic; a finished one is reused
    keep_render_system_alive()
    cfg = DNActConfig.from_json(unit["config_json"])
    actor = (load_fn(unit["checkpoint"]) if load_fn is not None
             else load_actor(unit["checkpoint"], cfg, unit.get("inference_overrides")))
    span = unit.get("episodes")
    res = evaluate_policy(actor, cfg, [unit["task"]], unit["split"], seeds=unit.get("seeds"), checkpoint=unit["checkpoint"],
                          frames_dir=unit.get("frames_dir"), progress=unit.get("progress", False),
                          episode_range=tuple(span) if span is not None else None, **eval_kwargs)
    res.save(out)
    return str(out)


def _units(cfg: DNActConfig, checkpoint: str, tasks: Sequence[str], split: str, seeds: Sequence[int], folder: Path,
           frames_dir: Path | None = None, inference_overrides: Mapping[str, Any] | None = None) -> list[dict[str, Any]]:
    """Units of (checkpoint, task, episode range): all of a policy's seeds in one env, the task's episodes cut
    by :func:`~dnact_rl.evaluation.protocol.episode_chunks` (one range when ``eval.unit_episodes`` is 0)."""
    ck = Path(checkpoint)
    step = checkpoint_step(ck)
    tag = f"{ck.parent.parent.parent.name}-step{step}" if step is not None else ck.name
    seeds = [int(s) for s in seeds]
    stag = "-".join(map(str, seeds))
    chunks = episode_chunks(cfg, split)
    cut = len(chunks) > 1  # whole-task units keep their names (and so their finished results)
    return [{"config_json": cfg.to_json(), "checkpoint": str(checkpoint), "task": t, "split": split, "seeds": seeds,
             "episodes": list(span) if cut else None,
             "out": str(folder / (f"{split}-{tag}-{t}-seeds{stag}" + (f"-ep{span[0]}-{span[1]}" if cut else "") + ".json")),
             "frames_dir": str(frames_dir) if frames_dir else None,
             "inference_overrides": dict(inference_overrides or {})}
            for t in tasks for span in chunks]


def _fingerprint(runs: Sequence[PolicyRun]) -> str:
    """Names, sizes and modification times of every checkpoint file: changes when a checkpoint is rewritten."""
    h = hashlib.sha256()
    for r in runs:
        for ck in r.checkpoints:
            h.update(ck.encode())
            p = Path(ck)
            if ck in REFERENCE_POLICIES or not p.is_dir():
                continue
            for f in sorted(q for q in p.rglob("*") if q.is_file()):
                st = f.stat()
                h.update(f"{f.relative_to(p)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


def _reset_units_if_stale(units_dir: Path, stamp: str) -> None:
    """Finished units are reused on resume, but only for the same config and checkpoints."""
    import shutil

    path = units_dir / "stamp.sha256"
    if units_dir.exists() and (not path.is_file() or path.read_text() != stamp):
        shutil.rmtree(units_dir)
    units_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, stamp)


def run(cfg: DNActConfig, policies: Sequence[PolicyRun], out_dir: str | Path, *, name: str = "dnact",
        tasks: Sequence[str] | None = None, split: str = "test", generalization: bool | None = None,
        logger: Any = None, run_units: RunUnits | None = None, inference_overrides: Mapping[str, Any] | None = None,
        fingerprint: str | None = None, progress: bool = False) -> Evaluation:
    """Evaluate trained policies by the protocol above; write, chart and (with ``logger``) log the reports.

    Args:
        cfg: the evaluation config (``eval`` section: episodes, seeds, generalization, workers).
        policies: the trained policies and the evaluation seeds each plays (``protocol.assign_seeds``).
        out_dir: the output folder (layout in the module docstring).
        name: the method's name in the tables.
        tasks: evaluated tasks (default :func:`~dnact_rl.evaluation.protocol.default_tasks`: the trained ones).
        split: the split final / best / generalization are reported on (selection is always on validation).
        generalization: None = ``cfg.eval.generalization``.
        logger: a ``MetricLogger``: ``val/...`` at each checkpoint's step, :meth:`Evaluation.metrics`, the
            tables, charts and rollout frames.
        run_units: executes a list of unit dicts, returning their result paths in order (default:
            :func:`eval_unit` in ``eval.workers`` processes).
        inference_overrides: config overrides applied when loading each checkpoint (acting differently with
            the same weights).
        fingerprint: what identifies the checkpoints for reusing finished units (default: their files).
    """
    if not policies:
        raise EvaluationError("run needs at least one trained policy")
    out = Path(out_dir)
    tasks = list(default_tasks(cfg) if tasks is None else tasks)
    execute = run_units or run_units_in_processes(eval_unit, eval_workers(cfg), progress=progress, desc="evaluate units")
    units_dir = out / "units"
    def rel(p: str) -> str:  # paths relative to the output folder: a moved workdir keeps its finished units
        return os.path.relpath(p, out.absolute()) if os.path.isabs(p) else p

    stamp = hashlib.sha256(json.dumps([cfg.to_json(), [(rel(r.name), [rel(c) for c in r.checkpoints], r.seeds) for r in policies],
                                       dict(inference_overrides or {}), fingerprint or _fingerprint(policies)],
                                      default=str).encode()).hexdigest()
    _reset_units_if_stale(units_dir, stamp)

    def units(ck: str, task_list: Sequence[str], sp: str, seeds: Sequence[int], frames: Path | None = None):
        return _units(cfg, ck, task_list, sp, seeds, units_dir, frames, inference_overrides)

    # 1. validation of every checkpoint of every policy (skipped for a policy with one checkpoint)
    val_units = [(r.name, ck, u) for r in policies if len(r.checkpoints) > 1 for ck in r.checkpoints
                 for u in units(ck, tasks, "validation", r.seeds)]
    val_paths = execute([u for _, _, u in val_units]) if val_units else []
    val: dict[str, dict[str, list[EvalResult]]] = {}
    for (r_name, ck, _), p in zip(val_units, val_paths):
        val.setdefault(r_name, {}).setdefault(ck, []).append(EvalResult.load(p))
    best_ck: dict[str, str] = {}
    curves: dict[str, list[tuple[int | None, float]]] = {}
    for r in policies:
        if r.name not in val:
            best_ck[r.name] = r.checkpoints[-1]
            continue
        merged = {ck: EvalResult.merge(rs) for ck, rs in val[r.name].items()}
        best_ck[r.name] = str(best_checkpoint(merged))
        curves[r.name] = validation_curve(merged)
        if logger is not None:
            for i, (ck, res) in enumerate(merged.items()):
                step = checkpoint_step(ck)
                logger.log_metrics(res.metrics("val/"), step=step if step is not None else i)

    # 2. test episodes: final and best of each policy; 3. generalization of the final checkpoints
    if generalization is None:
        generalization = cfg.eval.generalization
    gen_tasks = generalization_tasks(tasks) if generalization else []
    frames = out / "frames"
    groups: dict[str, list[dict[str, Any]]] = {k: [] for k in REPORTS}
    for r in policies:
        groups["final"] += units(r.checkpoints[-1], tasks, split, r.seeds, frames)
        if best_ck[r.name] != r.checkpoints[-1]:
            groups["best"] += units(best_ck[r.name], tasks, split, r.seeds)
        if gen_tasks:
            groups["generalization"] += units(r.checkpoints[-1], gen_tasks, split, r.seeds)
    paths = iter(execute([u for g in groups.values() for u in g]))
    loaded = {g: [EvalResult.load(next(paths)) for _ in us] for g, us in groups.items()}
    final = EvalResult.merge(loaded["final"])
    # a policy whose best checkpoint is its final one contributes its final test episodes to "best"
    final_is_best = {r.checkpoints[-1] for r in policies if best_ck[r.name] == r.checkpoints[-1]}
    same = [u for u in groups["final"] if u["checkpoint"] in final_is_best]
    best = EvalResult.merge(loaded["best"] + [EvalResult.load(u["out"]) for u in same])
    gen = EvalResult.merge(loaded["generalization"]) if loaded["generalization"] else None
    ev = Evaluation(final=final, best=best, generalization=gen, seeds={r.name: list(r.seeds) for r in policies},
                    final_checkpoints={r.name: r.checkpoints[-1] for r in policies}, best_checkpoints=best_ck,
                    validation_curves=curves)

    tables = {"final": ({name: final}, f"{name}: final checkpoint"),
              "best": ({f"{name} (best)": best}, f"{name}: best checkpoint on validation")}
    if gen is not None:
        tables["generalization"] = ({f"{name} (generalization)": gen}, f"{name}: generalization (final checkpoint)")
    ev.files = write_report(tables, out, extra=ev.extra(), logger=logger)
    paper = paper_tables_markdown(name, final, best, gen)
    if paper is not None:
        atomic_write_text(out / PAPER_TABLES_MD, paper)
        ev.files["paper"] = {"md": out / PAPER_TABLES_MD}
        if logger is not None:
            logger.log_artifact(out / PAPER_TABLES_MD, "results")
    summary = {"final": final.to_dict(), "best": best.to_dict(), **ev.extra(), "out_dir": str(out.absolute())}
    atomic_write_text(out / EVALUATION_JSON, json.dumps(summary, indent=1, default=str))
    if logger is not None:
        logger.log_metrics(ev.metrics())
        if frames.is_dir():
            for f in sorted(frames.iterdir()):
                logger.log_artifact(f, "rollouts")
    return ev
