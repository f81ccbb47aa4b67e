"""``dnact tasks``: list the task suite (id, variation type, count, template, expected keyframes)."""
from __future__ import annotations

import argparse
import sys

from dnact_rl.cli.common import add_json_flag, emit_json


def task_rows(include_generalization: bool = True) -> list[dict]:
    """One dict per task: id, name, variation type/count, template, expected keyframes, generalization_of."""
    from envs.tasks import GENERALIZATION, TASKS

    rows = []
    groups = [(TASKS, False)] + ([(GENERALIZATION, True)] if include_generalization else [])
    for table, general in groups:
        for env_id, cls in table.items():
            spec = cls.SPEC
            rows.append({
                "id": env_id,
                "name": spec.name,
                "variation_type": spec.variation_type,
                "num_variations": spec.num_variations,
                "template": spec.language_template,
                "expected_keyframes": spec.expected_keyframes,
                "generalization_of": spec.generalization_of,
                "generalization": general,
            })
    return rows


def format_table(rows: list[dict]) -> str:
    """Fixed-width text table of :func:`task_rows` (generalization variants marked with ``*``)."""
    header = ("id", "variation", "#var", "keyframes", "template")
    body = [(r["id"] + (" *" if r["generalization"] else ""), r["variation_type"], str(r["num_variations"]),
             str(r["expected_keyframes"]), f'"{r["template"]}"') for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(header)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.ljust(w) for c, w in zip(b, widths)).rstrip() for b in body]
    n_train = sum(not r["generalization"] for r in rows)
    n_gen = len(rows) - n_train
    lines.append(f"{n_train} training task(s)" + (f", {n_gen} generalization variant(s) (*)" if n_gen else ""))
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("tasks", help="list the task suite (variation type, count, language template)")
    add_json_flag(p, "the rows")
    p.add_argument("--train-only", action="store_true", help="leave out the generalization variants")
    p.set_defaults(func=_tasks)


def _tasks(args: argparse.Namespace) -> int:
    rows = task_rows(include_generalization=not args.train_only)
    if args.json:
        emit_json(args, rows)
    else:
        sys.stdout.write(format_table(rows) + "\n")
    return 0
