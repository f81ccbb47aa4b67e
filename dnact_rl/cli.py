"""The ``dnact`` command line.

Each package contributes its subcommands through a ``register(subparsers)`` function in
its own ``cli`` module (listed in :data:`REGISTRARS`), so this file stays wiring only.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from dnact_rl import __version__
from dnact_rl.config import PRESETS, ConfigError, make_config

#: Modules providing ``register(subparsers)``: task suite, demos, features/pretraining,
#: training, evaluation, pipeline.
REGISTRARS = (
    "envs.cli",
    "dnact_rl.data.cli",
    "dnact_rl.features.cli",
    "dnact_rl.pretrain_cli",
    "dnact_rl.train_cli",
    "dnact_rl.evaluate_cli",
    "dnact_rl.diagnose_cli",
    "flows.cli",
)


def _config_show(args: argparse.Namespace) -> int:
    cfg = make_config(args.preset)
    sys.stdout.write(cfg.to_json() + "\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dnact", description="DNAct: diffusion-guided multi-task 3D policy learning")
    parser.add_argument("--version", action="version", version=f"dnact-rl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    cfg = sub.add_parser("config", help="show configuration presets")
    cfg_sub = cfg.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = cfg_sub.add_parser("show", help="print a preset as JSON")
    show.add_argument("--preset", default="tiny", choices=PRESETS)
    show.set_defaults(func=_config_show)

    for name in REGISTRARS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:
            if e.name is not None and (name == e.name or name.startswith(e.name + ".")):
                # that package has no CLI (yet); its subcommands are absent
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        sys.stderr.write(f"dnact: configuration error: {e}\n")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
