"""The protocol's decisions: which tasks, which generalization variants, which seeds, which episodes.

* The tasks are the trained ones (``demos.tasks`` or the suite); the generalization set is the
  suite's variants **of those tasks only** (:func:`generalization_tasks`).
* Episode ``e`` of evaluation seed ``s`` uses env seed ``seed_base + 1000·s + e`` on the
  ``test`` split and ``validation_seed_base + 1000·s + e`` on the ``validation`` split
  (both ≥ 10000; :func:`check_seed_separation` checks them against every seed
  ``collect_demos`` may use and against each other), variation ``e mod V`` (every
  variation equally often).
* One policy per evaluation seed when ``eval.train_per_seed`` (the paper's 3 seeds), trained
  with ``train.seed`` = that seed (:func:`train_seeds`, :func:`seed_config`), else one policy
  for every seed (:func:`assign_seeds`).
* An episode may take :func:`keyframe_budget` keyframe actions.
"""
from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping, Sequence
from typing import TypeVar

from dnact_rl.config import DNActConfig
from dnact_rl.evaluation.results import EpisodeSpec, EvaluationError

SPLITS = ("test", "validation")
P = TypeVar("P", bound=Hashable)


def default_tasks(cfg: DNActConfig) -> list[str]:
    """The tasks the policy is trained and evaluated on: ``cfg.demos.tasks`` or the whole suite."""
    if cfg.demos.tasks:
        return list(cfg.demos.tasks)
    import envs

    return list(envs.list_tasks())


def generalization_tasks(trained: Sequence[str] | None = None) -> list[str]:
    """Generalization variants; with ``trained``, only those of the trained tasks."""
    import envs

    variants = list(envs.list_generalization_tasks())
    if trained is None:
        return variants
    keep = set(trained)
    return [v for v in variants if envs.task_spec(v).generalization_of in keep]


def keyframe_budget(cfg: DNActConfig, task: str) -> int:
    """Keyframe actions an episode of ``task`` may take: twice the expert's (``SPEC.expected_keyframes``),
    at least 4, at most ``env.max_keyframes``. Unknown (non-suite) tasks get ``env.max_keyframes``."""
    try:
        import envs

        expected = int(envs.task_spec(task).expected_keyframes)
    except (KeyError, ImportError):
        return int(cfg.env.max_keyframes)
    return int(min(cfg.env.max_keyframes, max(4, 2 * expected)))


def task_num_variations(task: str) -> int:
    """Number of variations of a suite (or generalization) task, from its ``SPEC``."""
    import envs

    try:
        return int(envs.task_spec(task).num_variations)
    except KeyError as e:
        raise EvaluationError(f"unknown task {task!r}: {e}") from e


def check_seed_separation(cfg: DNActConfig, seeds: Sequence[int] | None = None) -> None:
    """Raise unless test and validation env seeds avoid every demo seed and each other."""
    e = cfg.eval
    seeds = tuple(e.seeds if seeds is None else seeds)
    if not seeds or any(s < 0 for s in seeds):
        raise EvaluationError(f"evaluation seeds must be a non-empty list of ints >= 0, got {seeds}")
    span = 1000 * (max(seeds) + 1)
    # collect_demos: attempt i uses seed seed_offset + i, at most N successes + N * factor failures
    demo = (cfg.demos.seed_offset, cfg.demos.seed_offset + cfg.demos.demos_per_task * (1 + cfg.demos.max_attempts_factor))
    test = (e.seed_base, e.seed_base + span)
    val = (e.validation_seed_base, e.validation_seed_base + span)
    for name, (lo, hi) in (("test", test), ("validation", val)):
        if demo[0] < hi and lo < demo[1]:
            raise EvaluationError(f"demo seeds [{demo[0]}, {demo[1]}) overlap the {name} env seeds [{lo}, {hi}); "
                                  f"move demos.seed_offset or eval.seed_base/validation_seed_base")
    if test[0] < val[1] and val[0] < test[1]:
        raise EvaluationError(f"test env seeds [{test[0]}, {test[1]}) overlap validation env seeds [{val[0]}, {val[1]})")


def episode_schedule(cfg: DNActConfig, tasks: Sequence[str], split: str = "test", seeds: Sequence[int] | None = None,
                     episodes: int | None = None, num_variations: Callable[[str], int] | Mapping[str, int] | None = None,
                     episode_range: tuple[int, int] | None = None) -> list[EpisodeSpec]:
    """Every episode of an evaluation, in play order (task, seed, episode); with ``episode_range = (start, stop)``
    only the episode indices ``start <= e < stop`` of it (one evaluation unit's share, same seeds and variations)."""
    if split not in SPLITS:
        raise EvaluationError(f"unknown split {split!r}; expected one of {SPLITS}")
    seeds = tuple(cfg.eval.seeds if seeds is None else seeds)
    check_seed_separation(cfg, seeds)
    n = episodes if episodes is not None else (cfg.eval.episodes_per_task if split == "test" else cfg.eval.validation_episodes)
    if not 0 < n <= 1000:
        raise EvaluationError(f"episodes per task must be in [1, 1000] (1000 env seeds per evaluation seed), got {n}")
    base = cfg.eval.seed_base if split == "test" else cfg.eval.validation_seed_base
    start, stop = (0, n) if episode_range is None else (int(episode_range[0]), int(episode_range[1]))
    if not 0 <= start < stop <= n:
        raise EvaluationError(f"episode_range {episode_range} must satisfy 0 <= start < stop <= {n} (episodes per task)")
    if num_variations is None:
        nv: Callable[[str], int] = task_num_variations
    elif isinstance(num_variations, Mapping):
        nv = lambda t: int(num_variations[t])  # noqa: E731
    else:
        nv = num_variations
    out = []
    for t in tasks:
        v_count = nv(t)
        if v_count <= 0:
            raise EvaluationError(f"task {t!r} reports {v_count} variations")
        for s in seeds:
            for e in range(start, stop):
                out.append(EpisodeSpec(task=t, variation=e % v_count, seed=int(s), episode=e, env_seed=base + 1000 * int(s) + e))
    return out


def train_seeds(cfg: DNActConfig) -> list[int]:
    """Training seeds of a method: one policy per evaluation seed when ``eval.train_per_seed`` (the paper's
    3 seeds), else the single ``train.seed``."""
    return [int(s) for s in cfg.eval.seeds] if cfg.eval.train_per_seed else [int(cfg.train.seed)]


def episode_chunks(cfg: DNActConfig, split: str) -> list[tuple[int, int]]:
    """The episode ranges a task's evaluation is cut into: ``eval.unit_episodes`` episodes each (the last one
    shorter), or one range of all of them when it is 0. Together they cover every episode exactly once."""
    n = cfg.eval.episodes_per_task if split == "test" else cfg.eval.validation_episodes
    size = cfg.eval.unit_episodes or n
    return [(a, min(a + size, n)) for a in range(0, n, size)]


def seed_config(cfg: DNActConfig, seed: int) -> DNActConfig:
    """The config that trains the policy of training seed ``seed`` (``train.seed`` = it)."""
    return cfg.replace(**{"train.seed": int(seed)}) if cfg.train.seed != seed else cfg


def assign_seeds(cfg: DNActConfig, policies: Mapping[int, P] | P) -> dict[P, list[int]]:
    """Which evaluation seeds each trained policy plays: ``policies`` maps each training seed
    (:func:`train_seeds`) to its policy (a train folder, a checkpoint); a single policy (or one
    policy without ``eval.train_per_seed``) plays every seed of ``eval.seeds``."""
    if not isinstance(policies, Mapping) or (not cfg.eval.train_per_seed and len(policies) == 1):
        only = next(iter(policies.values())) if isinstance(policies, Mapping) else policies
        policies = {int(s): only for s in cfg.eval.seeds}
    out: dict[P, list[int]] = {}
    for s in cfg.eval.seeds:
        if s not in policies:
            raise EvaluationError(f"no trained policy for evaluation seed {s}; have seeds {sorted(policies)}")
        out.setdefault(policies[s], []).append(int(s))
    return out
