"""The main job: collect → features → pretrain → train → evaluate, as one Prefect flow.

``python -m flows.full_pipeline`` runs the tiny preset with embedded defaults that need no
setup: Prefect's temporary local server, MLflow on SQLite in the run folder, all data
under one run folder (``runs/<preset>`` unless ``--workdir``). Stages whose outputs exist
and are valid are skipped (see :mod:`flows.stages`).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

DEFAULT_WORKDIR = "runs/{preset}"
#: Tasks each preset runs when ``--tasks`` is not given (empty = the whole suite).
PRESET_TASKS: dict[str, tuple[str, ...]] = {
    "tiny": (),
    "smoke": (),
    "paper": (),
}


def pipeline_config(preset: str = "tiny", tasks: list[str] | None = None, features: str | None = None,
                    lfs: bool = False, no_diffusion: bool = False, actions_from_diffusion: bool = False,
                    pretrain_tasks: list[str] | None = None, overrides: dict[str, Any] | None = None):
    """The config a pipeline run uses: a preset, the CLI's options, then dotted overrides."""
    from dnact_rl.config import make_config

    o: dict[str, Any] = {"demos.tasks": tuple(tasks) if tasks else PRESET_TASKS.get(preset, ())}
    if features:
        o["features.extractor"] = features
    if lfs:
        o["variant.use_pretrained_encoder"] = False
    if no_diffusion:
        o["variant.use_diffusion"] = False
    if actions_from_diffusion:
        o["variant.actions_from_diffusion"] = True
    if pretrain_tasks:
        o["pretrain.tasks"] = tuple(pretrain_tasks)
    o.update(overrides or {})
    return make_config(preset, **o)


def method_name(cfg) -> str:
    """A readable name for the method a config trains (folders and MLflow run names)."""
    parts = []
    if not cfg.variant.use_pretrained_encoder:
        parts.append("lfs")
    if not cfg.variant.use_diffusion:
        parts.append("no-diffusion")
    if cfg.variant.actions_from_diffusion:
        parts.append("actions-from-diffusion")
    if cfg.variant.use_pretrained_encoder and cfg.features.extractor != "efficientnet":
        parts.append(cfg.features.extractor)
    if cfg.variant.use_pretrained_encoder and cfg.pretrain.tasks:
        parts.append("task-agnostic")
    return "-".join(parts) or "dnact"


def _flow():
    from prefect import flow

    from flows._runner import parent_tracking, task_runner_for
    from flows.collect_demos import collect
    from flows.evaluate import evaluate
    from flows.extract_features import extract
    from flows.pretrain import pretrain
    from flows.train import train

    @flow(name="dnact_pipeline", task_runner=task_runner_for())
    def full_pipeline_flow(config_json: str, workdir: str, tracking_uri: str | None = None) -> dict:
        """collect → features → pretrain → train → evaluate; returns stage folders and the results table."""
        from dnact_rl.config import DNActConfig

        cfg = DNActConfig.from_json(config_json)
        name = method_name(cfg)
        with parent_tracking(cfg, workdir, tracking_uri, run_name=f"pipeline-{name}") as tracking:
            demos = collect(cfg, workdir)
            feats = extract(cfg, workdir, demos)
            pre = pretrain(cfg, workdir, demos, feats, tracking=tracking) if cfg.variant.use_pretrained_encoder else None
            trained = train(cfg, workdir, demos, pre, name=name, tracking=tracking)
            ev = evaluate(cfg, workdir, trained, name=name, tracking=tracking)
            _log_summary(tracking, ev["results_dir"])
        return {"demos": demos, "features": feats, "pretrain": pre, "train": trained, "results_dir": str(ev["results_dir"]),
                "table": ev["table"], "tracking_uri": tracking["tracking_uri"], "parent_run_id": tracking["parent_run_id"]}

    return full_pipeline_flow


def _log_summary(tracking: dict, results_dir) -> None:
    """The headline numbers on the parent run too, so runs compare at a glance in MLflow."""
    import json

    from dnact_rl.evaluate import EvalResult

    final = Path(results_dir) / "final" / "results.json"
    doc = json.loads(final.read_text())
    for res in doc["results"].values():
        tracking["tracker"].log_metrics(EvalResult.from_dict(res).metrics())
    tracking["tracker"].log_artifact(final.parent / "results.md", "results")


def run_pipeline(cfg, workdir: str | Path, tracking_uri: str | None = None) -> dict:
    """Library entry point used by the CLI and the tests (the caller sets up Prefect)."""
    return _flow()(config_json=cfg.to_json(), workdir=str(workdir), tracking_uri=tracking_uri)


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
    workdir = Path(args.workdir or DEFAULT_WORKDIR.format(preset=args.preset)).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    # Prefect's temporary server and its results live in the run folder too.
    os.environ.setdefault("PREFECT_HOME", str(workdir / ".prefect"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "INFO")
    import dnact_rl  # noqa: F401  (process environment)
    from dnact_rl.config import ConfigError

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
    sys.stdout.write(f"pipeline finished in {minutes:.1f} min; results in {out['results_dir']}\n")
    uri = out.get("tracking_uri")
    if uri:
        sys.stdout.write(f"open the MLflow UI:  .venv/bin/mlflow ui --backend-store-uri {uri} --host 127.0.0.1 --port 5000\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
