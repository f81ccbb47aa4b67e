"""One protocol for every method: DNAct and its ablations, trained and evaluated the same way.

:data:`METHODS` maps a method name to the config overrides that make it (the paper's
ablation table). :func:`compare_methods` runs each method through the same library
stages — ``collect_demos`` → ``build_feature_cache`` → ``pretrain_encoder`` →
``build_keyframe_dataset`` → ``train_policy`` (one policy per evaluation seed, with
``train.seed`` = that seed, when ``cfg.eval.train_per_seed``) → :func:`dnact_rl.evaluate.evaluate_run`
— on the same demos, with the same seeds, and reuses every stage output two methods share:
stage outputs live in folders named by a hash of exactly the config they depend on
(:func:`method_stage_keys`), and a finished stage leaves a ``dnact_rl.pipeline`` manifest that is
checked (outputs present, sizes and checksums unchanged) before reuse. So the ablations that change only training flags share the pretrained encoder,
LfS skips pretraining, the feature-extractor ablations share the demos, and "actions from
diffusion" (an inference-time switch) shares DNAct's trained weights.

Output: ``<workdir>/eval/compare/results.{md,csv,json}`` (final checkpoints),
``<workdir>/eval/compare/best/…`` (best checkpoints, chosen on validation seeds),
``<workdir>/eval/compare/generalization/…``, bar-chart PNGs, each method's own results in
``<workdir>/eval/<method>/``, and an MLflow parent run with one nested run per method.
"""
from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dnact_rl.config import DNActConfig
from dnact_rl.evaluate import EvalResult, RunEvaluation, default_tasks, evaluate_run, write_results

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


METHODS: dict[str, MethodSpec] = {m.name: m for m in (
    MethodSpec("dnact", "DNAct", {}, paper_success=59.6,
               description="pretrained 3D encoder (neural rendering + 2D feature distillation) + diffusion training"),
    MethodSpec("lfs", "LfS", {"variant.use_pretrained_encoder": False}, paper_success=33.2,
               description="learning from scratch: PointNeXt features only, no pretrained 3D encoder"),
    MethodSpec("no-diffusion", "w/o diffusion objective", {"variant.use_diffusion": False, "loss.diffusion": 0.0},
               paper_success=51.8, description="behaviour cloning of the Q-heads only"),
    MethodSpec("dinov2", "SD → DINOv2", {"features.extractor": "dinov2"}, paper_success=52.4,
               description="distil DINOv2 features instead of the default extractor"),
    MethodSpec("clip", "SD → CLIP", {"features.extractor": "clip"}, paper_success=53.2,
               description="distil CLIP features instead of the default extractor"),
    MethodSpec("task-agnostic", "task-agnostic pretraining", {}, pretrain_on_other_tasks=True, paper_success=54.1,
               description="pretrain the 3D encoder on demos of tasks that are not trained or evaluated on"),
    MethodSpec("diffusion-actions", "actions from diffusion", {}, {"variant.actions_from_diffusion": True},
               paper_success=14.2, description="act with DDPM samples of the noise predictor instead of the Q-heads"),
)}


class CompareError(RuntimeError):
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
    name: str
    final: EvalResult
    best: EvalResult
    generalization: EvalResult | None
    runs: list[RunEvaluation]  # one per trained seed
    train_dirs: list[Path]
    pretrain_dir: Path | None
    mlflow_run_id: str | None = None
    model_version: str | None = None


@dataclass
class ComparisonResult:
    """Every method's results and where the tables and pictures were written."""

    methods: dict[str, MethodResult]
    tables: dict[str, dict[str, Path]]  # "final" / "best" / "generalization" -> {"md", "csv", "json"}
    figures: dict[str, Path]
    markdown: str
    mlflow_run_id: str | None = None
    stages_ran: list[tuple[str, str]] = field(default_factory=list)  # (stage, key) actually run, in order
    failures: dict[str, str] = field(default_factory=dict)

    def final(self) -> dict[str, EvalResult]:
        return {m: r.final for m, r in self.methods.items()}


# ============================================================================ stages
def _pretrain_cfg(train_cfg: DNActConfig, tasks: Sequence[str]) -> DNActConfig:
    """The config the encoder's collect/features/pretrain stages run with.

    Pretraining on other tasks gets its own demo store (``demos.tasks`` = those tasks), so
    its collect stage never reuses a store that lacks them.
    """
    others = tuple(train_cfg.pretrain.tasks)
    if others and set(others) != set(tasks):
        return train_cfg.replace(**{"demos.tasks": others})
    return train_cfg


def method_stage_keys(cfg: DNActConfig, method: MethodSpec | str, tasks: Sequence[str] | None = None,
                      suite: Sequence[str] | None = None, seed: int | None = None) -> dict[str, str | None]:
    """The ``dnact_rl.pipeline`` stage keys a method runs (equal keys = one shared stage output)."""
    from dnact_rl.pipeline import stage_key

    spec = METHODS[method] if isinstance(method, str) else method
    tasks = list(tasks if tasks is not None else default_tasks(cfg))
    train_cfg, _ = method_config(cfg.replace(**{"demos.tasks": tuple(tasks)}), spec, tasks, suite)
    if seed is not None:
        train_cfg = train_cfg.replace(**{"train.seed": int(seed)})
    out: dict[str, str | None] = {"collect": stage_key(train_cfg, "collect"), "pretrain_collect": None,
                                  "features": None, "pretrain": None}
    if train_cfg.variant.use_pretrained_encoder:
        pre = _pretrain_cfg(train_cfg, tasks)
        out.update(pretrain_collect=stage_key(pre, "collect"), features=stage_key(pre, "features"),
                   pretrain=stage_key(pre, "pretrain"))
    out["train"] = stage_key(train_cfg, "train")
    return out


class _Stages:
    """Runs (or reuses) the ``dnact_rl.pipeline`` stages, each in a nested tracking run when it runs.

    A stage is reused when its folder holds a valid manifest with the same key; ``ran`` records
    the stages actually run, as ``(stage, key)``.
    """

    def __init__(self, workdir: Path, tracker: Any, progress: bool) -> None:
        self.workdir = workdir
        self.tracker = tracker
        self.progress = progress
        self.language_encoders: dict[str, Any] = {}
        self.ran: list[tuple[str, str]] = []

    def language_encoder(self, cfg: DNActConfig):
        key = cfg.section_hash("features")
        if key not in self.language_encoders:
            from dnact_rl.features.language import make_language_encoder

            self.language_encoders[key] = make_language_encoder(cfg.features)
        return self.language_encoders[key]

    def run(self, stage: str, cfg: DNActConfig, fn: Callable[..., Path], *args: Any, run_name: str | None = None,
            name: str | None = None, **kwargs: Any) -> Path:
        import contextlib

        from dnact_rl.pipeline import manifest_valid, stage_dir, stage_key

        key = stage_key(cfg, stage)
        if manifest_valid(stage_dir(self.workdir, cfg, stage, name), key):
            return stage_dir(self.workdir, cfg, stage, name)
        if name is not None:
            kwargs["name"] = name
        cm = self.tracker.stage_run(run_name or stage) if self.tracker is not None else contextlib.nullcontext()
        with cm:
            out = fn(cfg, self.workdir, *args, **kwargs)
        self.ran.append((stage, key))
        return Path(out)

    def encoder_checkpoint(self, train_cfg: DNActConfig, tasks: Sequence[str]) -> Path:
        from dnact_rl import pipeline

        pre = _pretrain_cfg(train_cfg, tasks)
        demos = self.run("collect", pre, pipeline.collect_stage, run_name="collect")
        feats = self.run("features", pre, pipeline.features_stage, demos, run_name=f"features/{pre.features.extractor}",
                         progress=self.progress)
        out = self.run("pretrain", pre, pipeline.pretrain_stage, demos, feats, logger=self.tracker, progress=self.progress)
        if self.tracker is not None:  # rendered views + feature PCA and PSNR curves, on every method run using them
            for png in sorted((out / "run").glob("*.png"))[:8]:
                self.tracker.log_artifact(png, "pretrain")
        return out

    def train(self, cfg: DNActConfig, demos: Path, pretrain_dir: Path | None) -> tuple[Path, list[Path]]:
        from dnact_rl import pipeline

        out = self.run("train", cfg, pipeline.train_stage, demos, pretrain_dir, run_name=f"train/seed{cfg.train.seed}",
                       name=pipeline.method_name(cfg), logger=self.tracker, progress=self.progress)
        return out, pipeline.train_checkpoints(out)


def _jsonable(obj: Any) -> Any:
    try:
        return json.loads(json.dumps(obj, default=str))
    except (TypeError, ValueError):
        return str(obj)


def _policy_loader(inference_overrides: Mapping[str, Any]) -> Callable[[Path], Any]:
    """``load_policy``; with inference-only overrides, the checkpoint's model re-wrapped by ``make_actor``
    under its config plus those overrides (e.g. acting with DDPM samples from the same weights)."""
    from dnact_rl.train import load_policy

    if not inference_overrides:
        return load_policy

    def load(path: Path):
        from dnact_rl.agent import make_actor
        from dnact_rl.train import load_model

        model, encoder, ck_cfg = load_model(path)
        cfg = ck_cfg.replace(**dict(inference_overrides))
        actor = make_actor(cfg, encoder=encoder, model=model)
        actor.eval()
        return actor, cfg

    return load


# ============================================================================ comparison
def compare_methods(cfg: DNActConfig, methods: Sequence[str] | str | None, workdir: str | Path,
                    logger_factory: Callable[[DNActConfig, Path], Any] | None = None, *, tasks: Sequence[str] | None = None,
                    eval_kwargs: Mapping[str, Any] | None = None, keep_going: bool = False, log_models: bool = True,
                    progress: bool = False) -> ComparisonResult:
    """Train and evaluate each method under one protocol; write tables, pictures and MLflow runs.

    Args:
        cfg: the base config (a preset); each method applies its :data:`METHODS` overrides to it.
        methods: names from :data:`METHODS` (list or comma-separated; None = all).
        workdir: run folder (``storage.paths.RunPaths`` layout).
        logger_factory: ``(cfg, workdir) -> tracker`` with ``parent_run``/``stage_run`` and the
            ``MetricLogger`` methods (default :meth:`MLflowTracker.from_config`); a factory
            returning None disables tracking.
        tasks: training/evaluation tasks (default ``cfg.demos.tasks`` or the suite).
        eval_kwargs: extra arguments of :func:`evaluate_policy` (e.g. ``env_factory``, ``episodes``).
        keep_going: record a failing method's error and continue with the others.
    """
    from dnact_rl.plots import success_bar_chart, validation_curve_chart
    from dnact_rl.tracking import MLflowTracker
    from storage.paths import RunPaths

    specs = resolve_methods(methods)
    paths = RunPaths.at(workdir)
    paths.root.mkdir(parents=True, exist_ok=True)
    tasks = list(tasks if tasks is not None else default_tasks(cfg))
    cfg = cfg.replace(**{"demos.tasks": tuple(tasks)})
    factory = logger_factory or (lambda c, w: MLflowTracker.from_config(c, w))
    tracker = factory(cfg, paths.root)
    stages = _Stages(paths.root, tracker, progress)
    seeds = tuple(cfg.eval.seeds)
    eval_kwargs = dict(eval_kwargs or {})
    if "env_factory" not in eval_kwargs:
        from dnact_rl.evaluate import make_env_factory

        eval_kwargs["env_factory"] = make_env_factory(cfg, stages.language_encoder(cfg))
    results: dict[str, MethodResult] = {}
    failures: dict[str, str] = {}

    import contextlib

    parent = tracker.parent_run(f"compare-{cfg.preset}", {"dnact.kind": "comparison"}) if tracker else contextlib.nullcontext()
    with parent as parent_id:
        if tracker is not None:
            tracker.log_config(cfg)
            tracker.log_params({"compare": {"methods": [m.name for m in specs], "tasks": tasks}})
        from dnact_rl import pipeline

        demo_dir = stages.run("collect", cfg, pipeline.collect_stage)
        for spec in specs:
            try:
                results[spec.name] = _run_method(spec, cfg, tasks, seeds, demo_dir, stages, tracker, paths,
                                                 eval_kwargs, log_models)
            except Exception as e:  # noqa: BLE001 - recorded or re-raised below
                if not keep_going:
                    raise
                log.exception("method %s failed", spec.name)
                failures[spec.name] = f"{type(e).__name__}: {e}"
        if not results:
            raise CompareError(f"every method failed: {failures}")
        out = paths.eval("compare")
        tables: dict[str, dict[str, Path]] = {}
        figures: dict[str, Path] = {}
        extra = {"methods": {n: {"label": METHODS[n].label, "paper_success": METHODS[n].paper_success,
                                 "overrides": _jsonable(dict(METHODS[n].overrides)),
                                 "inference_overrides": _jsonable(dict(METHODS[n].inference_overrides)),
                                 "train_dirs": [str(p) for p in r.train_dirs],
                                 "best_checkpoints": [str(run.best_checkpoint) for run in r.runs]}
                             for n, r in results.items()},
                 "failures": failures, "seeds": list(seeds), "preset": cfg.preset}
        tables["final"] = write_results({n: r.final for n, r in results.items()}, out,
                                        title="Success rate (%) of the final checkpoints", extra=extra)
        tables["best"] = write_results({n: r.best for n, r in results.items()}, out / "best",
                                       title="Success rate (%) of the best checkpoints (chosen on validation seeds)")
        figures["final"] = success_bar_chart({n: r.final for n, r in results.items()}, out / "success_final.png",
                                             title="final checkpoints")
        figures["best"] = success_bar_chart({n: r.best for n, r in results.items()}, out / "success_best.png",
                                            title="best checkpoints (chosen on validation)")
        gens = {n: r.generalization for n, r in results.items() if r.generalization is not None}
        if gens:
            tables["generalization"] = write_results(gens, out / "generalization",
                                                     title="Generalization: success rate (%) of the final checkpoints")
            figures["generalization"] = success_bar_chart(gens, out / "success_generalization.png", title="generalization")
        curves = {f"{n}/seed{run.final.seeds[0]}": run.selection.curve()
                  for n, r in results.items() for run in r.runs if run.selection is not None}
        if curves:
            from dnact_rl.evaluate import checkpoint_step

            best_steps = {f"{n}/seed{run.final.seeds[0]}": checkpoint_step(run.best_checkpoint)
                          for n, r in results.items() for run in r.runs if run.selection is not None}
            figures["validation"] = validation_curve_chart(curves, out / "validation_curves.png", best_steps)
        md = "\n".join(Path(t["md"]).read_text() for t in tables.values())
        if failures:
            md += "\nFailed methods: " + "; ".join(f"{k}: {v}" for k, v in failures.items()) + "\n"
        (out / "summary.md").write_text(md)
        if tracker is not None:
            for t in tables.values():
                for p in t.values():
                    tracker.log_artifact(p, "tables")
            for p in figures.values():
                tracker.log_artifact(p, "figures")
            for n, r in results.items():
                tracker.log_metrics({f"{n}/success/mean": r.final.overall().mean, f"{n}/best/success/mean": r.best.overall().mean})
    return ComparisonResult(methods=results, tables=tables, figures=figures, markdown=md,
                            mlflow_run_id=parent_id if tracker is not None else None, stages_ran=list(stages.ran),
                            failures=failures)


def _run_method(spec: MethodSpec, cfg: DNActConfig, tasks: list[str], seeds: tuple[int, ...], demo_dir: Path,
                stages: _Stages, tracker: Any, paths: Any, eval_kwargs: dict[str, Any], log_models: bool) -> MethodResult:
    import contextlib

    from dnact_rl.plots import success_bar_chart

    train_cfg, eval_cfg = method_config(cfg, spec, tasks)
    run_cm = tracker.parent_run(spec.name, {"dnact.kind": "method", "dnact.method": spec.name}) if tracker else contextlib.nullcontext()
    with run_cm as run_id:
        if tracker is not None:
            tracker.log_config(eval_cfg)
            tracker.log_params({"method": {"name": spec.name, "label": spec.label}})
        pretrain_dir = stages.encoder_checkpoint(train_cfg, tasks) if train_cfg.variant.use_pretrained_encoder else None
        train_seeds = seeds if cfg.eval.train_per_seed else (train_cfg.train.seed,)
        runs: list[RunEvaluation] = []
        train_dirs: list[Path] = []
        for s in train_seeds:
            seed_cfg = train_cfg.replace(**{"train.seed": int(s)})
            tdir, ckpts = stages.train(seed_cfg, demo_dir, pretrain_dir)
            train_dirs.append(tdir)
            load_fn = _policy_loader(spec.inference_overrides)
            eval_seeds = (int(s),) if cfg.eval.train_per_seed else seeds
            ecm = tracker.stage_run(f"evaluate/seed{s}") if tracker else contextlib.nullcontext()
            with ecm:
                runs.append(evaluate_run(ckpts, eval_cfg, tasks, logger=tracker, load_fn=load_fn, seeds=eval_seeds,
                                         frames_dir=paths.eval(spec.name) / "rollouts" / f"seed{s}", **eval_kwargs))
        final = EvalResult.merge([r.final for r in runs])
        best = EvalResult.merge([r.best for r in runs])
        gens = [r.generalization for r in runs if r.generalization is not None]
        gen = EvalResult.merge(gens) if gens else None
        out = paths.eval(spec.name)
        write_results({spec.name: final}, out, title=f"{spec.label}: final checkpoints",
                      extra={"runs": [r.to_dict() for r in runs]})
        success_bar_chart({spec.name: final}, out / "success_final.png", title=f"{spec.label}: final checkpoints")
        version = None
        if tracker is not None:
            tracker.log_metrics(final.metrics())
            tracker.log_metrics(best.metrics("best/"))
            if gen is not None:
                tracker.log_metrics(gen.metrics("generalization/"))
            for p in sorted(out.glob("results.*")) + [out / "success_final.png"]:
                tracker.log_artifact(p, "eval")
            for p in sorted((out / "rollouts").rglob("*.png"))[:8] + sorted((out / "rollouts").rglob("*.gif"))[:4]:
                tracker.log_artifact(p, "rollouts")
            if log_models and eval_cfg.tracking.register_model and not spec.inference_overrides:
                # (a method defined by inference-only overrides shares another method's weights: not registered again)
                name = eval_cfg.tracking.model_name if spec.name == "dnact" else f"{eval_cfg.tracking.model_name}-{spec.name}"
                info = tracker.log_policy_model(runs[0].final_checkpoint, registered_model_name=name)
                version = str(getattr(info, "registered_model_version", None) or "") or None
    return MethodResult(name=spec.name, final=final, best=best, generalization=gen, runs=runs, train_dirs=train_dirs,
                        pretrain_dir=pretrain_dir, mlflow_run_id=run_id if tracker is not None else None,
                        model_version=version)
