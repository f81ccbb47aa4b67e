"""The main job: every pipeline stage, from the demos to the evaluation, as one Prefect flow.

``python -m flows.full_pipeline`` (or ``dnact pipeline``, the same options) runs the tiny preset
with embedded defaults that need no setup: Prefect's temporary local server, MLflow on SQLite in
the run folder, all data under one run folder (``runs/<preset>`` unless ``--workdir``). Stages
whose outputs exist and are valid are skipped (see :mod:`dnact_rl.pipeline`). :func:`register` adds
``pipeline`` to ``dnact`` through the ``dnact_rl.commands`` entry point of pyproject.toml: the CLI sits
below the flows and does not import them.

Faults end it on one line and a non-zero exit, never a traceback: a project error, a full disk or a read-only
folder, a second job on the same run folder (its writer lock, taken before Prefect starts, names the other
process), a unit that keeps killing its worker; a worker that dies once is replaced and its unit retried.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from flows._runner import DEFAULT_WORKDIR  # imports no Prefect: PREFECT_HOME is set below, before Prefect loads


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The pipeline's options (shared by ``dnact pipeline``); flags mean what they mean in :mod:`dnact_rl.overrides`."""
    from dnact_rl.config import FEATURE_EXTRACTORS, PRESETS
    from dnact_rl.overrides import add_ablation_flags, add_set_flag

    p.add_argument("--preset", default="tiny", choices=PRESETS, help="config preset (default: tiny; paper-tasks = the paper's ten tasks on a CPU in ~1 h; paper = the paper's sizes, for a GPU)")
    p.add_argument("--config", type=Path, default=None, help="a config JSON (dnact config show) instead of --preset")
    p.add_argument("--tasks", nargs="+", default=None, help="task ids (default: the preset's tasks; see `dnact tasks`)")
    p.add_argument("--workdir", default=None, help="run folder (default: runs/<preset>)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: sqlite:///<workdir>/mlflow.db)")
    p.add_argument("--features", default=None, choices=FEATURE_EXTRACTORS, help="2D feature extractor distilled in pretraining")
    add_ablation_flags(p)
    p.add_argument("--pretrain-tasks", nargs="+", default=None, help="ablation: pretrain the encoder on these tasks' demos")
    add_set_flag(p)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m flows.full_pipeline", description=__doc__.splitlines()[0])
    add_arguments(p)
    return p


def register(subparsers: argparse._SubParsersAction) -> None:
    """``dnact pipeline`` (the ``dnact_rl.commands`` entry point): :func:`run` under the CLI's error handler."""
    p = subparsers.add_parser("pipeline", help="run every pipeline stage, from demos to the evaluation (Prefect)",
                              description="every stage of dnact_rl.pipeline.STAGES, from the demos to the evaluation, as "
                                          "one Prefect flow; stages whose outputs exist and are valid are skipped.")
    add_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Build the config from ``args``, run the pipeline flow holding the workdir's writer lock, print the tables;
    project errors propagate."""
    from dnact_rl.config import DNActConfig
    from dnact_rl.locks import writer_lock
    from dnact_rl.overrides import ablation_overrides, parse_set

    base = DNActConfig.from_json(args.config) if args.config is not None else None
    preset = base.preset if base is not None else args.preset
    workdir = Path(args.workdir or DEFAULT_WORKDIR.format(preset=preset)).resolve()
    with writer_lock(workdir):  # before Prefect starts: a second job on this workdir stops at once
        # Prefect's temporary server and its results live in the run folder too (set before Prefect is imported).
        os.environ.setdefault("PREFECT_HOME", str(workdir / ".prefect"))
        os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
        from flows.dnact_pipeline import pipeline_config, run_pipeline

        cfg = pipeline_config(preset, args.tasks, args.features, pretrain_tasks=args.pretrain_tasks,
                              overrides={**ablation_overrides(args), **parse_set(args.set)}, base=base)
        from dnact_rl.features import require_feature_models

        require_feature_models(cfg)  # in seconds, before Prefect's server starts: the weights the config needs
        start = time.time()
        out = run_pipeline(cfg, workdir, args.tracking_uri)
    minutes = (time.time() - start) / 60
    sys.stdout.write("\n" + out["table"] + "\n\n")
    if out.get("diagnosis"):
        sys.stdout.write(out["diagnosis"] + "\n\n")
    sys.stdout.write(f"pipeline finished in {minutes:.1f} min; results in {out['results_dir']}\n")
    uri = out.get("tracking_uri")
    if uri:
        from dnact_rl.tracking import MLflowTracker, ui_url

        sys.stdout.write(f"open the MLflow UI:  .venv/bin/mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000\n")
        exp = MLflowTracker(tracking_uri=uri, experiment=cfg.tracking.experiment).experiment_id
        sys.stdout.write(f"  this run: {ui_url('http://127.0.0.1:5000', exp, out['parent_run_id'])}\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m flows.full_pipeline``: a project error is one line on stderr and exit 1."""
    from dnact_rl.errors import DNActError, one_line

    args = build_parser().parse_args(argv)
    try:
        return run(args)
    except (DNActError, OSError) as e:
        sys.stderr.write(f"pipeline: {one_line(e)}\n")
        return getattr(e, "exit_code", 1)


if __name__ == "__main__":
    raise SystemExit(main())
