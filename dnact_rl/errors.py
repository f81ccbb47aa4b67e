"""The one base class of every dnact-rl error, and how the command line prints one.

Every error the project raises on purpose derives from :class:`DNActError` and says what
was expected and what came, naming the file or the value (``ConfigError: train.batch_size
must be > 0, got -1``; ``DemoStoreError: episode file runs/x/episodes/a.safetensors is
truncated``). The ``dnact`` command line turns any of them into one line on stderr and exit
status 1 (:func:`one_line`); usage mistakes (a flag's value, a missing input folder) are
:class:`UsageError` and exit 2, like argparse's own.

The concrete classes live beside the code that raises them (``config.ConfigError``,
``storage.demo_store.DemoStoreError``, ...) and keep a builtin second base (``ValueError``,
``RuntimeError``, ``KeyError``) so that existing ``except`` clauses keep catching them.
"""
from __future__ import annotations


class DNActError(Exception):
    """Base of every project error; ``exit_code`` is the command line's exit status for it."""

    exit_code = 1


class UsageError(DNActError):
    """The command was called wrongly (a flag's value, an input folder that does not exist)."""

    exit_code = 2


class UnknownTaskError(DNActError, KeyError):
    """A task id that is neither in the suite nor a generalization variant; the message lists the ids."""

    def __str__(self) -> str:  # KeyError's str() is the repr of its argument
        return str(self.args[0]) if self.args else ""


def one_line(error: BaseException) -> str:
    """The error's message on one line (lines joined by ``"; "``), or its class name when it has none."""
    text = "; ".join(line.strip() for line in str(error).splitlines() if line.strip())
    return text or type(error).__name__
