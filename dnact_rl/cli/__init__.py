"""The ``dnact`` command line: one module per command, over :mod:`dnact_rl.cli.common`.

Each module in :data:`COMMANDS` has ``register(subparsers)``, and so does each entry point of the
group :data:`COMMAND_GROUP` (pyproject.toml): commands of packages above the CLI, ``dnact pipeline``
from :mod:`flows.full_pipeline`, which the CLI does not import. :func:`main` parses, runs the
command through :func:`dnact_rl.cli.common.run` (project errors → one line, exit 1; usage
errors → exit 2) and prints the help with exit 2 when no command is given. ``python -m dnact_rl``
and ``python -m dnact_rl.cli`` are the same as ``dnact``.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from importlib.metadata import entry_points

from dnact_rl import __version__
from dnact_rl.cli.common import run

#: The command modules, in the order of the help (task suite, demos, features, pretraining, training,
#: evaluation, diagnosis); the entry points' commands (the pipeline) follow.
COMMANDS = ("config", "tasks", "collect", "import_maniskill", "demos_info", "extract_features", "pretrain", "train",
            "params", "evaluate", "compare", "diagnose")
#: Entry-point group of further commands: ``name = "package.module:register"``, each ``register(subparsers)``.
COMMAND_GROUP = "dnact_rl.commands"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dnact", description="DNAct: diffusion-guided multi-task 3D policy learning")
    parser.add_argument("--version", action="version", version=f"dnact-rl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"dnact_rl.cli.{name}").register(sub)
    for ep in sorted(entry_points(group=COMMAND_GROUP), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if not hasattr(args, "func"):
        parser.print_help(sys.stderr)
        return 2
    return run(args)
