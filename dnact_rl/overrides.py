"""Command-line overrides of a config, mapped once: ``--set SECTION.FIELD=VALUE`` and the ablation flags.

Both argument parsers that build a config — the ``dnact`` commands (:mod:`dnact_rl.cli.common`)
and ``python -m flows.full_pipeline`` — add their flags with :func:`add_ablation_flags` /
:func:`add_set_flag` and turn them into dotted overrides with :func:`ablation_overrides` /
:func:`parse_set`, so a flag means the same config change everywhere.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from typing import Any

from dnact_rl.config import ConfigError


@dataclass(frozen=True)
class Ablation:
    """One ablation flag: ``--flag`` sets ``key`` to ``value``."""

    flag: str
    key: str
    value: Any
    help: str

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


#: The paper's ablations as flags (each a config override; the method table of ``dnact compare`` names the same).
ABLATIONS = (
    Ablation("--lfs", "variant.use_pretrained_encoder", False, "learning from scratch: no pretrained 3D encoder, PointNeXt only"),
    Ablation("--no-diffusion", "variant.use_diffusion", False, "ablation without the diffusion objective"),
    Ablation("--actions-from-diffusion", "variant.actions_from_diffusion", True, "act with DDPM samples instead of the policy MLP"),
)


def add_ablation_flags(parser: argparse.ArgumentParser, names: tuple[str, ...] | None = None) -> None:
    """Add the ablation flags (all, or those whose ``--flag`` is in ``names``)."""
    for a in ABLATIONS:
        if names is None or a.flag in names:
            parser.add_argument(a.flag, action="store_true", help=a.help)


def ablation_overrides(flags: argparse.Namespace | dict[str, Any]) -> dict[str, Any]:
    """The dotted overrides of the ablation flags set in ``flags`` (a namespace or ``{dest: bool}``)."""
    values = vars(flags) if isinstance(flags, argparse.Namespace) else dict(flags)
    return {a.key: a.value for a in ABLATIONS if values.get(a.dest)}


def add_set_flag(parser: argparse.ArgumentParser) -> None:
    """``--set SECTION.FIELD=VALUE ...`` (repeatable; values parsed as JSON, else kept as strings)."""
    parser.add_argument("--set", nargs="+", action="extend", default=[], metavar="SECTION.FIELD=VALUE", dest="set",
                        help="config overrides applied last, values as JSON (e.g. --set train.iterations=10 demos.tasks='[\"DNAct-SlideBlock-v0\"]')")


def parse_set(items: list[str]) -> dict[str, Any]:
    """``["train.lr=1e-4", ...]`` → ``{"train.lr": 1e-4}``; a malformed item is a :class:`ConfigError` naming it."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or "." not in key or not key.strip():
            raise ConfigError(f"--set expects SECTION.FIELD=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            out[key.strip()] = text
    return out
