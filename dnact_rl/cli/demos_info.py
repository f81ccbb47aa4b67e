"""``dnact demos-info``: summarise a demo store and verify every file's checksums."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnact_rl.cli.common import add_json_flag, emit_json


def register(subparsers: argparse._SubParsersAction) -> None:
    r = subparsers.add_parser("demos-info", help="summarise a demo store and verify every file's checksums")
    r.add_argument("store", type=Path, help="demo store folder")
    add_json_flag(r, "the summary")
    r.set_defaults(func=_info)


def _info(args: argparse.Namespace) -> int:
    from storage.demo_store import DemoStore

    store = DemoStore(args.store)
    summary = store.summary()
    bad = store.verify()
    if args.json:
        emit_json(args, {"tasks": summary, "corrupt": bad})
    else:
        for env_id, row in summary.items():
            sys.stdout.write(f"{env_id}: {row['episodes']} episodes, {row['keyframes']} keyframe samples, {row['failed']} failed attempts\n")
        for eid, err in bad.items():
            sys.stdout.write(f"CORRUPT {eid}: {err}\n")
    return 1 if bad else 0
