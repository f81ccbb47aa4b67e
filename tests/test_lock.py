"""requirements.lock (what scripts/setup.sh installs) pins every dependency pyproject declares, within its bounds;
requirements-dask.lock pins the dask extra on top."""
from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]


def _lock(name: str = "requirements.lock") -> dict[str, Version]:
    pins: dict[str, Version] = {}
    for raw in (ROOT / name).read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        assert "==" in line and not line.startswith(("-e", "git+", "file:")), f"not an exact pin: {raw!r}"
        name, version = line.split("==", 1)
        key = canonicalize_name(name.split("[", 1)[0])
        assert key not in pins, f"{name} pinned twice"
        pins[key] = Version(version.split(";", 1)[0].strip())
    return pins


def _declared(*extras: str) -> list[Requirement]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(project["dependencies"])
    for e in extras:
        reqs += project["optional-dependencies"][e]
    return [Requirement(r) for r in reqs]


def test_the_lock_satisfies_every_declared_dependency():
    pins = _lock()
    for req in _declared("test"):
        key = canonicalize_name(req.name)
        assert key in pins, f"{req.name} is declared in pyproject.toml but not pinned in requirements.lock"
        assert req.specifier.contains(pins[key], prereleases=True), f"lock pins {req.name}=={pins[key]}, outside {req.specifier}"


def test_the_lock_keeps_the_cpu_torch_and_not_the_project_itself():
    pins = _lock()
    assert pins["torch"].public == "2.13.0" and pins["torch"].local in (None, "cpu")  # the CPU wheel
    assert "dnact-rl" not in pins  # the project is installed editable on top, without dependencies


def test_the_dask_lock_pins_the_dask_extra_and_only_what_the_main_lock_does_not():
    """requirements-dask.lock (scripts/test.sh installs it on top of requirements.lock) adds the dask extra."""
    base, dask = _lock(), _lock("requirements-dask.lock")
    assert not set(base) & set(dask), f"pinned in both locks: {sorted(set(base) & set(dask))}"
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    for req in map(Requirement, project["optional-dependencies"]["dask"]):
        key = canonicalize_name(req.name)
        assert key in dask, f"{req.name} is in the dask extra but not pinned in requirements-dask.lock"
        assert req.specifier.contains(dask[key], prereleases=True), f"requirements-dask.lock pins {req.name}=={dask[key]}, outside {req.specifier}"
