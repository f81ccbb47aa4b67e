"""``dnact pretrain``: pretrain the 3D encoder by neural rendering (see :mod:`dnact_rl.pretrain`)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from dnact_rl.config import PRESETS, DNActConfig, make_config


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "pretrain", help="pretrain the 3D voxel encoder by neural feature-field rendering",
        description="Pretrain the 3D UNet voxel encoder on demo keyframes: render RGB and the cached 2D foundation-model "
                    "features of each keyframe's cameras through a neural feature field and minimise "
                    "||C - C^||^2 + lambda_feat ||F - F^||^2. Writes OUT/encoder (the frozen encoder for training), "
                    "OUT/checkpoints/ (resumable state), OUT/metrics.json, OUT/curves.png and OUT/views.png.")
    p.add_argument("--demos", required=True, type=Path, help="demo store folder (dnact collect-demos output)")
    p.add_argument("--features", required=True, type=Path, help="feature cache folder (dnact extract-features output)")
    p.add_argument("--out", required=True, type=Path, help="output folder")
    p.add_argument("--preset", default="tiny", choices=PRESETS, help="configuration preset (default: tiny)")
    p.add_argument("--config", type=Path, default=None, help="a config JSON (dnact config show) instead of --preset")
    p.add_argument("--iterations", type=int, default=None, help="override pretrain.iterations")
    p.add_argument("--tasks", nargs="+", default=None, metavar="TASK",
                   help="override pretrain.tasks: pretrain on these tasks' demos (default: the training tasks)")
    p.add_argument("--fresh", action="store_true", help="ignore checkpoints in OUT/checkpoints (default: resume)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _config(args: argparse.Namespace) -> DNActConfig:
    overrides = {}
    if args.iterations is not None:
        overrides["pretrain.iterations"] = args.iterations
    if args.tasks is not None:
        overrides["pretrain.tasks"] = tuple(args.tasks)
    if args.config is not None:
        cfg = DNActConfig.from_json(args.config)
        return cfg.replace(**overrides) if overrides else cfg
    return make_config(args.preset, **overrides)


def _run(args: argparse.Namespace) -> int:
    from dnact_rl.pretrain import pretrain_encoder

    cfg = _config(args)
    for flag, folder in (("--demos", args.demos), ("--features", args.features)):
        if not folder.is_dir():
            sys.stderr.write(f"dnact pretrain: {flag} folder {folder} does not exist\n")
            return 2
    result = pretrain_encoder(cfg, args.demos, args.features, args.out, progress=not args.no_progress, resume=not args.fresh)
    sys.stdout.write(json.dumps({"checkpoint": str(result.checkpoint), **result.metrics}, indent=2, default=str) + "\n")
    return 0
