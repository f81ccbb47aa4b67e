"""One protocol for every method: DNAct and its ablations, trained and evaluated the same way.

:data:`METHODS` is the list of methods (the paper's ablation table): the config overrides that make each, under
one name — the name :func:`dnact_rl.pipeline.method_name` gives its folders and registered model, and the ablation
flag of the same name (``--lfs``, ``--no-diffusion``, ``--actions-from-diffusion``). :func:`compare_methods` runs
every method through the pipeline's one stage runner (``dnact_rl.pipeline.plan_stages`` over
``pipeline.STAGES``, the runner the Prefect flows use) in this process, from the demos to the evaluation
(``dnact_rl.evaluation.run``), on the same demos, with the same seeds.

Units. The work is cut into **(method, training seed)** units (:func:`unit_configs`): the unit of seed ``s``
trains with ``train.seed = s`` and plays evaluation seed ``s`` (the protocol's one policy per seed), so each unit
is a train and an evaluate stage call of its own. A unit's stages live in folders named by a hash of exactly the
config they depend on and finish with a manifest checked before reuse, so a finished unit is never redone, an
interrupted one resumes (its training from its last checkpoint: ``train_policy(resume=True)`` in the same stage
folder; its evaluation from its finished work units), a later call with more seeds runs only the new ones, and
every stage output two units share is made once: every method trains on the same demos, the ablations that change
only training flags share the pretrained encoder, LfS skips pretraining, the feature-extractor ablations share the
demos, task-agnostic pretraining collects only its pretraining tasks' demos, and "actions from diffusion" (an
inference-time switch) shares DNAct's trained weights. The unit of the base config's own seed *is* the base config
(the paper-tasks preset's): the main job's stages (``dnact pipeline``) are DNAct's unit of that seed.

The table. Whatever this call ran, the comparison is the union of every unit of the base config finished in the
workdir (:func:`finished_units`, from the evaluate stage manifests): ``dnact compare --methods lfs`` after
``dnact compare --methods dnact`` shows both. Each method's seeds merge (mean ± std over seeds, the Wilson interval
over all test episodes); :func:`ablation_table` sets them beside the paper's ablation table.

Output: each unit's evaluate stage folder ``<workdir>/evaluate/<method>-<key>/`` (tables, charts, rollout frames),
the comparison ``<workdir>/eval/compare/`` — ``ablation.md`` (:func:`ablation_table`),
``{final,best,generalization}/results.{md,csv,json}`` with ``success_<kind>.png``, ``validation_curves.png`` and
``summary.md`` — and in MLflow (one experiment, ``tracking.experiment``) a parent run per call with one nested run
per unit that ran (``<method>/seed<s>``, and in it one per stage that ran); each unit's run carries the same
metric keys (:data:`~dnact_rl.evaluation.report.HEADLINE` and :meth:`Evaluation.metrics`), so the UI's compare
view lines methods up. Each evaluated unit's best-on-validation policy is registered by the evaluate stage
itself (``pipeline.register_policy``: ``<model_name>-<method>``, DNAct's as ``<model_name>``, alias
``champion``), as in the flows.
"""
from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dnact_rl.config import DNActConfig
from dnact_rl.errors import DNActError
from dnact_rl.evaluation import EvalResult, Evaluation, default_tasks
from dnact_rl.evaluation.protocol import train_seeds as protocol_train_seeds

log = logging.getLogger(__name__)

#: The method every ratio is taken to, and whose interval the others' are set against.
REFERENCE = "dnact"


@dataclass(frozen=True)
class MethodSpec:
    """One row of the ablation table.

    ``overrides``: dotted config overrides that define the method (training-relevant).
    ``inference_overrides``: overrides that change only how a trained policy acts; the
    method shares the training run of the config without them.
    ``pretrain_on_other_tasks``: pretrain the 3D encoder on suite tasks *not* trained on.
    ``paper_success``: the paper's average success rate (%) for reference (RLBench, not ours).
    """

    name: str
    label: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    inference_overrides: Mapping[str, Any] = field(default_factory=dict)
    pretrain_on_other_tasks: bool = False
    paper_success: float | None = None
    description: str = ""


def _ablation(flag: str) -> dict[str, Any]:
    """The overrides of one ablation flag (:data:`dnact_rl.overrides.ABLATIONS`): a method and the CLI flag of the same
    name are one config, so they share their stages."""
    from dnact_rl.overrides import ABLATIONS

    return {a.key: a.value for a in ABLATIONS if a.flag == flag}


#: demos per pretraining task of task-agnostic pretraining: the paper's DNAct* (five out-of-domain tasks, fifty each)
TASK_AGNOSTIC_DEMOS = 50

METHODS: dict[str, MethodSpec] = {m.name: m for m in (
    MethodSpec("dnact", "DNAct", {}, paper_success=59.6,
               description="pretrained 3D encoder (neural rendering + 2D feature distillation) + diffusion training"),
    MethodSpec("lfs", "LfS", _ablation("--lfs"), paper_success=33.2,
               description="learning from scratch: PointNeXt features only, no pretrained 3D encoder"),
    MethodSpec("no-diffusion", "w/o diffusion objective", _ablation("--no-diffusion"),
               paper_success=51.8, description="behaviour cloning of the Q-heads only"),
    MethodSpec("dinov2", "SD → DINOv2", {"features.extractor": "dinov2"}, paper_success=52.4,
               description="distil DINOv2 features instead of the default extractor"),
    MethodSpec("clip", "SD → CLIP", {"features.extractor": "clip"}, paper_success=53.2,
               description="distil CLIP features instead of the default extractor"),
    MethodSpec("task-agnostic", "task-agnostic pretraining", {"pretrain.demos_per_task": TASK_AGNOSTIC_DEMOS},
               pretrain_on_other_tasks=True, paper_success=54.1,
               description="pretrain the 3D encoder on demos of tasks that are not trained or evaluated on, fifty each"),
    MethodSpec("actions-from-diffusion", "actions from diffusion", {}, _ablation("--actions-from-diffusion"),
               paper_success=14.2, description="act with DDPM samples of the noise predictor instead of the Q-heads"),
)}


class CompareError(DNActError, RuntimeError):
    """The comparison cannot run as asked (unknown method, impossible split of tasks, ...)."""


def resolve_methods(names: Sequence[str] | str | None) -> list[MethodSpec]:
    """Method specs from names (a list or comma-separated string; None/"all" = every method)."""
    if names is None or names == "all":
        return list(METHODS.values())
    if isinstance(names, str):
        names = [n.strip() for n in names.split(",") if n.strip()]
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise CompareError(f"unknown method(s) {unknown}; known methods: {list(METHODS)}")
    if len(set(names)) != len(names):
        raise CompareError(f"method listed twice in {list(names)}")
    return [METHODS[n] for n in names]


def method_config(cfg: DNActConfig, method: MethodSpec, tasks: Sequence[str] | None = None,
                  suite: Sequence[str] | None = None) -> tuple[DNActConfig, DNActConfig]:
    """``(train_cfg, eval_cfg)`` of a method: the base config with its overrides applied.

    ``train_cfg`` decides every stage up to training; ``eval_cfg`` adds the inference-only overrides.
    For ``pretrain_on_other_tasks`` the pretraining tasks are the suite tasks not in ``tasks``.
    """
    overrides = dict(method.overrides)
    if method.pretrain_on_other_tasks:
        tasks = list(tasks if tasks is not None else default_tasks(cfg))
        if suite is None:
            import envs

            suite = envs.list_tasks()
        others = [t for t in suite if t not in tasks]
        if not others:
            raise CompareError(f"method {method.name!r} pretrains on tasks that are not trained on, but the training tasks "
                               f"{tasks} cover the whole suite; set demos.tasks to a strict subset of {list(suite)}")
        overrides["pretrain.tasks"] = tuple(others)
    train_cfg = cfg.replace(**overrides) if overrides else cfg
    eval_cfg = train_cfg.replace(**dict(method.inference_overrides)) if method.inference_overrides else train_cfg
    return train_cfg, eval_cfg


# ============================================================================ units: (method, training seed)
def seed_unit_config(cfg: DNActConfig, seed: int) -> DNActConfig:
    """The config of training seed ``seed``'s unit: ``train.seed = seed``, playing evaluation seed ``seed`` only (the
    protocol's policy of that seed, ``eval.train_per_seed``, as a run of its own). Of a config that already trains
    one policy on its one seed (``eval.seeds == (train.seed,)``, the tiny and paper-tasks presets) it is that config."""
    seed = int(seed)
    return cfg.replace(**{"eval.seeds": (seed,), "eval.train_per_seed": False, "train.seed": seed})


def _per_seed(cfg: DNActConfig) -> bool:
    """Whether each policy of ``cfg`` plays its own evaluation seed, so that its units are per seed."""
    return bool(cfg.eval.train_per_seed) or tuple(cfg.eval.seeds) == (int(cfg.train.seed),)


def _check_seeds(seeds: Iterable[int]) -> list[int]:
    out = [int(s) for s in seeds]
    if not out or any(s < 0 for s in out) or len(set(out)) != len(out):
        raise CompareError(f"training seeds must be distinct ints >= 0, at least one; got {out}")
    return out


def unit_configs(cfg: DNActConfig, seeds: Sequence[int] | None = None) -> dict[int, DNActConfig]:
    """The comparison's units of a base config, by training seed (:func:`seed_unit_config` of each).

    ``seeds`` (``dnact compare --train-seeds``) name them; by default they are the protocol's training seeds
    (:func:`~dnact_rl.evaluation.protocol.train_seeds`). A base config that trains one policy for several
    evaluation seeds (``eval.train_per_seed`` off, ``eval.seeds`` not just ``train.seed``) is one unit, itself.
    """
    if seeds is None and not _per_seed(cfg):
        return {int(cfg.train.seed): cfg}
    return {s: seed_unit_config(cfg, s) for s in _check_seeds(protocol_train_seeds(cfg) if seeds is None else seeds)}


def _unit_calls(unit_cfg: DNActConfig, spec: MethodSpec, tasks: Sequence[str], workdir: Path,
               suite: Sequence[str] | None = None) -> dict[str, list[Any]]:
    """A unit's stage calls by stage (:func:`dnact_rl.pipeline.stage_calls`: keys and folders, nothing read)."""
    from dnact_rl.pipeline import stage_calls

    train_cfg, _ = method_config(unit_cfg, spec, tasks, suite)
    return stage_calls(train_cfg, workdir, inference_overrides=spec.inference_overrides)


def _recorded_seeds(workdir: Path) -> set[int]:
    """The evaluation seeds the finished evaluate stages of ``workdir`` played (their manifests' ``train_dirs``)."""
    from dnact_rl.pipeline import MANIFEST, StageError, read_manifest

    seeds: set[int] = set()
    for manifest in sorted((workdir / "evaluate").glob(f"*/{MANIFEST}")):
        with contextlib.suppress(StageError, ValueError, TypeError, AttributeError):
            seeds.update(int(s) for s in read_manifest(manifest.parent).info.get("train_dirs", {}))
    return seeds


def finished_units(cfg: DNActConfig, workdir: str | Path, *, tasks: Sequence[str] | None = None,
                   seeds: Sequence[int] | None = None, suite: Sequence[str] | None = None) -> dict[str, dict[int, Path]]:
    """Every (method, training seed) unit of the base config ``cfg`` whose evaluate stage is finished in ``workdir``:
    ``{method: {seed: evaluate folder}}``, methods in :data:`METHODS` order.

    A unit is finished when the evaluate stage folder its config names (:func:`dnact_rl.pipeline.stage_dir`: the
    method's name and the hash of exactly its config) holds a valid manifest of that key
    (:func:`~dnact_rl.pipeline.manifest_valid`), so a stage of another base config (another preset, ``train.lr``,
    task set, episode count) never matches. The seeds looked at are ``seeds`` (default: :func:`unit_configs`'s) and
    every evaluation seed a finished evaluate stage of the workdir records, so units of earlier calls with other
    ``--train-seeds`` are found; a one-unit base config (:func:`unit_configs`) has only its own unit.
    """
    return {m: {s: calls["evaluate"][0].folder for s, calls in by_seed.items()}
            for m, by_seed in _finished_calls(cfg, workdir, tasks=tasks, seeds=seeds, suite=suite).items()}


def _finished_calls(cfg: DNActConfig, workdir: str | Path, *, tasks: Sequence[str] | None = None,
                    seeds: Sequence[int] | None = None,
                    suite: Sequence[str] | None = None) -> dict[str, dict[int, dict[str, list[Any]]]]:
    """:func:`finished_units`, each unit as its stage calls (:func:`_unit_calls`)."""
    from dnact_rl.pipeline import manifest_valid

    root = Path(workdir).expanduser().resolve()
    tasks = list(tasks if tasks is not None else default_tasks(cfg))
    cfg = cfg.replace(**{"demos.tasks": tuple(tasks)})
    units = unit_configs(cfg, seeds)
    if seeds is not None or _per_seed(cfg):
        for s in sorted(_recorded_seeds(root) - set(units)):
            with contextlib.suppress(DNActError):  # a seed this config has no unit of (e.g. past its validation seeds)
                units[s] = seed_unit_config(cfg, s)
    found: dict[str, dict[int, dict[str, list[Any]]]] = {}
    for spec in METHODS.values():
        for seed, unit_cfg in units.items():
            try:
                calls = _unit_calls(unit_cfg, spec, tasks, root, suite)
            except CompareError:  # no such unit: task-agnostic when the tasks cover the suite
                continue
            evaluate = calls["evaluate"][0]
            if manifest_valid(evaluate.folder, evaluate.key):
                found.setdefault(spec.name, {})[seed] = calls
    return found


# ============================================================================ result
@dataclass
class UnitResult:
    """One (method, training seed) unit: its evaluation and the stage folders it came from."""

    method: str
    seed: int
    evaluation: Evaluation
    evaluate_dir: Path
    train_dir: Path
    pretrain_dir: Path | None
    mlflow_run_id: str | None = None
    reused: bool = False  # finished before this call: nothing ran and nothing was tracked again


def merge_evaluations(evaluations: Sequence[Evaluation]) -> Evaluation:
    """The evaluations of one method's separately trained seeds as one (their policies side by side, the results
    merged: mean ± std over seeds, the Wilson interval over all episodes)."""
    if not evaluations:
        raise CompareError("merge_evaluations needs at least one evaluation")
    if len(evaluations) == 1:
        return evaluations[0]
    gens = [e.generalization for e in evaluations if e.generalization is not None]

    def union(attr: str) -> dict[str, Any]:
        return {k: v for e in evaluations for k, v in getattr(e, attr).items()}

    return Evaluation(final=EvalResult.merge([e.final for e in evaluations]),
                      best=EvalResult.merge([e.best for e in evaluations]),
                      generalization=EvalResult.merge(gens) if len(gens) == len(evaluations) else None,
                      seeds=union("seeds"), final_checkpoints=union("final_checkpoints"),
                      best_checkpoints=union("best_checkpoints"), validation_curves=union("validation_curves"))


@dataclass
class MethodResult:
    """One method: its units by training seed, and their evaluations merged (:func:`merge_evaluations`)."""

    name: str
    units: dict[int, UnitResult]
    evaluation: Evaluation = field(init=False)

    def __post_init__(self) -> None:
        self.units = dict(sorted(self.units.items()))
        self.evaluation = merge_evaluations([u.evaluation for u in self.units.values()])

    @property
    def final(self) -> EvalResult:
        return self.evaluation.final

    @property
    def best(self) -> EvalResult:
        return self.evaluation.best

    @property
    def generalization(self) -> EvalResult | None:
        return self.evaluation.generalization

    @property
    def seeds(self) -> list[int]:
        return list(self.units)

    @property
    def train_dirs(self) -> list[Path]:
        return [u.train_dir for u in self.units.values()]

    @property
    def evaluate_dirs(self) -> list[Path]:
        return [u.evaluate_dir for u in self.units.values()]

    @property
    def reused(self) -> bool:
        """Every unit was finished before this call."""
        return all(u.reused for u in self.units.values())


@dataclass
class ComparisonResult:
    """Every method's results and where the tables and pictures were written."""

    methods: dict[str, MethodResult]
    # "ablation" -> {"md"}; "final" / "best" / "generalization" -> {"md", "csv", "json", "png"}
    tables: dict[str, dict[str, Path]]
    figures: dict[str, Path]
    markdown: str
    mlflow_run_id: str | None = None
    stages_ran: list[tuple[str, str]] = field(default_factory=list)  # (stage, key) actually run, in order
    failures: dict[str, str] = field(default_factory=dict)  # "<method>/seed<s>" -> error

    def final(self) -> dict[str, EvalResult]:
        return {m: r.final for m, r in self.methods.items()}


# ============================================================================ stages
def method_stage_keys(cfg: DNActConfig, method: MethodSpec | str, tasks: Sequence[str] | None = None,
                      suite: Sequence[str] | None = None, seed: int | None = None) -> dict[str, str | None]:
    """The ``dnact_rl.pipeline`` stage keys a method's unit runs (equal keys = one shared stage output; None = no
    such stage): of training seed ``seed`` (:func:`seed_unit_config`), or of the base config's own unit."""
    from dnact_rl import pipeline

    spec = METHODS[method] if isinstance(method, str) else method
    tasks = list(tasks if tasks is not None else default_tasks(cfg))
    base = cfg.replace(**{"demos.tasks": tuple(tasks)})
    unit = seed_unit_config(base, seed) if seed is not None else base
    train_cfg, _ = method_config(unit, spec, tasks, suite)
    return pipeline.method_stage_keys(train_cfg, spec.inference_overrides)


def _jsonable(obj: Any) -> Any:
    try:
        return json.loads(json.dumps(obj, default=str))
    except (TypeError, ValueError):
        return str(obj)


# ============================================================================ the ablation table
def ablation_table(final: Mapping[str, EvalResult], generalization: Mapping[str, EvalResult] | None = None, *,
                   reference: str = REFERENCE) -> str:
    """The paper's ablation table beside ours, one row per method of ``final`` (names of :data:`METHODS`, in order).

    Columns: the paper's average success (%); ours, the final checkpoints' mean success over seeds (each seed's:
    the mean over tasks) with its 95 % Wilson interval over all test episodes; mean ± std over training seeds;
    the ratio of our mean to our ``reference``'s (the paper's ratio beside it); the generalization variants'
    success with its interval; and a note: "inside the intervals" where the method's interval overlaps the
    reference's, else whether it lies above or below it.
    """
    from dnact_rl.evaluation.report import _pct

    def interval(result: EvalResult) -> str:
        o = result.overall()
        return f"{_pct(o.mean)} [{_pct(o.wilson_low)}, {_pct(o.wilson_high)}]"

    generalization = generalization or {}
    ref = final.get(reference)
    ref_o = ref.overall() if ref is not None else None
    ref_paper = METHODS[reference].paper_success if reference in METHODS else None
    level = int(round(100 * next(iter(final.values())).confidence)) if final else 95
    lines = [f"| Method | Paper % | Ours % [{level} % Wilson] | Mean ± std over seeds | Ratio to DNAct (paper) "
             f"| Generalization % [{level} % Wilson] | Note |",
             "|---|---:|---:|---:|---:|---:|---|"]
    for name, result in final.items():
        spec = METHODS.get(name)
        o = result.overall()
        paper = spec.paper_success if spec is not None else None
        over_seeds = (f"{_pct(o.mean)} ± {_pct(o.std)} ({o.n_seeds} seeds)" if o.n_seeds > 1
                      else f"{_pct(o.mean)} (1 seed)")
        ratio = f"{o.mean / ref_o.mean:.2f}" if ref_o is not None and ref_o.mean > 0 else "–"
        if paper is not None and ref_paper:
            ratio += f" ({paper / ref_paper:.2f})"
        gen = interval(generalization[name]) if name in generalization else "–"
        if ref_o is None:
            note = "–"
        elif name == reference:
            note = "reference"
        elif o.wilson_high < ref_o.wilson_low:
            note = "below DNAct's interval"
        elif o.wilson_low > ref_o.wilson_high:
            note = "above DNAct's interval"
        else:
            note = "inside the intervals"
        lines.append(f"| {spec.label if spec is not None else name} | {f'{paper:.1f}' if paper is not None else '–'} "
                     f"| {interval(result)} | {over_seeds} | {ratio} | {gen} | {note} |")
    episodes = {n: len(r.episodes) for n, r in final.items()}
    lines += ["", f"Ablations, final checkpoints. Paper %: DNAct's reported average success (RLBench, 25 episodes × 3 "
                  f"seeds). Ours: this suite's tasks, mean over seeds [{level} % Wilson interval over all test episodes; "
                  f"episodes per method: {episodes}]; ratio: our mean over our DNAct's (the paper's in parentheses)."]
    return "\n".join(lines) + "\n"


# ============================================================================ comparison
def compare_methods(cfg: DNActConfig, methods: Sequence[str] | str | None, workdir: str | Path,
                    logger_factory: Callable[[DNActConfig, Path], Any] | None = None, *, tasks: Sequence[str] | None = None,
                    train_seeds: Sequence[int] | None = None, keep_going: bool = False, log_models: bool = True,
                    progress: bool = False) -> ComparisonResult:
    """Train and evaluate each (method, training seed) unit under one protocol; write the comparison of every
    finished unit of ``cfg`` in ``workdir`` (:func:`finished_units`), its pictures and MLflow runs.

    Args:
        cfg: the base config (a preset); each method applies its :data:`METHODS` overrides to it.
        methods: names from :data:`METHODS` (list or comma-separated; None = all).
        workdir: run folder (the pipeline's stage folders, ``eval/compare``, ``mlflow.db``).
        logger_factory: ``(cfg, workdir) -> tracker`` with ``parent_run``/``stage_run``, ``log_headline`` and the
            ``MetricLogger`` methods (default :meth:`MLflowTracker.from_config`); a factory
            returning None disables tracking.
        tasks: training/evaluation tasks (default ``cfg.demos.tasks`` or the suite).
        train_seeds: the training seeds to run (:func:`unit_configs`; default the protocol's).
        keep_going: record a failing unit's error and continue with the others.
    """
    from dnact_rl.evaluation.report import headline_line, headline_metrics, validation_curve_chart, write_report
    from dnact_rl.evaluation.selection import checkpoint_step
    from dnact_rl.features import require_feature_models
    from dnact_rl.tracking import MLflowTracker
    from storage.atomic import atomic_write_text

    start = time.monotonic()
    specs = resolve_methods(methods)
    require_feature_models(cfg)  # the foundation models' weights at hand before any stage runs
    root = Path(workdir).expanduser().resolve()
    root.mkdir(parents=True, exist_ok=True)
    tasks = list(tasks if tasks is not None else default_tasks(cfg))
    cfg = cfg.replace(**{"demos.tasks": tuple(tasks)})
    units = unit_configs(cfg, train_seeds)
    factory = logger_factory or (lambda c, w: MLflowTracker.from_config(c, w))
    tracker = factory(cfg, root)
    ran: list[tuple[str, str]] = []
    done: dict[tuple[str, int], UnitResult] = {}
    failures: dict[str, str] = {}

    parent = tracker.parent_run(f"compare-{cfg.preset}", {"dnact.kind": "comparison"}) if tracker else contextlib.nullcontext()
    with parent as parent_id:
        if tracker is not None:
            tracker.log_config(cfg)
            tracker.log_params({"compare": {"methods": [m.name for m in specs], "tasks": tasks, "train_seeds": list(units)}})
        for seed, unit_cfg in units.items():  # seed-major: every method of a seed before the next seed
            for spec in specs:
                try:
                    done[spec.name, seed] = _run_unit(spec, seed, unit_cfg, tasks, root, tracker, ran, log_models, progress)
                except Exception as e:  # noqa: BLE001 - recorded or re-raised below
                    if not keep_going:
                        raise
                    log.exception("method %s, training seed %d failed", spec.name, seed)
                    failures[f"{spec.name}/seed{seed}"] = f"{type(e).__name__}: {e}"
        found = _finished_calls(cfg, root, tasks=tasks, seeds=train_seeds)
        lost = [f"{m}/seed{s}" for m, s in done if s not in found.get(m, {})]
        if lost:  # the runner and the search disagree on a unit's folder: a bug, never a table without its row
            raise CompareError(f"units {lost} ran but their evaluate stages are not found finished in {root}")
        results = {name: MethodResult(name, {s: done.get((name, s)) or _finished_unit(name, s, calls)
                                             for s, calls in by_seed.items()})
                   for name, by_seed in found.items()}
        if not results:
            raise CompareError(f"no method has a finished evaluation in {root}; failures: {failures}")
        out = root / "eval" / "compare"
        extra = {"methods": {n: {"label": METHODS[n].label, "paper_success": METHODS[n].paper_success,
                                 "overrides": _jsonable(dict(METHODS[n].overrides)),
                                 "inference_overrides": _jsonable(dict(METHODS[n].inference_overrides)),
                                 "train_seeds": r.seeds,
                                 "units": {str(s): {"evaluate_dir": str(u.evaluate_dir), "train_dir": str(u.train_dir),
                                                    "best_checkpoints": list(u.evaluation.best_checkpoints.values()),
                                                    "ran_now": not u.reused}
                                           for s, u in r.units.items()}}
                             for n, r in results.items()},
                 "failures": failures, "preset": cfg.preset}
        reports = {"final": ({n: r.final for n, r in results.items()}, "Success rate (%) of the final checkpoints"),
                   "best": ({n: r.best for n, r in results.items()},
                            "Success rate (%) of the best checkpoints (chosen on validation seeds)")}
        gens = {n: r.generalization for n, r in results.items() if r.generalization is not None}
        if gens:
            reports["generalization"] = (gens, "Generalization: success rate (%) of the final checkpoints")
        tables = write_report(reports, out, extra=extra, logger=tracker)
        figures = {k: t["png"] for k, t in tables.items()}
        ablation = ablation_table(reports["final"][0], gens)
        atomic_write_text(out / "ablation.md", ablation)
        tables = {"ablation": {"md": out / "ablation.md"}, **tables}
        curves, best_steps = {}, {}
        for n, r in results.items():
            for u in r.units.values():
                for policy, curve in u.evaluation.validation_curves.items():
                    label = f"{n}/seed{u.seed}"
                    curves[label] = curve
                    best_steps[label] = checkpoint_step(u.evaluation.best_checkpoints[policy])
        if curves:
            figures["validation"] = validation_curve_chart(curves, out / "validation_curves.png", best_steps)
        md = "\n".join([f"### Ablations: the paper's table beside ours\n\n{ablation}",
                        *(Path(t["md"]).read_text() for k, t in tables.items() if k != "ablation")])
        if failures:
            md += "\nFailed units: " + "; ".join(f"{k}: {v}" for k, v in failures.items()) + "\n"
        atomic_write_text(out / "summary.md", md)
        if tracker is not None:
            # the headline first (the run page lists metrics in logging order): each method's short metrics
            # (success_final/<method> ...), the tables as the description, the charts at the top of the artifacts
            headline = {f"{k}/{n}": v for n, r in results.items()
                        for k, v in headline_metrics(r.final, r.best, r.generalization).items()}
            wall = time.monotonic() - start
            note = "\n".join([*(headline_line(METHODS[n].label, r.final, r.best, r.generalization) for n, r in results.items()),
                              f"{len(results)} method(s) on {len(tasks)} task(s); {wall / 60:.1f} min", "", md])
            tracker.log_headline({**headline, "wall_minutes": wall / 60}, note, list(figures.values()))
            tracker.log_artifact(out / "ablation.md", "results")
            if "validation" in figures:
                tracker.log_artifact(figures["validation"], "plots")
            for n, r in results.items():
                tracker.log_metrics({f"{n}/success/mean": r.final.overall().mean, f"{n}/best/success/mean": r.best.overall().mean})
    return ComparisonResult(methods=results, tables=tables, figures=figures, markdown=md,
                            mlflow_run_id=parent_id if tracker is not None else None, stages_ran=ran,
                            failures=failures)


def _finished_unit(method: str, seed: int, calls: Mapping[str, list[Any]]) -> UnitResult:
    """A unit finished before this call (:func:`_finished_calls`), from its stage calls' folders."""
    evaluate_dir = calls["evaluate"][0].folder
    return UnitResult(method=method, seed=seed, evaluation=Evaluation.load(evaluate_dir), evaluate_dir=evaluate_dir,
                      train_dir=calls["train"][0].folder,
                      pretrain_dir=calls["pretrain"][0].folder if "pretrain" in calls else None, reused=True)


def _run_unit(spec: MethodSpec, seed: int, unit_cfg: DNActConfig, tasks: list[str], workdir: Path, tracker: Any,
              ran: list[tuple[str, str]], log_models: bool, progress: bool) -> UnitResult:
    """One (method, training seed) unit: the pipeline's stages for its config (``pipeline.plan_stages`` run in this
    process), in a tracking run of its own (``<method>/seed<s>``) that is opened only when a stage runs; the stages
    that ran are appended to ``ran`` as ``(stage, key)``. An interrupted unit resumes: its stage folders are those
    of its config, where training continues from its last checkpoint and evaluation from its finished units."""
    from dnact_rl.pipeline import LocalExecutor, headline_pictures, log_pretrain_pictures, plan_stages

    train_cfg, eval_cfg = method_config(unit_cfg, spec, tasks)
    if not log_models:
        train_cfg = train_cfg.replace(**{"tracking.register_model": False})
    plan = plan_stages(train_cfg, workdir, inference_overrides=spec.inference_overrides)
    out, pretrain_dir = plan.folders["evaluate"], plan.folders.get("pretrain")
    (train_dir,) = plan.folders["train"].values()
    if not plan.pending:  # an earlier run made every stage of this unit: reuse it, open no tracking run
        return UnitResult(method=spec.name, seed=seed, evaluation=Evaluation.load(out), evaluate_dir=out, train_dir=train_dir,
                          pretrain_dir=pretrain_dir, reused=True)
    start = time.monotonic()
    tags = {"dnact.kind": "method", "dnact.method": spec.name, "dnact.train_seed": str(seed)}
    run_cm = tracker.parent_run(f"{spec.name}/seed{seed}", tags) if tracker else contextlib.nullcontext()
    with run_cm as run_id:
        if tracker is not None:
            tracker.log_config(eval_cfg)
            tracker.log_params({"method": {"name": spec.name, "label": spec.label, "train_seed": seed}})
        ran.extend((c.stage, c.key) for c in plan.run(LocalExecutor(tracker=tracker, progress=progress)))
        ev = Evaluation.load(out)
        if tracker is not None:
            from dnact_rl.evaluation.report import log_evaluation_headline

            log_evaluation_headline(tracker, f"{spec.label} (seed {seed})", ev.final, ev.best, ev.generalization,
                                    wall_seconds=time.monotonic() - start,  # first: listed first
                                    pictures=headline_pictures(out, pretrain_dir))
            tracker.log_metrics(ev.metrics())
            if pretrain_dir is not None:
                log_pretrain_pictures(pretrain_dir, tracker)  # on every method run using this encoder
    return UnitResult(method=spec.name, seed=seed, evaluation=ev, evaluate_dir=out, train_dir=train_dir,
                      pretrain_dir=pretrain_dir, mlflow_run_id=run_id if tracker is not None else None)
