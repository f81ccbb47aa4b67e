"""``dnact collect``: run the scripted experts and fill a demo store (resumable)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnact_rl.cli.common import add_config_flags, add_progress_flag, make_command_config, writing


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "collect", help="collect expert demonstrations into a demo store (resumable)",
        description="Run each task's scripted expert through the keyframe simulator, keep the successful episodes, "
                    "extract keyframes and store them (see storage/demo_store.py for the format). Re-running the same "
                    "command resumes: stored episodes and known failed attempts are skipped.")
    p.add_argument("--tasks", nargs="*", default=None, metavar="ENV_ID",
                   help="env ids (default: demos.tasks of the preset, or every task of the suite)")
    p.add_argument("--demos-per-task", type=int, default=None, help="override demos.demos_per_task")
    p.add_argument("--out", required=True, type=Path, help="demo store folder")
    add_config_flags(p)
    p.add_argument("--seed-offset", type=int, default=None, help="override demos.seed_offset")
    p.add_argument("--retry-failed", action="store_true", help="attempt known failed seeds again (default: skip them)")
    p.add_argument("--png", type=int, default=1, metavar="N",
                   help="write a keyframe picture of the first N episodes per task to OUT/png/ (default 1; 0 = none)")
    add_progress_flag(p)
    p.set_defaults(func=_collect)


def _collect(args: argparse.Namespace) -> int:
    from dnact_rl.data.collect import collect_demos
    from dnact_rl.evaluation.report import episode_png
    from storage.demo_store import DemoStore

    cfg = make_command_config(args, {"demos.demos_per_task": args.demos_per_task, "demos.seed_offset": args.seed_offset})
    with writing(args.out):
        report = collect_demos(cfg, args.out, tasks=args.tasks or None, progress=not args.no_progress,
                               retry_failed=args.retry_failed)
        store = DemoStore(args.out)
        short = 0
        for env_id, s in report.tasks.items():
            have = s.collected + s.existing
            short += have < cfg.demos.demos_per_task
            sys.stdout.write(f"{env_id}: {have}/{cfg.demos.demos_per_task} demos ({s.collected} new, {s.existing} existing), "
                             f"{s.failed} failed attempts this run, {s.failed_before} known failures skipped, "
                             f"success rate {s.success_rate:.0%}, {s.demos_per_minute:.1f} demos/min, {s.keyframe_samples} new keyframe samples\n")
            for eid in store.episode_ids(env_id)[: max(args.png, 0)]:
                path = episode_png(store.load_episode(eid), args.out / "png" / f"{eid.replace('/', '__')}.png")
                sys.stdout.write(f"  keyframes picture: {path}\n")
    return 1 if short else 0
