"""The whole pipeline as one Prefect flow (``dnact_pipeline``), deployable with ``flows.deploy``."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from prefect import flow

from flows._runner import default_workdir, one_line_known_faults, parent_tracking, task_runner_for, tracking_ids
from flows.evaluate import results_table
from flows.stages import PrefectExecutor


def pipeline_config(preset: str = "tiny", tasks: list[str] | None = None, features: str | None = None,
                    lfs: bool = False, no_diffusion: bool = False, actions_from_diffusion: bool = False,
                    pretrain_tasks: list[str] | None = None, overrides: dict[str, Any] | None = None, base=None):
    """The config a pipeline run uses: ``base`` (or a preset), the CLI's options, then dotted overrides.

    The ablation flags map to overrides through :func:`dnact_rl.overrides.ablation_overrides`, as on every command.
    """
    from dnact_rl.config import make_config
    from dnact_rl.overrides import ablation_overrides

    o: dict[str, Any] = {"demos.tasks": tuple(tasks)} if tasks else {}  # default: the preset's demos.tasks
    if features:
        o["features.extractor"] = features
    o.update(ablation_overrides({"lfs": lfs, "no_diffusion": no_diffusion, "actions_from_diffusion": actions_from_diffusion}))
    if pretrain_tasks:
        o["pretrain.tasks"] = tuple(pretrain_tasks)
    o.update(overrides or {})
    cfg = base if base is not None else make_config(preset)
    return cfg.replace(**o) if o else cfg


@flow(name="dnact_pipeline", task_runner=task_runner_for())
def dnact_pipeline(preset: str = "tiny", tasks: list[str] | None = None, workdir: str | None = None,
                   tracking_uri: str | None = None, features: str | None = None, lfs: bool = False,
                   no_diffusion: bool = False, actions_from_diffusion: bool = False,
                   pretrain_tasks: list[str] | None = None, overrides: dict[str, Any] | None = None,
                   config_json: str | None = None) -> dict:
    """The pipeline's stages (``dnact_rl.pipeline.STAGES``) through the one runner, each stage call that runs a
    Prefect task; returns the stage folders and the results table.

    ``config_json`` (a full config) takes precedence over ``preset`` and the option flags. The run holds the
    workdir's writer lock (:func:`dnact_rl.locks.writer_lock`; ``python -m flows.full_pipeline`` takes it before
    Prefect starts): a second pipeline on the same workdir stops at once.
    """
    from dnact_rl.config import DNActConfig
    from dnact_rl.features import require_feature_models
    from dnact_rl.locks import writer_lock
    from dnact_rl.pipeline import method_name, run_stages

    one_line_known_faults()
    cfg = DNActConfig.from_json(config_json) if config_json else pipeline_config(
        preset, tasks, features, lfs, no_diffusion, actions_from_diffusion, pretrain_tasks, overrides)
    require_feature_models(cfg)  # the foundation models' weights at hand, before the hours of work that lead to them
    workdir = default_workdir(cfg, workdir)
    name = method_name(cfg)
    start, run_name = time.monotonic(), f"pipeline-{name}"
    with writer_lock(workdir, command=f"pipeline flow {run_name} ({cfg.preset})"), \
            parent_tracking(cfg, workdir, tracking_uri, run_name=run_name) as tracking:
        folders = run_stages(cfg, workdir, executor=PrefectExecutor(tracking_ids(tracking))).folders
        results_dir, pre = folders["evaluate"], folders.get("pretrain")
        table = results_table(results_dir, name, tracking)
        _log_summary(tracking, run_name, results_dir, pre, time.monotonic() - start)
    trained = {s: str(p) for s, p in folders["train"].items()}
    return {"demos": str(folders["collect"]), "pretrain_demos": _str(folders.get("pretrain_collect")),
            "features": _str(folders.get("features")), "pretrain": _str(pre), "train": trained,
            "results_dir": str(results_dir), "table": table, "diagnosis": _diagnosis_table(trained),
            "tracking_uri": tracking["tracking_uri"], "parent_run_id": tracking["parent_run_id"]}


def _str(path: Path | None) -> str | None:
    return None if path is None else str(path)


def _diagnosis_table(trained: dict) -> str:
    """The offline diagnostic of each trained policy's final checkpoint (:mod:`dnact_rl.diagnose`), as text."""
    from dnact_rl.diagnose import format_table, read_csv
    from dnact_rl.pipeline import read_manifest

    parts = []
    for seed, folder in sorted(trained.items()):
        m = read_manifest(folder)
        if "diagnosis" in m.outputs:
            parts.append(f"offline diagnostic, train seed {seed} ({m.path('diagnosis')}):\n{format_table(read_csv(m.path('diagnosis')))}")
    return "\n\n".join(parts)


def _log_summary(tracking: dict, run_name: str, results_dir, pretrain_dir, wall_seconds: float) -> None:
    """The headline on the parent run, so runs compare at a glance in MLflow: the evaluation's metrics, the short
    headline metrics (``success_final`` ...), a description, and the success charts and the encoder's rendered
    views (``views.png``) as top-level artifacts, which the run page opens."""
    from dnact_rl.evaluation import Evaluation, log_evaluation_headline
    from dnact_rl.pipeline import headline_pictures

    tracker = tracking["tracker"]
    ev = Evaluation.load(results_dir)
    final_md = Path(results_dir) / "final" / "results.md"
    # the headline first: the run page lists metrics in the order they were logged
    log_evaluation_headline(tracker, run_name, ev.final, ev.best, ev.generalization, wall_seconds=wall_seconds,
                            pictures=headline_pictures(results_dir, pretrain_dir), table=final_md.read_text())
    tracker.log_metrics(ev.metrics())
    tracker.log_artifact(final_md, "results")


def run_pipeline(cfg, workdir: str | Path, tracking_uri: str | None = None) -> dict:
    """Run the pipeline flow for a config (the caller sets up Prefect, e.g. PREFECT_HOME)."""
    return dnact_pipeline(config_json=cfg.to_json(), workdir=str(workdir), tracking_uri=tracking_uri)


