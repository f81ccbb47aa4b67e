"""The main job: collect → features → pretrain → train → evaluate, as one Prefect flow.

``python -m flows.full_pipeline`` runs the tiny preset with embedded defaults that need no
setup: Prefect's temporary local server, MLflow on SQLite in the run folder, all data
under one run folder (``runs/<preset>`` unless ``--workdir``). Stages whose outputs exist
and are valid are skipped (see :mod:`dnact_rl.pipeline`).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any


def build_parser() -> argparse.ArgumentParser:
    from dnact_rl.config import FEATURE_EXTRACTORS, PRESETS

    p = argparse.ArgumentParser(prog="python -m flows.full_pipeline", description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="tiny", choices=PRESETS, help="config preset (default: tiny; paper = the paper's run, for a GPU)")
    p.add_argument("--tasks", nargs="+", default=None, help="task ids (default: the preset's tasks; see `dnact tasks`)")
    p.add_argument("--workdir", default=None, help="run folder (default: runs/<preset>)")
    p.add_argument("--tracking-uri", default=None, help="MLflow tracking URI (default: sqlite:///<workdir>/mlflow.db)")
    p.add_argument("--features", default=None, choices=FEATURE_EXTRACTORS, help="2D feature extractor distilled in pretraining")
    p.add_argument("--lfs", action="store_true", help="ablation: learning from scratch (no pretrained 3D encoder)")
    p.add_argument("--no-diffusion", action="store_true", help="ablation: without the diffusion objective")
    p.add_argument("--actions-from-diffusion", action="store_true", help="ablation: act with DDPM samples")
    p.add_argument("--pretrain-tasks", nargs="+", default=None, help="ablation: pretrain the encoder on these tasks' demos")
    p.add_argument("--set", nargs="*", default=[], metavar="SECTION.FIELD=VALUE", help="config overrides, JSON values")
    return p


def _parse_overrides(items: list[str]) -> dict[str, Any]:
    import json

    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--set expects SECTION.FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    workdir = Path(args.workdir or f"runs/{args.preset}").resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    # Prefect's temporary server and its results live in the run folder too.
    os.environ.setdefault("PREFECT_HOME", str(workdir / ".prefect"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    import dnact_rl  # noqa: F401  (process environment)
    from dnact_rl.config import ConfigError
    from flows.dnact_pipeline import pipeline_config, run_pipeline

    try:
        cfg = pipeline_config(args.preset, args.tasks, args.features, args.lfs, args.no_diffusion, args.actions_from_diffusion,
                              args.pretrain_tasks, _parse_overrides(args.set))
    except ConfigError as e:
        sys.stderr.write(f"configuration error: {e}\n")
        return 2
    start = time.time()
    out = run_pipeline(cfg, workdir, args.tracking_uri)
    minutes = (time.time() - start) / 60
    sys.stdout.write("\n" + out["table"] + "\n\n")
    if out.get("diagnosis"):
        sys.stdout.write(out["diagnosis"] + "\n\n")
    sys.stdout.write(f"pipeline finished in {minutes:.1f} min; results in {out['results_dir']}\n")
    uri = out.get("tracking_uri")
    if uri:
        sys.stdout.write(f"open the MLflow UI:  .venv/bin/mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
