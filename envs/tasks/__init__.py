"""The task suite: every module of this package defines (and registers) task envs.

Importing this package imports each of its modules (sorted by name), which registers their
envs with ManiSkill, and collects the ``DNActTaskEnv`` subclasses they define:

* ``TASKS`` — env id -> class, the training suite (``SPEC.generalization_of is None``);
* ``GENERALIZATION`` — env id -> class, variants that generalise a training task.

Both are sorted by env id. Adding a task is adding a module here.
"""
from __future__ import annotations

import importlib
import inspect
import pkgutil

from dnact_rl.errors import UnknownTaskError
from envs.base import DNActTaskEnv


def _discover() -> tuple[dict[str, type[DNActTaskEnv]], dict[str, type[DNActTaskEnv]]]:
    found: dict[str, type[DNActTaskEnv]] = {}
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if not issubclass(cls, DNActTaskEnv) or cls.__module__ != module.__name__ or "SPEC" not in vars(cls):
                continue
            env_id = cls.SPEC.env_id
            if env_id in found and found[env_id] is not cls:
                raise RuntimeError(f"env id {env_id} is defined twice: {found[env_id].__module__} and {cls.__module__}")
            found[env_id] = cls
    tasks = {k: found[k] for k in sorted(found) if found[k].SPEC.generalization_of is None}
    general = {k: found[k] for k in sorted(found) if found[k].SPEC.generalization_of is not None}
    for env_id, cls in general.items():
        if cls.SPEC.generalization_of not in tasks:
            raise RuntimeError(f"{env_id} generalises {cls.SPEC.generalization_of}, which is not a task; tasks: {sorted(tasks)}")
    return tasks, general


TASKS, GENERALIZATION = _discover()


def get_task_class(env_id: str) -> type[DNActTaskEnv]:
    """The class of a task or generalization variant; unknown id -> ``UnknownTaskError`` (a ``KeyError``) listing the ids."""
    if env_id in TASKS:
        return TASKS[env_id]
    if env_id in GENERALIZATION:
        return GENERALIZATION[env_id]
    raise UnknownTaskError(f"unknown task {env_id!r}; tasks: {sorted(TASKS)}; generalization tasks: {sorted(GENERALIZATION)}")


__all__ = ["TASKS", "GENERALIZATION", "get_task_class"]
