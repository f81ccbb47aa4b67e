"""``dnact params``: parameter count of each policy module and the total."""
from __future__ import annotations

import argparse
import sys

from dnact_rl.cli.common import add_ablation_flags, add_config_flags, add_json_flag, emit_json, make_command_config

_NAMES = {"encoder_3d": "3D encoder (frozen)", "pointnext": "PointNeXt", "fusion": "fusion decoder",
          "noise_predictor": "noise predictor", "policy_mlp": "policy MLP", "total": "total", "trainable": "trainable"}


def register(subparsers: argparse._SubParsersAction) -> None:
    q = subparsers.add_parser("params", help="parameter count of each policy module and the total",
                              description="Build the policy of a preset and count the parameters of the 3D encoder, "
                                          "PointNeXt, fusion decoder, noise predictor and policy MLP (paper: 11.1M total).")
    add_config_flags(q, default_preset="paper")
    add_ablation_flags(q, ("--lfs", "--no-diffusion"))
    add_json_flag(q, "the counts")
    q.set_defaults(func=_params)


def format_counts(counts: dict[str, int]) -> str:
    """A two-column table of :func:`dnact_rl.train.parameter_counts`."""
    lines = []
    for k, v in counts.items():
        if k == "total":
            lines.append("-" * 34)
        lines.append(f"{_NAMES.get(k, k):<22}{v:>12,}")
    return "\n".join(lines)


def _params(args: argparse.Namespace) -> int:
    from dnact_rl.train import parameter_counts

    cfg = make_command_config(args)
    counts = parameter_counts(cfg)
    if args.json:
        emit_json(args, counts)
    else:
        sys.stdout.write(f"preset {cfg.preset} ({counts['total'] / 1e6:.2f}M parameters)\n{format_counts(counts)}\n")
    return 0
