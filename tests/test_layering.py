"""Packages import downward only: every import (function-local and string ones too) against the written layer order.

The order, lowest first, is :data:`LAYERS` (and docs/INTERFACES.md, "Layers"). Its entries are *packages*
(:func:`package_of`): the top-level packages ``envs``, ``storage`` and ``flows``, and each module or sub-package
directly under the namespace ``dnact_rl`` (``dnact_rl.data``, ``dnact_rl.keys``), whose own ``__init__`` is the
package ``dnact_rl.__init__``. A package sits on one layer, whole; a module's layer is its package's. A package may
import its own layer and those below, and no two packages import each other, directly or round a longer loop.

An import is an ``import`` statement at any depth, or a string naming a project module that is resolved at run
time: ``importlib.import_module("dnact_rl.x")`` (an f-string's fixed prefix counts) or ``"dnact_rl.x:attr"``.
Importing ``a.b.c`` also loads the packages ``a`` and ``a.b``, so their ``__init__`` counts when it imports project
modules itself (a lazy ``__init__`` loads nothing); a module's own enclosing packages are loaded already.
"""
from __future__ import annotations

import ast
import re
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dnact_rl", "envs", "storage", "flows")
#: The project package whose modules and sub-packages are each a package of :data:`LAYERS`.
NAMESPACE = "dnact_rl"

#: Lowest first; each entry a package (:func:`package_of`), each package in exactly one layer.
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    # the process environment (dnact_rl/__init__), keys, errors, the config and its overrides, the quaternion
    # library and the keyframe action space built on it (normalisation, rotation bins: the demo store derives its
    # targets with them), process/runtime helpers, writer locks, the pictures' matplotlib, and tracking (the
    # MetricLogger protocol train/pretrain log through, and MLflow, which loads whatever checkpoint loader it is given)
    ("foundations", ("dnact_rl.__init__", "dnact_rl.keys", "dnact_rl.errors", "dnact_rl.config", "dnact_rl.overrides",
                     "dnact_rl.geometry", "dnact_rl.actions", "dnact_rl.rotation", "dnact_rl.runtime", "dnact_rl.locks",
                     "dnact_rl.plots", "dnact_rl.tracking", "dnact_rl.mlflow_policy_model")),
    # the task suite and simulator; the language encoder is the caller's (injected)
    ("task suite", ("envs",)),
    # demo store, feature cache (extractors are objects it is handed), checkpoints, atomic files
    ("files", ("storage",)),
    ("data, features, modules", ("dnact_rl.data", "dnact_rl.features", "dnact_rl.modules")),
    ("agent, objectives", ("dnact_rl.agent", "dnact_rl.objectives")),
    ("train, pretrain", ("dnact_rl.train", "dnact_rl.pretrain")),
    # evaluation loads trained policies (train.load_policy); diagnose evaluates them offline
    ("evaluation, diagnose", ("dnact_rl.evaluation", "dnact_rl.diagnose")),
    ("pipeline, compare", ("dnact_rl.pipeline", "dnact_rl.compare")),
    ("cli", ("dnact_rl.cli", "dnact_rl.__main__")),
    # `dnact pipeline` is flows' command, found by the CLI through an entry point (pyproject.toml), not imported
    ("flows", ("flows",)),
]

#: (importer, imported) pairs that break the order knowingly, each with the reason. Empty, and it stays so.
ALLOWED: dict[tuple[str, str], str] = {}

#: Calls whose first argument names a module to import.
IMPORT_CALLS = ("import_module", "__import__", "find_spec")
_MODULE_STRING = re.compile(rf"^(?:{'|'.join(PACKAGES)})(?:\.[A-Za-z_]\w*)*(?::[A-Za-z_][\w.]*)?$")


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


def package_of(module: str) -> str:
    """The package of :data:`LAYERS` that ``module`` belongs to."""
    parts = module.split(".")
    if parts[0] != NAMESPACE:
        return parts[0]
    return f"{NAMESPACE}.__init__" if len(parts) == 1 else f"{NAMESPACE}.{parts[1]}"


def layer_of(module: str) -> int:
    package = package_of(module)
    found = [i for i, (_, names) in enumerate(LAYERS) if package in names]
    if not found:
        raise AssertionError(f"package {package} (of module {module}) is in no layer of tests/test_layering.py:LAYERS")
    return found[0]


def _resolve(name: str) -> str | None:
    """The longest project module a dotted name (``"pkg.mod.attr"``, ``"pkg.mod:attr"``) starts with."""
    parts = name.partition(":")[0].split(".")
    for i in range(len(parts), 0, -1):
        if ".".join(parts[:i]) in MODULES:
            return ".".join(parts[:i])
    return None


def _fixed_prefix(node: ast.JoinedStr, module: str) -> str:
    """The text of an f-string up to its first placeholder, ``{__name__}`` read as the module's name."""
    out = ""
    for part in node.values:
        if isinstance(part, ast.Constant):
            out += str(part.value)
        elif isinstance(part.value, ast.Name) and part.value.id == "__name__":
            out += module
        else:
            break
    return out


def _string_imports(tree: ast.AST, module: str) -> Iterator[tuple[str, int]]:
    """Project modules named by strings: the argument of an import call, or any ``"pkg.mod"`` / ``"pkg.mod:attr"``."""
    args = {id(c.args[0]) for c in ast.walk(tree) if isinstance(c, ast.Call) and c.args
            and (getattr(c.func, "attr", None) or getattr(c.func, "id", None)) in IMPORT_CALLS}
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and _MODULE_STRING.match(node.value):
            if "." in node.value or ":" in node.value or id(node) in args:
                target = _resolve(node.value)
                if target is not None:
                    yield target, node.lineno
        elif isinstance(node, ast.JoinedStr):
            prefix = _fixed_prefix(node, module).rpartition(".")[0]
            if prefix and (id(node) in args or _MODULE_STRING.match(prefix)) and _resolve(prefix) is not None:
                yield _resolve(prefix), node.lineno


def imports_of(module: str) -> Iterator[tuple[str, int]]:
    """(project module, line) for every import statement of ``module`` at any depth, and every string import."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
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
    yield from _string_imports(tree, module)


def _encloses(package: str, module: str) -> bool:
    return module == package or module.startswith(package + ".")


def loads_project_modules(package: str) -> bool:
    return package in MODULES and MODULES[package].name == "__init__.py" and any(True for _ in imports_of(package))


def edges() -> Iterator[tuple[str, str, int]]:
    """(importer, imported module, line); a module's own enclosing packages, loaded before it, are no edge."""
    for module in MODULES:
        for target, line in imports_of(module):
            parts = target.split(".")
            for i in range(1, len(parts)):  # parent packages whose __init__ imports project modules
                parent = ".".join(parts[:i])
                if not _encloses(parent, module) and loads_project_modules(parent):
                    yield module, parent, line
            if target == module or not _encloses(target, module):
                yield module, target, line


def package_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected sets of more than one package of ``graph`` (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10_000))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return out


def test_layers_name_whole_packages_each_once():
    """No entry is a module inside another entry (``storage.atomic`` beside ``storage``) or a part of a package: each
    is a package of its own, on one layer."""
    names = [n for _, layer in LAYERS for n in layer]
    assert len(names) == len(set(names)), f"packages in more than one layer: {sorted({n for n in names if names.count(n) > 1})}"
    inside = [(a, b) for a in names for b in names if a != b and _encloses(a, b)]
    assert not inside, f"LAYERS entries inside other entries: {inside}"
    not_packages = [n for n in names if package_of(n) != n]
    assert not not_packages, f"LAYERS entries that are parts of a package, not packages: {not_packages}"


def test_every_module_has_a_layer_and_every_layer_entry_a_module():
    for module in MODULES:
        layer_of(module)
    packages = {package_of(m) for m in MODULES}
    stale = [n for _, layer in LAYERS for n in layer if n not in packages]
    assert not stale, f"LAYERS names packages that do not exist: {stale}"


def test_imports_go_down_the_layer_order():
    bad = []
    for module, target, line in edges():
        if layer_of(target) > layer_of(module) and (module, target) not in ALLOWED:
            bad.append(f"{MODULES[module].relative_to(ROOT)}:{line} {module} ({LAYERS[layer_of(module)][0]}) imports "
                       f"{target} ({LAYERS[layer_of(target)][0]})")
    assert not bad, "imports against the layer order (tests/test_layering.py:LAYERS):\n" + "\n".join(sorted(set(bad)))


def test_no_two_packages_import_each_other():
    """Packages of one layer may import each other's modules, but never round a loop."""
    graph: dict[str, set[str]] = {}
    where: dict[tuple[str, str], str] = {}
    for module, target, line in edges():
        a, b = package_of(module), package_of(target)
        if a != b:
            graph.setdefault(a, set()).add(b)
            where.setdefault((a, b), f"{MODULES[module].relative_to(ROOT)}:{line} imports {target}")
    cycles = package_cycles(graph)
    detail = [f"{c}: " + "; ".join(where[(a, b)] for a in c for b in c if (a, b) in where) for c in cycles]
    assert not cycles, "packages that import each other:\n" + "\n".join(detail)


def test_there_are_no_exceptions():
    assert ALLOWED == {}, f"the layer order has exceptions: {ALLOWED}"


def test_the_cli_finds_commands_of_higher_packages_through_installed_entry_points():
    """The one dependency no import shows: ``dnact`` loads commands of packages above it from the entry points of
    :data:`dnact_rl.cli.COMMAND_GROUP`, as pyproject.toml declares them (a stale install lacks them)."""
    from importlib.metadata import entry_points

    import pytest

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    from dnact_rl.cli import COMMAND_GROUP

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"][COMMAND_GROUP]
    installed = {ep.name: ep.value for ep in entry_points(group=COMMAND_GROUP)}
    assert installed == declared, (f"installed {COMMAND_GROUP} entry points {installed} are not pyproject.toml's {declared}; "
                                   "reinstall the project (bash scripts/setup.sh, or pip install -e .)")
    for name, value in declared.items():
        target = _resolve(value)
        assert target is not None and layer_of(target) > layer_of("dnact_rl.cli"), (name, value)


def test_the_checker_sees_function_local_relative_and_string_imports(tmp_path, monkeypatch):
    """A function-local absolute import, a relative one, ``import_module`` of a name or an f-string and a
    ``"module:function"`` string of a higher layer are all found, and all upward."""
    pkg = tmp_path / "dnact_rl"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "keys.py").write_text(
        "import importlib\n"
        "def f(name):\n"
        "    from dnact_rl import train\n"
        "    from .pipeline import run_stage\n"
        "    importlib.import_module('dnact_rl.compare')\n"
        "    importlib.import_module(f'dnact_rl.cli.{name}')\n"
        "    return 'dnact_rl.evaluation:run'\n")
    for name in ("train", "pipeline", "compare", "evaluation"):
        (pkg / f"{name}.py").write_text("")
    (pkg / "cli").mkdir()
    (pkg / "cli" / "__init__.py").write_text("")
    files = {"dnact_rl": pkg / "__init__.py", "dnact_rl.keys": pkg / "keys.py", "dnact_rl.cli": pkg / "cli" / "__init__.py",
             **{f"dnact_rl.{n}": pkg / f"{n}.py" for n in ("train", "pipeline", "compare", "evaluation")}}
    monkeypatch.setitem(globals(), "MODULES", files)
    found = {t for t, _ in imports_of("dnact_rl.keys")}
    higher = {"dnact_rl.train", "dnact_rl.pipeline", "dnact_rl.compare", "dnact_rl.cli", "dnact_rl.evaluation"}
    assert found >= higher, higher - found
    assert all(layer_of(t) > layer_of("dnact_rl.keys") for t in higher)


def test_the_checker_finds_a_loop_inside_one_layer():
    assert package_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
