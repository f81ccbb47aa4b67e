"""``dnact compare``: train and evaluate DNAct and its ablations under one protocol.

Examples::

    dnact compare --preset paper-tasks --methods dnact,lfs,no-diffusion,actions-from-diffusion,task-agnostic --workdir runs/paper-tasks
    dnact compare --preset paper-tasks --methods dnact,lfs --train-seeds 0,1,2 --workdir runs/paper-tasks
    dnact compare --preset paper --workdir runs/compare-paper                 # on a GPU machine: every method
"""
from __future__ import annotations

import argparse
import sys

from dnact_rl.cli.common import writing
from dnact_rl.cli.evaluate import _seeds, add_protocol_flags, protocol_config
from dnact_rl.errors import UsageError

#: The method names of ``dnact_rl.compare.METHODS`` (listed here so that ``--help`` needs no import of it;
#: ``tests/test_compare.py`` checks that the two lists are one).
METHOD_NAMES = ("dnact", "lfs", "no-diffusion", "dinov2", "clip", "task-agnostic", "actions-from-diffusion")


def _train_seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = _seeds(text)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"--train-seeds must be comma-separated integers, got {text!r}") from e
    if len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise argparse.ArgumentTypeError(f"--train-seeds must be distinct integers >= 0, got {text!r}")
    return seeds


def register(subparsers: argparse._SubParsersAction) -> None:
    c = subparsers.add_parser(
        "compare", help="train and evaluate DNAct and its ablations under one protocol",
        description=f"Every method ({', '.join(METHOD_NAMES)}) on the same demos and seeds, sharing stage outputs; "
                    "each (method, training seed) is a unit that is made once, resumed when interrupted and reused "
                    "after. The tables in WORKDIR/eval/compare hold every finished unit of the config in WORKDIR, "
                    "not only this call's; one MLflow run per unit that runs. On a GPU machine the paper preset "
                    "trains on CUDA.")
    c.add_argument("--methods", default="all", help="comma-separated method names or 'all' (default)")
    add_protocol_flags(c)
    c.add_argument("--train-seeds", type=_train_seeds, default=None, metavar="SEEDS",
                   help="training seeds, e.g. 0,1,2: one policy per seed (train.seed), each playing its own evaluation "
                        "seed; finished seeds are reused (default: the preset's, eval.seeds with eval.train_per_seed)")
    c.add_argument("--keep-going", action="store_true", help="record a failing unit and continue")
    c.add_argument("--no-track", action="store_true", help="no MLflow tracking")
    c.add_argument("--progress", action="store_true", help="progress bars for each stage")
    c.set_defaults(func=_compare)


def _compare(args: argparse.Namespace) -> int:
    from dnact_rl.compare import CompareError, compare_methods, resolve_methods

    try:
        resolve_methods(args.methods)
    except CompareError as e:  # a bad --methods value is a usage error
        raise UsageError(str(e)) from e
    if args.train_seeds is not None and args.seeds is not None:
        raise UsageError("--train-seeds plays each policy on its own evaluation seed; give --train-seeds or --seeds, not both")
    cfg = protocol_config(args)
    with writing(args.workdir):
        res = compare_methods(cfg, args.methods, args.workdir, tasks=args.tasks, train_seeds=args.train_seeds,
                              logger_factory=(lambda c, w: None) if args.no_track else None,
                              keep_going=args.keep_going, progress=args.progress)
    sys.stdout.write(res.markdown)
    sys.stdout.write(f"tables: {res.tables['ablation']['md'].parent}\n")
    if res.mlflow_run_id:  # the store the runs went to: the tracker's own (--tracking-uri, else the workdir's)
        from dnact_rl.tracking import MLflowTracker

        uri = MLflowTracker.from_config(cfg, args.workdir).tracking_uri
        sys.stdout.write(f"MLflow parent run {res.mlflow_run_id} (mlflow ui --backend-store-uri {uri})\n")
    return 1 if res.failures else 0
