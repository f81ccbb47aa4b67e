"""``dnact pipeline``: the full pipeline (same options as ``python -m flows.full_pipeline``)."""
from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    from flows.full_pipeline import main

    return main(args.pipeline_args)


def register(subparsers) -> None:
    p = subparsers.add_parser("pipeline", help="run collect → features → pretrain → train → evaluate (Prefect)",
                              add_help=False, description="Options as `python -m flows.full_pipeline --help`.")
    p.add_argument("pipeline_args", nargs=argparse.REMAINDER)
    p.set_defaults(func=_run)
