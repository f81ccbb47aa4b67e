"""Packages import downward only: every import (function-local ones too) against the written layer order.

The order, lowest first, is :data:`LAYERS` (and docs/INTERFACES.md, "Layers"). A module's layer is
that of the longest entry naming it or a package above it. A module may import its own layer and
those below; an import of ``a.b.c`` also loads the packages ``a`` and ``a.b``, so their
``__init__`` counts when it imports project modules itself (a lazy ``__init__`` loads nothing).
"""
from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dnact_rl", "envs", "storage", "flows")

#: Lowest first. Names are modules or packages; the longest matching name decides.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("foundations", ("dnact_rl", "dnact_rl.keys", "dnact_rl.config", "dnact_rl.errors", "dnact_rl.geometry",
                     "dnact_rl.runtime", "dnact_rl.locks", "dnact_rl.overrides",
                     # stdlib-only: the extractor list config validates against
                     "dnact_rl.features.registry",
                     # the MetricLogger protocol train/pretrain log through, and its MLflow implementation,
                     # which imports nothing of the project above runtime (mlflow is loaded when used)
                     "dnact_rl.tracking")),
    ("task suite and simulator", ("envs",)),
    ("files", ("storage", "storage.atomic", "storage.checkpoints")),
    # the action discretisation the demo store derives its targets with (pure tensor maths)
    ("action discretisation", ("dnact_rl.data.rotation", "dnact_rl.data.actions")),
    ("demo store", ("storage.demo_store",)),
    ("data, features, modules", ("dnact_rl.data", "dnact_rl.features", "dnact_rl.modules")),
    # built from demos with the data pipeline / the extractors
    ("derived stores", ("storage.feature_cache", "storage.maniskill_import")),
    ("agent, objectives", ("dnact_rl.agent", "dnact_rl.objectives")),
    # results, statistics, tables and every plot: what training writes its curves with
    ("reports", ("dnact_rl.evaluation.stats", "dnact_rl.evaluation.results", "dnact_rl.evaluation.report")),
    # packages: train (dataset, distributed, checkpoints, loop), pretrain (scenes, synthetic, rendering, checkpoints, loop)
    ("train, pretrain", ("dnact_rl.train", "dnact_rl.pretrain")),
    # diagnose is a package too (metrics, data, report, runner); it loads policies with train
    ("evaluation, diagnose", ("dnact_rl.evaluation", "dnact_rl.diagnose")),
    ("pipeline, compare", ("dnact_rl.pipeline", "dnact_rl.compare")),
    ("flows", ("flows",)),
    ("cli", ("dnact_rl.cli", "dnact_rl.__main__")),
]

#: (importer, imported) pairs that break the order knowingly, each with the reason. Empty: keep it so.
ALLOWED: dict[tuple[str, str], str] = {}


def module_files() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = module_files()


def layer_of(module: str) -> int:
    best, best_len = None, -1
    for i, (_, names) in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and len(name) > best_len:
                best, best_len = i, len(name)
    if best is None:
        raise AssertionError(f"module {module} is in no layer of tests/test_layering.py:LAYERS")
    return best


def imports_of(module: str) -> Iterator[tuple[str, int]]:
    """(project module, line) for every import statement of ``module``, at any depth."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [target] + [f"{target}.{a.name}" for a in node.names if f"{target}.{a.name}" in MODULES]
        else:
            continue
        for name in names:
            if name.split(".")[0] in PACKAGES:
                yield name, node.lineno


def loads_project_modules(package: str) -> bool:
    return package in MODULES and MODULES[package].name == "__init__.py" and any(True for _ in imports_of(package))


def edges() -> Iterator[tuple[str, str, int]]:
    for module in MODULES:
        for target, line in imports_of(module):
            parts = target.split(".")
            for i in range(1, len(parts)):  # parent packages whose __init__ imports project modules
                parent = ".".join(parts[:i])
                if not (module == parent or module.startswith(parent + ".")) and loads_project_modules(parent):
                    yield module, parent, line
            yield module, target, line


def test_every_module_has_a_layer():
    for module in MODULES:
        layer_of(module)


def test_imports_go_down_the_layer_order():
    bad = []
    for module, target, line in edges():
        if layer_of(target) > layer_of(module) and (module, target) not in ALLOWED:
            bad.append(f"{MODULES[module].relative_to(ROOT)}:{line} {module} ({LAYERS[layer_of(module)][0]}) imports "
                       f"{target} ({LAYERS[layer_of(target)][0]})")
    assert not bad, "imports against the layer order (tests/test_layering.py:LAYERS):\n" + "\n".join(sorted(set(bad)))


def test_allowed_exceptions_are_still_needed():
    found = {(m, t) for m, t, _ in edges()}
    stale = [pair for pair in ALLOWED if pair not in found or layer_of(pair[1]) <= layer_of(pair[0])]
    assert not stale, f"ALLOWED entries no longer needed: {stale}"


def test_the_checker_sees_function_local_and_relative_imports(tmp_path, monkeypatch):
    """A function-local absolute import and a relative one of a higher layer are both found and both upward."""
    pkg = tmp_path / "dnact_rl"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "keys.py").write_text("def f():\n    from dnact_rl import train\n    from .pipeline import run_stage\n")
    (pkg / "train.py").write_text("")
    (pkg / "pipeline.py").write_text("")
    files = {"dnact_rl": pkg / "__init__.py", "dnact_rl.keys": pkg / "keys.py", "dnact_rl.train": pkg / "train.py",
             "dnact_rl.pipeline": pkg / "pipeline.py"}
    monkeypatch.setitem(globals(), "MODULES", files)
    assert {t for t, _ in imports_of("dnact_rl.keys")} >= {"dnact_rl.train", "dnact_rl.pipeline"}
    assert all(layer_of(t) > layer_of("dnact_rl.keys") for t in ("dnact_rl.train", "dnact_rl.pipeline"))
