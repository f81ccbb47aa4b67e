"""``dnact import-maniskill``: import a ManiSkill trajectory file (.h5 + .json) into a demo store."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnact_rl.cli.common import add_config_flags, add_progress_flag, make_command_config, writing


def register(subparsers: argparse._SubParsersAction) -> None:
    q = subparsers.add_parser(
        "import-maniskill", help="import a ManiSkill trajectory file (.h5 + .json) into a demo store",
        description="Replay the recorded env states of a ManiSkill trajectory file with this suite's cameras, extract "
                    "keyframes and store the successful episodes (see dnact_rl/data/maniskill_import.py).")
    q.add_argument("traj", type=Path, help="ManiSkill trajectory .h5 (its .json must lie beside it)")
    q.add_argument("--out", required=True, type=Path, help="demo store folder")
    add_config_flags(q)
    q.add_argument("--episodes", nargs="*", type=int, default=None, help="episode ids to import (default: all)")
    q.add_argument("--task-id", type=int, default=None, help="TASK_ID to store (default: suite index, -1 outside the suite)")
    q.add_argument("--instruction", default=None, help="language instruction (default: the env id's words)")
    add_progress_flag(q)
    q.set_defaults(func=_import)


def _import(args: argparse.Namespace) -> int:
    from dnact_rl.data.maniskill_import import import_maniskill_trajectories

    cfg = make_command_config(args)
    with writing(args.out):
        report = import_maniskill_trajectories(args.traj, args.out, cfg, episodes=args.episodes, task_id=args.task_id,
                                               instruction=args.instruction, progress=not args.no_progress)
    sys.stdout.write(f"imported {len(report.imported)} episodes into {args.out} ({len(report.existing)} already there, "
                     f"{len(report.skipped_unsuccessful)} unsuccessful skipped) in {report.seconds:.1f}s\n")
    return 0
