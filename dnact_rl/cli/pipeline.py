"""``dnact pipeline``: the full pipeline as one Prefect flow (same options as ``python -m flows.full_pipeline``)."""
from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    from flows.full_pipeline import add_arguments

    p = subparsers.add_parser("pipeline", help="run every pipeline stage, from demos to the evaluation (Prefect)",
                              description="every stage of dnact_rl.pipeline.STAGES, from the demos to the evaluation, as "
                                          "one Prefect flow; stages whose outputs exist and are valid are skipped.")
    add_arguments(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from flows.full_pipeline import run

    return run(args)
