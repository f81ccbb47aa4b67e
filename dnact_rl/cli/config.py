"""``dnact config show``: print a configuration (a preset, ``--config`` JSON and ``--set`` overrides) as JSON."""
from __future__ import annotations

import argparse
import sys

from dnact_rl.cli.common import add_config_flags, make_command_config


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("config", help="show configuration presets")
    sub = p.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = sub.add_parser("show", help="print a preset (with overrides) as JSON")
    add_config_flags(show)
    show.set_defaults(func=_show)


def _show(args: argparse.Namespace) -> int:
    sys.stdout.write(make_command_config(args).to_json() + "\n")
    return 0
