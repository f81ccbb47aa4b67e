"""``dnact collect``, ``dnact import-maniskill`` and ``dnact demos-info``: fill and inspect a demo store."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dnact_rl.config import PRESETS, make_config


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
    p.add_argument("--preset", default="tiny", choices=PRESETS, help="configuration preset (default: tiny)")
    p.add_argument("--seed-offset", type=int, default=None, help="override demos.seed_offset")
    p.add_argument("--retry-failed", action="store_true", help="attempt known failed seeds again (default: skip them)")
    p.add_argument("--png", type=int, default=1, metavar="N",
                   help="write a keyframe picture of the first N episodes per task to OUT/png/ (default 1; 0 = none)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_collect)

    q = subparsers.add_parser(
        "import-maniskill", help="import a ManiSkill trajectory file (.h5 + .json) into a demo store",
        description="Replay the recorded env states of a ManiSkill trajectory file with this suite's cameras, extract "
                    "keyframes and store the successful episodes (see storage/maniskill_import.py).")
    q.add_argument("traj", type=Path, help="ManiSkill trajectory .h5 (its .json must lie beside it)")
    q.add_argument("--out", required=True, type=Path, help="demo store folder")
    q.add_argument("--preset", default="tiny", choices=PRESETS, help="configuration preset (cameras, image size; default: tiny)")
    q.add_argument("--episodes", nargs="*", type=int, default=None, help="episode ids to import (default: all)")
    q.add_argument("--task-id", type=int, default=None, help="TASK_ID to store (default: suite index, -1 outside the suite)")
    q.add_argument("--instruction", default=None, help="language instruction (default: the env id's words)")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    q.set_defaults(func=_import)

    r = subparsers.add_parser("demos-info", help="summarise a demo store and verify every file's checksums")
    r.add_argument("store", type=Path, help="demo store folder")
    r.add_argument("--json", action="store_true", help="print JSON")
    r.set_defaults(func=_info)


def _collect(args: argparse.Namespace) -> int:
    from dnact_rl.data.collect import collect_demos
    from dnact_rl.evaluation.report import episode_png
    from storage.demo_store import DemoStore

    overrides = {}
    if args.demos_per_task is not None:
        overrides["demos.demos_per_task"] = args.demos_per_task
    if args.seed_offset is not None:
        overrides["demos.seed_offset"] = args.seed_offset
    cfg = make_config(args.preset, **overrides)
    try:
        report = collect_demos(cfg, args.out, tasks=args.tasks or None, progress=not args.no_progress,
                               retry_failed=args.retry_failed)
    except KeyError as e:
        sys.stderr.write(f"dnact collect: {e.args[0] if e.args else e}\n")
        return 2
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


def _import(args: argparse.Namespace) -> int:
    from storage.maniskill_import import ManiSkillImportError, import_maniskill_trajectories

    cfg = make_config(args.preset)
    try:
        report = import_maniskill_trajectories(args.traj, args.out, cfg, episodes=args.episodes, task_id=args.task_id,
                                               instruction=args.instruction, progress=not args.no_progress)
    except ManiSkillImportError as e:
        sys.stderr.write(f"dnact import-maniskill: {e}\n")
        return 1
    sys.stdout.write(f"imported {len(report.imported)} episodes into {args.out} ({len(report.existing)} already there, "
                     f"{len(report.skipped_unsuccessful)} unsuccessful skipped) in {report.seconds:.1f}s\n")
    return 0


def _info(args: argparse.Namespace) -> int:
    from storage.demo_store import DemoStore, DemoStoreError

    try:
        store = DemoStore(args.store)
    except DemoStoreError as e:
        sys.stderr.write(f"dnact demos-info: {e}\n")
        return 1
    summary = store.summary()
    bad = store.verify()
    if args.json:
        sys.stdout.write(json.dumps({"tasks": summary, "corrupt": bad}, indent=1) + "\n")
    else:
        for env_id, row in summary.items():
            sys.stdout.write(f"{env_id}: {row['episodes']} episodes, {row['keyframes']} keyframe samples, {row['failed']} failed attempts\n")
        for eid, err in bad.items():
            sys.stdout.write(f"CORRUPT {eid}: {err}\n")
    return 1 if bad else 0
