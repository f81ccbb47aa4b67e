"""``dnact diagnose``: judge a policy checkpoint offline on stored keyframes (fit and held-out), in seconds.

Examples::

    dnact diagnose --checkpoint runs/tiny/train/dnact-KEY/run/checkpoints/step_003000 --demos runs/tiny/collect/tiny-KEY
    dnact diagnose --checkpoint CKPT --demos TRAIN_STORE --heldout HELDOUT_STORE --out runs/diag --json
    dnact diagnose --checkpoint CKPT --rollouts 10      # + 10 validation episodes per task, the expert shadowing the policy
    dnact diagnose --checkpoint CKPT --rollouts 10 --split train --demos runs/tiny/collect/tiny-KEY  # its training scenes
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dnact_rl.cli.common import add_json_flag, emit_json
from dnact_rl.cli.evaluate import _seeds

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
    p.add_argument("--demos", type=Path, default=None,
                   help="demo store of the training keyframes (split 'fit'; a store folder named 'holdout' counts as "
                        "'heldout'), or a pipeline collect stage folder holding store/ and holdout/ (required unless "
                        "--rollouts is given)")
    p.add_argument("--heldout", type=Path, default=None, help="held-out demo store (split 'heldout')")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="env ids (default: the checkpoint's demos.tasks)")
    p.add_argument("--max-episodes", type=int, default=10, help="episodes per task and split (default 10; 0 = all)")
    p.add_argument("--out", type=Path, default=None, help="folder for diagnosis.csv / .png (default: runs/diagnose/<checkpoint name>)")
    p.add_argument("--no-simulate", action="store_true",
                   help="do not recompute missing candidate targets through the simulator (stores collected before they were cached)")
    p.add_argument("--rollouts", type=int, default=0, metavar="EPISODES",
                   help="also play EPISODES episodes per task (the evaluation protocol's, --split) with the task's "
                        "scripted expert shadowing the policy from the same states: where each episode first leaves "
                        "the expert's keyframes (OUT/rollouts.{md,csv,png}; docs/diagnose.md)")
    p.add_argument("--split", choices=("validation", "test", "train"), default="validation",  # train: rollouts.TRAIN_SCENES
                   help="episodes of --rollouts (default validation: decisions are made there; train: the scenes of "
                        "the first EPISODES training demos of each task in --demos — does the closed loop reproduce "
                        "what the policy was trained on?)")
    p.add_argument("--seeds", type=_seeds, default=None, help="--rollouts: evaluation seeds, e.g. 0,1 (default: the checkpoint's eval.seeds)")
    p.add_argument("--trans-tol", type=float, default=3.0, help="--rollouts: cm beyond which a keyframe is off (default 3)")
    p.add_argument("--rot-tol", type=float, default=10.0, help="--rollouts: degrees beyond which a keyframe is off (default 10)")
    p.add_argument("--no-progress", action="store_true")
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
    from dnact_rl.diagnose.rollouts import TRAIN_SCENES, format_shadow

    out = args.out if args.out is not None else Path("runs/diagnose") / args.checkpoint.name
    if args.max_episodes < 0:
        raise DiagnoseError(f"--max-episodes must be >= 0 (0 = all), got {args.max_episodes}")
    if args.rollouts < 0 or args.rollouts > 1000:
        raise DiagnoseError(f"--rollouts must be in [0, 1000] episodes per task, got {args.rollouts}")
    if args.trans_tol <= 0 or args.rot_tol <= 0:
        raise DiagnoseError(f"--trans-tol and --rot-tol must be > 0, got {args.trans_tol} and {args.rot_tol}")
    if args.demos is None and not args.rollouts:
        raise DiagnoseError("give --demos (stored keyframes), --rollouts EPISODES, or both")
    splits = resolve_splits(args.demos, args.heldout) if args.demos is not None else {}
    if args.split == TRAIN_SCENES and "fit" not in splits:
        raise DiagnoseError("--split train replays the training demos' scenes: give their store (or collect stage) as --demos")
    if not args.checkpoint.is_dir():
        raise DiagnoseError(f"checkpoint folder {args.checkpoint} does not exist")
    doc: dict = {}
    text: list[str] = []
    if args.demos is not None:
        res = diagnose_checkpoint(args.checkpoint, splits, tasks=args.tasks, max_episodes=args.max_episodes or None,
                                  out_dir=out, simulate=not args.no_simulate)
        doc |= {"rows": res.rows, "files": {k: str(v) for k, v in res.files.items()},
                "samples": res.samples, "simulated_candidates": res.simulated}
        sizes = ", ".join(f"{k}: {v} keyframe samples" for k, v in res.samples.items())
        text += [format_table(res.rows),
                 f"{sizes}; candidates recomputed through the simulator for {len(res.simulated)} episode(s)",
                 f"written: {', '.join(str(p) for p in res.files.values())}"]
    if args.rollouts:
        rows, files = _shadowed(args, out, splits.get("fit") if args.split == TRAIN_SCENES else None)
        doc["rollouts"] = {"rows": rows, "files": {k: str(v) for k, v in files.items()}}
        text += [format_shadow(rows), f"written: {', '.join(str(p) for p in files.values())}"]
    if args.json:
        emit_json(args, doc)
        return 0
    sys.stdout.write("\n".join(text) + "\n")
    return 0


def _shadowed(args: argparse.Namespace, out: Path, demos: Path | None) -> tuple[list[dict], dict[str, Path]]:
    """``--rollouts``: the checkpoint's policy played with the expert shadowing it; the summary rows and files.
    ``demos``: the training store whose scenes ``--split train`` replays."""
    import torch

    from dnact_rl.diagnose.rollouts import (TRAIN_SCENES, format_shadow, plot_shadow, shadow_rollouts, summarise_shadow,
                                            write_shadow_csv)
    from dnact_rl.evaluation.protocol import default_tasks
    from dnact_rl.train import load_policy
    from storage.atomic import atomic_write_text

    # one intra-op thread, as the evaluation's worker processes play (dnact_rl.runtime): the same arithmetic; the
    # outcomes are still another sample of the same scenes, not a replay (docs/diagnose.md)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        actor, cfg = load_policy(args.checkpoint)
        tasks = list(args.tasks) if args.tasks else default_tasks(cfg)
        episodes = shadow_rollouts(actor, cfg, tasks, args.split, episodes=args.rollouts, seeds=args.seeds,
                                   progress=not args.no_progress, demos=demos)
    finally:
        torch.set_num_threads(threads)
    rows = summarise_shadow(episodes, args.trans_tol, args.rot_tol)
    what = "training-demo scenes" if args.split == TRAIN_SCENES else f"{args.split} episodes"
    title = (f"{args.checkpoint.name}: {args.rollouts} {what} per task, the expert shadowing "
             f"(off: > {args.trans_tol:g} cm, > {args.rot_tol:g}°, or another gripper / collision flag)")
    files = {"csv": write_shadow_csv(episodes, out / "rollouts.csv"), "png": plot_shadow(rows, out / "rollouts.png", title)}
    atomic_write_text(out / "rollouts.md", f"{title}\n\n{format_shadow(rows)}\n")
    files["md"] = out / "rollouts.md"
    return rows, files
