"""``dnact pretrain``: pretrain the 3D encoder by neural rendering (see :mod:`dnact_rl.pretrain`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from dnact_rl.cli.common import add_config_flags, add_progress_flag, emit_json, make_command_config, require_dir, writing


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "pretrain", help="pretrain the 3D voxel encoder by neural feature-field rendering",
        description="Pretrain the 3D UNet voxel encoder on demo keyframes: render RGB and the cached 2D foundation-model "
                    "features of each keyframe's cameras through a neural feature field and minimise "
                    "||C - C^||^2 + lambda_feat ||F - F^||^2. Writes OUT/encoder (the frozen encoder for training), "
                    "OUT/checkpoints/ (resumable state), OUT/metrics.json, OUT/curves.png and OUT/views.png. "
                    "Prints the result as JSON.")
    p.add_argument("--demos", required=True, type=Path, help="demo store folder (dnact collect output)")
    p.add_argument("--features", required=True, type=Path, help="feature cache folder (dnact extract-features output)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    add_config_flags(p)
    p.add_argument("--iterations", type=int, default=None, help="override pretrain.iterations")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                   help="override pretrain.tasks: pretrain on these tasks' demos (default: the training tasks)")
    p.add_argument("--fresh", action="store_true", help="ignore checkpoints in OUT/checkpoints (default: resume)")
    add_progress_flag(p)
    p.set_defaults(func=_run, json=True)


def _run(args: argparse.Namespace) -> int:
    from dnact_rl.pretrain import pretrain_encoder

    cfg = make_command_config(args, {"pretrain.iterations": args.iterations,
                                     "pretrain.tasks": tuple(args.tasks) if args.tasks is not None else None})
    require_dir(args.demos, "--demos")
    require_dir(args.features, "--features")
    with writing(args.out):
        result = pretrain_encoder(cfg, args.demos, args.features, args.out, progress=not args.no_progress, resume=not args.fresh)
    emit_json(args, {"checkpoint": str(result.checkpoint), **result.metrics})
    return 0
