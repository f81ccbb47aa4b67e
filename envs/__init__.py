"""Language-conditioned ManiSkill3 task suite, cameras, planner-executed keyframes, TorchRL env."""
from __future__ import annotations

import dnact_rl  # noqa: F401  (process environment: OMP, telemetry, Vulkan ICD)

from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:  # pragma: no cover
    from dnact_rl.config import EnvConfig
    from envs.spec import TaskSpec
    from envs.torchrl_env import DNActEnv


def list_tasks() -> list[str]:
    """Env ids of the training suite, sorted."""
    from envs.tasks import TASKS

    return list(TASKS)


def list_generalization_tasks() -> list[str]:
    """Env ids of the generalization variants, sorted."""
    from envs.tasks import GENERALIZATION

    return list(GENERALIZATION)


def check_tasks(tasks: list[str] | tuple[str, ...]) -> None:
    """Raise :class:`dnact_rl.errors.UnknownTaskError` listing the ids when a task is in neither table."""
    from dnact_rl.errors import UnknownTaskError

    suite, general = list_tasks(), list_generalization_tasks()
    unknown = [t for t in tasks if t not in suite and t not in general]
    if unknown:
        raise UnknownTaskError(f"unknown task(s) {unknown}; tasks: {suite}; generalization tasks: {general}")


def task_spec(task_id: str) -> "TaskSpec":
    """The ``TaskSpec`` of a task or generalization variant; unknown id → ``KeyError`` listing the ids."""
    from envs.tasks import get_task_class

    return get_task_class(task_id).SPEC


def make_env(task: str | list[str] | tuple[str, ...], variation: int | None = None, seed: int | None = None,
             config: "EnvConfig | None" = None, *, language_encoder: Callable[[list[str]], Any] | None = None,
             **kw: Any) -> "DNActEnv":
    """A TorchRL env over one task, or over several (``task`` a list: one task sampled per reset).

    ``variation`` / ``seed`` fix the episodes' variation and first seed (None: sampled / drawn);
    ``config`` the ``EnvConfig``; ``language_encoder`` maps instructions to ``LANG_EMB``: a policy's
    encoder, ``dnact_rl.features.language.make_language_encoder(cfg.features)`` (what
    :func:`dnact_rl.evaluation.make_env_factory` passes), or by default (None) the model-free stand-in
    :class:`envs.language.HashedBagOfWords` (64-d), so ``make_env("DNAct-TurnTap-v0", seed=0)`` runs on its
    own. Further keyword arguments go to :class:`envs.torchrl_env.DNActEnv`.
    """
    from envs.torchrl_env import DNActEnv

    tasks = [task] if isinstance(task, str) else list(task)
    return DNActEnv(tasks, variation=variation, seed=seed, config=config, language_encoder=language_encoder, **kw)


__all__ = ["check_tasks", "list_tasks", "list_generalization_tasks", "task_spec", "make_env"]
