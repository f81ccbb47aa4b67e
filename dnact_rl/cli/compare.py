"""``dnact compare``: train and evaluate DNAct and its ablations under one protocol.

Examples::

    dnact compare --preset tiny --methods dnact,lfs,no-diffusion --workdir runs/compare-tiny
    dnact compare --preset paper --workdir runs/compare-paper                 # on a GPU machine: every method
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnact_rl.cli.common import writing
from dnact_rl.cli.evaluate import add_protocol_flags, protocol_config
from dnact_rl.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    c = subparsers.add_parser(
        "compare", help="train and evaluate DNAct and its ablations under one protocol",
        description="Every method (dnact, lfs, no-diffusion, dinov2, clip, task-agnostic, diffusion-actions) on the "
                    "same demos and seeds, sharing stage outputs; tables in WORKDIR/eval/compare, one MLflow run "
                    "per method. On a GPU machine the paper preset trains on CUDA.")
    c.add_argument("--methods", default="all", help="comma-separated method names or 'all' (default)")
    add_protocol_flags(c)
    c.add_argument("--keep-going", action="store_true", help="record a failing method and continue")
    c.add_argument("--no-track", action="store_true", help="no MLflow tracking")
    c.add_argument("--progress", action="store_true", help="progress bars for each stage")
    c.set_defaults(func=_compare)


def _compare(args: argparse.Namespace) -> int:
    from dnact_rl.compare import CompareError, compare_methods, resolve_methods

    try:
        resolve_methods(args.methods)
    except CompareError as e:  # a bad --methods value is a usage error
        raise UsageError(str(e)) from e
    cfg = protocol_config(args)
    with writing(args.workdir):
        res = compare_methods(cfg, args.methods, args.workdir, tasks=args.tasks,
                              logger_factory=(lambda c, w: None) if args.no_track else None,
                              keep_going=args.keep_going, progress=args.progress)
    sys.stdout.write(res.markdown)
    sys.stdout.write(f"tables: {res.tables['final']['md'].parent}\n")
    if res.mlflow_run_id:
        sys.stdout.write(f"MLflow parent run {res.mlflow_run_id} (mlflow ui --backend-store-uri "
                         f"sqlite:///{Path(args.workdir).resolve() / 'mlflow.db'})\n")
    return 1 if res.failures else 0
