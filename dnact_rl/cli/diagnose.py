"""``dnact diagnose``: judge a policy checkpoint offline on stored keyframes (fit and held-out), in seconds.

Examples::

    dnact diagnose --checkpoint runs/tiny/train/dnact-KEY/run/checkpoints/step_003000 --demos runs/tiny/collect/tiny-KEY
    dnact diagnose --checkpoint CKPT --demos TRAIN_STORE --heldout HELDOUT_STORE --out runs/diag --json
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnact_rl.cli.common import add_json_flag, emit_json

#: sub-folders of a pipeline collect stage: the training store and the held-out store (``demos.holdout_*``)
_STAGE_SPLITS = (("fit", "store"), ("heldout", "holdout"))


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "diagnose", help="offline diagnostic of a policy checkpoint on stored keyframes (no rollouts)",
        description="Predict every stored keyframe action with the policy and report, per task and keyframe index: "
                    "translation error (cm), selection (within 3 cm of the instructed target and nearer to it than to "
                    "the targets of the task's other variations in the same scene), rotation-bin accuracy (exact / ±1 "
                    "bin, and yaw alone), gripper-open and collision accuracy, and the instruction swap (another "
                    "variation's instruction: does the prediction move to its target?). Writes OUT/diagnosis.csv and "
                    "OUT/diagnosis.png.")
    p.add_argument("--checkpoint", required=True, type=Path, help="policy checkpoint folder (…/checkpoints/step_XXXXXX)")
    p.add_argument("--demos", required=True, type=Path,
                   help="demo store of the training keyframes (split 'fit'; a store folder named 'holdout' counts as "
                        "'heldout'), or a pipeline collect stage folder holding store/ and holdout/")
    p.add_argument("--heldout", type=Path, default=None, help="held-out demo store (split 'heldout')")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="env ids (default: the checkpoint's demos.tasks)")
    p.add_argument("--max-episodes", type=int, default=10, help="episodes per task and split (default 10; 0 = all)")
    p.add_argument("--out", type=Path, default=None, help="folder for diagnosis.csv / .png (default: runs/diagnose/<checkpoint name>)")
    p.add_argument("--no-simulate", action="store_true",
                   help="do not recompute missing candidate targets through the simulator (stores collected before they were cached)")
    add_json_flag(p, "the summary rows")
    p.set_defaults(func=_diagnose)


def resolve_splits(demos: Path, heldout: Path | None) -> dict[str, Path]:
    """``{split: store folder}`` from the command line's ``--demos`` / ``--heldout``."""
    if not demos.is_dir():
        raise FileNotFoundError(f"demo store folder {demos} does not exist")
    splits: dict[str, Path] = {}
    if (demos / "store").is_dir() and not (demos / "episodes").is_dir():  # a collect stage folder
        splits = {name: demos / sub for name, sub in _STAGE_SPLITS if (demos / sub).is_dir()}
    else:
        splits["heldout" if demos.name == "holdout" else "fit"] = demos
    if heldout is not None:
        if not heldout.is_dir():
            raise FileNotFoundError(f"held-out demo store folder {heldout} does not exist")
        splits["heldout"] = heldout
    return splits


def _diagnose(args: argparse.Namespace) -> int:
    from dnact_rl.diagnose import DiagnoseError, diagnose_checkpoint, format_table

    out = args.out if args.out is not None else Path("runs/diagnose") / args.checkpoint.name
    if args.max_episodes < 0:
        raise DiagnoseError(f"--max-episodes must be >= 0 (0 = all), got {args.max_episodes}")
    splits = resolve_splits(args.demos, args.heldout)
    res = diagnose_checkpoint(args.checkpoint, splits, tasks=args.tasks, max_episodes=args.max_episodes or None,
                              out_dir=out, simulate=not args.no_simulate)
    if args.json:
        emit_json(args, {"rows": res.rows, "files": {k: str(v) for k, v in res.files.items()},
                         "samples": res.samples, "simulated_candidates": res.simulated})
        return 0
    sys.stdout.write(format_table(res.rows) + "\n")
    sizes = ", ".join(f"{k}: {v} keyframe samples" for k, v in res.samples.items())
    sys.stdout.write(f"{sizes}; candidates recomputed through the simulator for {len(res.simulated)} episode(s)\n")
    sys.stdout.write(f"written: {', '.join(str(p) for p in res.files.values())}\n")
    return 0
