"""What every ``dnact`` command shares: config flags, ``--json``, progress, and the one error handler.

* :func:`add_config_flags` — ``--preset``, ``--config`` (a config JSON instead of the preset) and
  ``--set SECTION.FIELD=VALUE``; :func:`make_command_config` builds the config from them, the
  command's own flags' overrides and the ablation flags (:mod:`dnact_rl.overrides`), ``--set`` last.
* :func:`add_json_flag` / :func:`emit_json` — with ``--json`` stdout holds only the JSON document:
  everything else the command writes (log lines of torchrl, progress bars, C libraries) goes to stderr.
* :func:`writing` — the writer lock a command holds on the folder it writes (:mod:`dnact_rl.locks`): a
  second command on that folder stops at once with one line naming this one.
* :func:`run` — calls the command; a project error (:class:`dnact_rl.errors.DNActError`) or a
  missing / unreadable file becomes one line ``dnact COMMAND: message`` on stderr and exit 1
  (:class:`~dnact_rl.errors.UsageError`: exit 2, like argparse's own usage errors); a full disk, a read-only
  or unwritable folder is one line saying where and what to do (:func:`dnact_rl.errors.disk_error_line`).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, ContextManager

from dnact_rl.config import PRESETS, DNActConfig, make_config
from dnact_rl.errors import DNActError, UsageError, one_line
from dnact_rl.overrides import ablation_overrides, add_ablation_flags, add_set_flag, parse_set

__all__ = ["add_ablation_flags", "add_config_flags", "add_json_flag", "add_progress_flag", "emit_json", "make_command_config",
           "require_dir", "run", "writing"]


def add_config_flags(p: argparse.ArgumentParser, default_preset: str = "tiny", config_json: bool = True) -> None:
    """``--preset`` (default ``default_preset``), ``--config`` (unless ``config_json=False``) and ``--set``."""
    p.add_argument("--preset", default=default_preset, choices=PRESETS, help=f"configuration preset (default: {default_preset})")
    if config_json:
        p.add_argument("--config", type=Path, default=None, help="a config JSON (dnact config show) instead of --preset")
    add_set_flag(p)


def make_command_config(args: argparse.Namespace, overrides: dict[str, Any] | None = None,
                        base: DNActConfig | None = None) -> DNActConfig:
    """``base`` (or ``--config``'s JSON, or ``--preset``) with ``overrides``, the ablation flags, then ``--set``."""
    over = {k: v for k, v in (overrides or {}).items() if v is not None}
    over.update(ablation_overrides(args))
    over.update(parse_set(getattr(args, "set", None) or []))
    if base is None:
        config = getattr(args, "config", None)
        base = DNActConfig.from_json(config) if config is not None else make_config(args.preset)
    return base.replace(**over) if over else base


def add_json_flag(p: argparse.ArgumentParser, what: str = "the result") -> None:
    p.add_argument("--json", action="store_true", help=f"print {what} as JSON (stdout holds only the JSON; logs go to stderr)")


def add_progress_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def emit_json(args: argparse.Namespace, document: Any) -> None:
    """Hand ``document`` to :func:`run`, which prints it on the real stdout once the command is done."""
    args._json_document = document


def require_dir(path: Path, what: str) -> Path:
    """``path`` when it is a folder, else a :class:`UsageError` naming it (exit 2)."""
    if not Path(path).is_dir():
        raise UsageError(f"{what} folder {path} does not exist")
    return Path(path)


def writing(folder: str | Path) -> ContextManager[Path]:
    """Hold ``folder``'s writer lock while the command writes it (:func:`dnact_rl.locks.writer_lock`): another
    process writing that folder, one above it or one below it stops this command at once with a
    :class:`~dnact_rl.locks.FolderBusyError` naming that process."""
    from dnact_rl.locks import writer_lock

    return writer_lock(folder)


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """Send everything written to stdout — Python's and the process's file descriptor 1 — to stderr."""
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # a captured stdout (tests) has no descriptor
        fd = None
    saved = os.dup(fd) if fd is not None else None
    if saved is not None:
        os.dup2(sys.stderr.fileno(), fd)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        sys.stderr.flush()
        if saved is not None:
            os.dup2(saved, fd)
            os.close(saved)


@contextlib.contextmanager
def _torchrl_quiet() -> Iterator[None]:
    """TorchRL logs every replay-buffer storage it initialises at INFO on stderr; a command's stderr is for its progress
    and its one-line errors. TorchRL reads ``RL_LOGGING_LEVEL`` when it is first imported (inside the command), so it
    is set to WARNING for the command unless the environment has it (``RL_LOGGING_LEVEL=INFO`` brings the lines back),
    and restored after; a TorchRL imported already gets the level on its logger."""
    had = "RL_LOGGING_LEVEL" in os.environ
    level = os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    if "torchrl" in sys.modules:
        logging.getLogger("torchrl").setLevel(level)
    try:
        yield
    finally:
        if not had:
            os.environ.pop("RL_LOGGING_LEVEL", None)


def run(args: argparse.Namespace, prog: str = "dnact") -> int:
    """Run ``args.func(args)``; project errors and unreadable files → one line on stderr, exit 1 (usage: 2)."""
    func: Callable[[argparse.Namespace], int | None] = args.func
    name = f"{prog} {args.command}" if getattr(args, "command", None) else prog
    quiet = bool(getattr(args, "json", False))
    try:
        with _stdout_to_stderr() if quiet else contextlib.nullcontext(), _torchrl_quiet():
            rc = int(func(args) or 0)
    except DNActError as e:
        sys.stderr.write(f"{name}: {one_line(e)}\n")
        return e.exit_code
    except OSError as e:  # a missing / unreadable file, a full disk, a read-only folder (one_line says where)
        sys.stderr.write(f"{name}: {one_line(e)}\n")
        return 1
    if hasattr(args, "_json_document"):
        sys.stdout.write(json.dumps(args._json_document, indent=2, default=str) + "\n")
    return rc
