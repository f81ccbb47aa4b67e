"""One protocol for every method: DNAct and its ablations, trained and evaluated the same way.

:data:`METHODS` is the list of methods (the paper's ablation table): the config overrides that
make each. :func:`compare_methods` runs every method through the pipeline's one stage runner
(``dnact_rl.pipeline.run_stages`` over ``pipeline.STAGES``, the runner the Prefect flows use) in this
process, from the demos to the evaluation (``dnact_rl.evaluation.run``), on the same demos, with the same
seeds. Stage outputs live in folders named by a hash of exactly the config they depend on
(:func:`method_stage_keys`) and finish with a manifest that is checked before reuse, so every stage output
two methods share is made once: every method
trains on the same demos, the ablations that change only training flags share the pretrained encoder, LfS skips
pretraining, the feature-extractor ablations share the demos, task-agnostic pretraining collects only its
pretraining tasks' demos, and "actions from diffusion" (an inference-time switch) shares DNAct's trained weights.
A method whose stages are all done is not run again (nor tracked again): a rerun only rewrites the comparison
tables. Each evaluated method's best-on-validation policy is registered by the evaluate stage itself
(``pipeline.register_policy``: ``<model_name>-<method>``, DNAct's as ``<model_name>``, alias ``champion``), as
in the flows.

Output: each method's evaluate stage folder ``<workdir>/evaluate/<method>-<key>/`` (tables, charts,
rollout frames), the comparison ``<workdir>/eval/compare/{final,best,generalization}/results.{md,csv,json}``
with ``success_<kind>.png``, ``validation_curves.png`` and ``summary.md``, and an MLflow parent run
with one nested run per method (and in it one per stage that ran); each carries its headline
(``MLflowTracker.log_headline``: the short metrics ``success_final`` ... — ``success_final/<method>`` on the
parent —, the table as the run's description, the charts as top-level artifacts).
"""
from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dnact_rl.config import DNActConfig
from dnact_rl.errors import DNActError
from dnact_rl.evaluation import EvalResult, Evaluation, default_tasks, seed_config

log = logging.getLogger(__name__)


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
    MethodSpec("task-agnostic", "task-agnostic pretraining", {}, pretrain_on_other_tasks=True, paper_success=54.1,
               description="pretrain the 3D encoder on demos of tasks that are not trained or evaluated on"),
    MethodSpec("diffusion-actions", "actions from diffusion", {}, _ablation("--actions-from-diffusion"),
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


# ============================================================================ result
@dataclass
class MethodResult:
    """One method's evaluation and the stage folders it came from."""

    name: str
    evaluation: Evaluation
    evaluate_dir: Path
    train_dirs: list[Path]
    pretrain_dir: Path | None
    mlflow_run_id: str | None = None
    reused: bool = False  # finished by an earlier run: nothing ran and nothing was tracked again

    @property
    def final(self) -> EvalResult:
        return self.evaluation.final

    @property
    def best(self) -> EvalResult:
        return self.evaluation.best

    @property
    def generalization(self) -> EvalResult | None:
        return self.evaluation.generalization


@dataclass
class ComparisonResult:
    """Every method's results and where the tables and pictures were written."""

    methods: dict[str, MethodResult]
    tables: dict[str, dict[str, Path]]  # "final" / "best" / "generalization" -> {"md", "csv", "json", "png"}
    figures: dict[str, Path]
    markdown: str
    mlflow_run_id: str | None = None
    stages_ran: list[tuple[str, str]] = field(default_factory=list)  # (stage, key) actually run, in order
    failures: dict[str, str] = field(default_factory=dict)

    def final(self) -> dict[str, EvalResult]:
        return {m: r.final for m, r in self.methods.items()}


# ============================================================================ stages
def method_stage_keys(cfg: DNActConfig, method: MethodSpec | str, tasks: Sequence[str] | None = None,
                      suite: Sequence[str] | None = None, seed: int | None = None) -> dict[str, str | None]:
    """The ``dnact_rl.pipeline`` stage keys a method runs (equal keys = one shared stage output; None = no such stage)."""
    from dnact_rl import pipeline

    spec = METHODS[method] if isinstance(method, str) else method
    tasks = list(tasks if tasks is not None else default_tasks(cfg))
    train_cfg, _ = method_config(cfg.replace(**{"demos.tasks": tuple(tasks)}), spec, tasks, suite)
    if seed is not None:
        train_cfg = seed_config(train_cfg, seed)
    return pipeline.method_stage_keys(train_cfg, spec.inference_overrides)


def _jsonable(obj: Any) -> Any:
    try:
        return json.loads(json.dumps(obj, default=str))
    except (TypeError, ValueError):
        return str(obj)


# ============================================================================ comparison
def compare_methods(cfg: DNActConfig, methods: Sequence[str] | str | None, workdir: str | Path,
                    logger_factory: Callable[[DNActConfig, Path], Any] | None = None, *, tasks: Sequence[str] | None = None,
                    keep_going: bool = False, log_models: bool = True, progress: bool = False) -> ComparisonResult:
    """Train and evaluate each method under one protocol; write tables, pictures and MLflow runs.

    Args:
        cfg: the base config (a preset); each method applies its :data:`METHODS` overrides to it.
        methods: names from :data:`METHODS` (list or comma-separated; None = all).
        workdir: run folder (the pipeline's stage folders, ``eval/compare``, ``mlflow.db``).
        logger_factory: ``(cfg, workdir) -> tracker`` with ``parent_run``/``stage_run``, ``log_headline`` and the
            ``MetricLogger`` methods (default :meth:`MLflowTracker.from_config`); a factory
            returning None disables tracking.
        tasks: training/evaluation tasks (default ``cfg.demos.tasks`` or the suite).
        keep_going: record a failing method's error and continue with the others.
    """
    from dnact_rl.evaluation.report import headline_line, headline_metrics, validation_curve_chart, write_report
    from dnact_rl.evaluation.selection import checkpoint_step
    from dnact_rl.tracking import MLflowTracker

    from dnact_rl.features import require_feature_models

    start = time.monotonic()
    specs = resolve_methods(methods)
    require_feature_models(cfg)  # the foundation models' weights at hand before any stage runs
    root = Path(workdir).expanduser().resolve()
    root.mkdir(parents=True, exist_ok=True)
    tasks = list(tasks if tasks is not None else default_tasks(cfg))
    cfg = cfg.replace(**{"demos.tasks": tuple(tasks)})
    factory = logger_factory or (lambda c, w: MLflowTracker.from_config(c, w))
    tracker = factory(cfg, root)
    ran: list[tuple[str, str]] = []
    results: dict[str, MethodResult] = {}
    failures: dict[str, str] = {}

    parent = tracker.parent_run(f"compare-{cfg.preset}", {"dnact.kind": "comparison"}) if tracker else contextlib.nullcontext()
    with parent as parent_id:
        if tracker is not None:
            tracker.log_config(cfg)
            tracker.log_params({"compare": {"methods": [m.name for m in specs], "tasks": tasks}})
        for spec in specs:
            try:
                results[spec.name] = _run_method(spec, cfg, tasks, root, tracker, ran, log_models, progress)
            except Exception as e:  # noqa: BLE001 - recorded or re-raised below
                if not keep_going:
                    raise
                log.exception("method %s failed", spec.name)
                failures[spec.name] = f"{type(e).__name__}: {e}"
        if not results:
            raise CompareError(f"every method failed: {failures}")
        out = root / "eval" / "compare"
        extra = {"methods": {n: {"label": METHODS[n].label, "paper_success": METHODS[n].paper_success,
                                 "overrides": _jsonable(dict(METHODS[n].overrides)),
                                 "inference_overrides": _jsonable(dict(METHODS[n].inference_overrides)),
                                 "evaluate_dir": str(r.evaluate_dir), "train_dirs": [str(p) for p in r.train_dirs],
                                 "best_checkpoints": list(r.evaluation.best_checkpoints.values())}
                             for n, r in results.items()},
                 "failures": failures, "seeds": list(cfg.eval.seeds), "preset": cfg.preset}
        reports = {"final": ({n: r.final for n, r in results.items()}, "Success rate (%) of the final checkpoints"),
                   "best": ({n: r.best for n, r in results.items()},
                            "Success rate (%) of the best checkpoints (chosen on validation seeds)")}
        gens = {n: r.generalization for n, r in results.items() if r.generalization is not None}
        if gens:
            reports["generalization"] = (gens, "Generalization: success rate (%) of the final checkpoints")
        tables = write_report(reports, out, extra=extra, logger=tracker)
        figures = {k: t["png"] for k, t in tables.items()}
        curves, best_steps = {}, {}
        for n, r in results.items():
            for policy, curve in r.evaluation.validation_curves.items():
                label = f"{n}/seed{r.evaluation.seeds[policy][0]}"
                curves[label] = curve
                best_steps[label] = checkpoint_step(r.evaluation.best_checkpoints[policy])
        if curves:
            figures["validation"] = validation_curve_chart(curves, out / "validation_curves.png", best_steps)
        md = "\n".join(Path(t["md"]).read_text() for t in tables.values())
        if failures:
            md += "\nFailed methods: " + "; ".join(f"{k}: {v}" for k, v in failures.items()) + "\n"
        (out / "summary.md").write_text(md)
        if tracker is not None:
            # the headline first (the run page lists metrics in logging order): each method's short metrics
            # (success_final/<method> ...), the tables as the description, the charts at the top of the artifacts
            headline = {f"{k}/{n}": v for n, r in results.items()
                        for k, v in headline_metrics(r.final, r.best, r.generalization).items()}
            wall = time.monotonic() - start
            note = "\n".join([*(headline_line(METHODS[n].label, r.final, r.best, r.generalization) for n, r in results.items()),
                              f"{len(results)} method(s) on {len(tasks)} task(s); {wall / 60:.1f} min", "", md])
            tracker.log_headline({**headline, "wall_minutes": wall / 60}, note, list(figures.values()))
            if "validation" in figures:
                tracker.log_artifact(figures["validation"], "plots")
            for n, r in results.items():
                tracker.log_metrics({f"{n}/success/mean": r.final.overall().mean, f"{n}/best/success/mean": r.best.overall().mean})
    return ComparisonResult(methods=results, tables=tables, figures=figures, markdown=md,
                            mlflow_run_id=parent_id if tracker is not None else None, stages_ran=ran,
                            failures=failures)


def _run_method(spec: MethodSpec, cfg: DNActConfig, tasks: list[str], workdir: Path, tracker: Any,
                ran: list[tuple[str, str]], log_models: bool, progress: bool) -> MethodResult:
    """One method: the pipeline's stages for its config (``pipeline.run_stages`` in this process), in a tracking run
    of its own that is opened only when a stage runs; the stages that ran are appended to ``ran`` as ``(stage, key)``."""
    from dnact_rl.pipeline import LocalExecutor, log_pretrain_pictures, plan_stages

    train_cfg, eval_cfg = method_config(cfg, spec, tasks)
    if not log_models:
        train_cfg = train_cfg.replace(**{"tracking.register_model": False})
    plan = plan_stages(train_cfg, workdir, inference_overrides=spec.inference_overrides)
    out, pretrain_dir = plan.folders["evaluate"], plan.folders.get("pretrain")
    train_dirs = list(plan.folders["train"].values())
    if not plan.pending:  # an earlier run made every stage of this method: reuse it, open no tracking run
        return MethodResult(name=spec.name, evaluation=Evaluation.load(out), evaluate_dir=out, train_dirs=train_dirs,
                            pretrain_dir=pretrain_dir, reused=True)
    start = time.monotonic()
    run_cm = tracker.parent_run(spec.name, {"dnact.kind": "method", "dnact.method": spec.name}) if tracker else contextlib.nullcontext()
    with run_cm as run_id:
        if tracker is not None:
            tracker.log_config(eval_cfg)
            tracker.log_params({"method": {"name": spec.name, "label": spec.label}})
        ran.extend((c.stage, c.key) for c in plan.run(LocalExecutor(tracker=tracker, progress=progress)))
        ev = Evaluation.load(out)
        if tracker is not None:
            from dnact_rl.evaluation.report import log_evaluation_headline
            from dnact_rl.pipeline import headline_pictures

            log_evaluation_headline(tracker, spec.label, ev.final, ev.best, ev.generalization,  # first: listed first
                                    wall_seconds=time.monotonic() - start, pictures=headline_pictures(out, pretrain_dir))
            tracker.log_metrics(ev.metrics())
            if pretrain_dir is not None:
                log_pretrain_pictures(pretrain_dir, tracker)  # on every method run using this encoder
    return MethodResult(name=spec.name, evaluation=ev, evaluate_dir=out, train_dirs=train_dirs,
                        pretrain_dir=pretrain_dir, mlflow_run_id=run_id if tracker is not None else None)
