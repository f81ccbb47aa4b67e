"""Evaluation: one protocol, one code path, for every method.

A policy (any TorchRL policy module mapping an observation TensorDict to ``ACTION``) is
rolled out keyframe by keyframe in the task-suite env (``envs.make_env``, one env per task)
through a ``torchrl.collectors.Collector`` (one per task, ``trajs_per_batch=1``: each batch
is one complete episode of at most ``cfg.env.max_keyframes`` keyframe actions). Which
episode a reset starts is decided by :class:`EpisodeScheduleTransform`, which writes the
episode's ``"seed"`` and ``VARIATION`` into the reset TensorDict and stamps each
trajectory with its schedule index. Planner failures (``("next", PLANNER_FAILED)``) are
tallied and an episode without ``("next", SUCCESS)`` counts as a failure, whatever the
reason.

Protocol (paper: 25 episodes per task × 3 seeds, final and best checkpoints reported
separately):

* Episode ``e`` of evaluation seed ``s`` uses env seed ``seed_base + 1000·s + e`` on the
  ``test`` split and ``validation_seed_base + 1000·s + e`` on the ``validation`` split
  (both ≥ 10000; :func:`check_seed_separation` checks them against every seed
  ``collect_demos`` may use and against each other), variation ``e mod V`` (every
  variation equally often). The policy's own randomness is seeded with the env seed, so an evaluation is
  a deterministic function of (policy, config, tasks, seeds).
* The best checkpoint is chosen on the validation seeds (:func:`select_best_checkpoint`),
  never on the test seeds it is then reported on.

Statistics (:func:`success_stats`): success rate per seed = successes / episodes;
``mean`` and ``std`` (sample std, ddof=1, as the paper's ``mean ± std``) over seeds; a
95% Student-t interval over the per-seed rates (``mean ± t_{0.975,n-1}·std/√n``, clipped
to [0, 1]; undefined for one seed) — the run-to-run uncertainty — and a 95% Wilson score
interval over all pooled episodes — the binomial uncertainty of the episodes actually
played, defined for any count. Tables show ``mean ± std`` and the Wilson interval.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs.transforms import Transform

from dnact_rl import keys
from dnact_rl.config import DNActConfig

log = logging.getLogger(__name__)

SPLITS = ("test", "validation")
#: A factory for one task's evaluation env: ``task -> EnvBase`` (reset reads ``"seed"`` and ``VARIATION``).
EnvFactory = Callable[[str], Any]


class EvaluationError(RuntimeError):
    """Evaluation cannot run as asked (bad split, overlapping seeds, env mismatch, ...)."""


# ============================================================================ statistics
@dataclass(frozen=True)
class SuccessStats:
    """Success rate of one task (or variation, or the average) over seeds and episodes.

    Rates are fractions in [0, 1]. ``per_seed`` maps the evaluation seed to its rate.
    ``t_low/t_high``: Student-t interval over seeds (NaN with one seed);
    ``wilson_low/wilson_high``: Wilson score interval over all ``episodes``.
    """

    mean: float
    std: float
    n_seeds: int
    successes: int
    episodes: int
    t_low: float
    t_high: float
    wilson_low: float
    wilson_high: float
    per_seed: dict[int, float] = field(default_factory=dict)
    confidence: float = 0.95

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["per_seed"] = {str(k): v for k, v in self.per_seed.items()}
        return d


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / n``."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends (rounding gives 1e-17)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def t_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """Student-t interval of the mean of ``values`` (clipped to [0, 1]); NaN for fewer than 2."""
    n = len(values)
    if n < 2:
        return (math.nan, math.nan)
    from scipy.stats import t

    arr = np.asarray(values, dtype=np.float64)
    half = float(t.ppf(0.5 + confidence / 2, n - 1)) * float(arr.std(ddof=1)) / math.sqrt(n)
    m = float(arr.mean())
    return (max(0.0, m - half), min(1.0, m + half))


def success_stats(per_seed: Mapping[int, tuple[int, int]], confidence: float = 0.95) -> SuccessStats:
    """Statistics from ``{seed: (successes, episodes)}``."""
    if not per_seed:
        raise ValueError("success_stats needs at least one seed")
    rates: dict[int, float] = {}
    for s, (k, n) in sorted(per_seed.items()):
        if n <= 0:
            raise ValueError(f"seed {s} has {n} episodes; expected at least one")
        rates[s] = k / n
    vals = list(rates.values())
    k_all = sum(k for k, _ in per_seed.values())
    n_all = sum(n for _, n in per_seed.values())
    return _stats_from_rates(rates, k_all, n_all, confidence)


def _stats_from_rates(rates: dict[int, float], k_all: int, n_all: int, confidence: float) -> SuccessStats:
    vals = list(rates.values())
    arr = np.asarray(vals, dtype=np.float64)
    std = float(arr.std(ddof=1)) if len(vals) > 1 else math.nan
    t_lo, t_hi = t_interval(vals, confidence)
    w_lo, w_hi = wilson_interval(k_all, n_all, confidence)
    return SuccessStats(mean=float(arr.mean()), std=std, n_seeds=len(vals), successes=k_all, episodes=n_all,
                        t_low=t_lo, t_high=t_hi, wilson_low=w_lo, wilson_high=w_hi, per_seed=rates, confidence=confidence)


# ============================================================================ episodes and results
@dataclass(frozen=True)
class EpisodeSpec:
    """What one evaluation episode plays: task, variation, evaluation seed, episode index, env seed."""

    task: str
    variation: int
    seed: int
    episode: int
    env_seed: int


@dataclass
class EpisodeOutcome:
    """What happened in one episode."""

    task: str
    variation: int
    seed: int
    episode: int
    env_seed: int
    success: bool
    keyframes: int  # keyframe actions executed
    planner_failures: int  # keyframes whose motion plan failed
    truncated: bool  # ended by the keyframe budget
    wall_s: float = 0.0

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EpisodeOutcome":
        return cls(**{f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d})


@dataclass
class EvalResult:
    """All episodes of one evaluation (one policy or one set of per-seed policies, one split)."""

    split: str
    tasks: tuple[str, ...]
    seeds: tuple[int, ...]
    episodes: list[EpisodeOutcome]
    checkpoint: str | None = None
    confidence: float = 0.95
    info: dict[str, Any] = field(default_factory=dict)

    # -- aggregation
    def _counts(self, task: str | None = None, variation: int | None = None) -> dict[int, tuple[int, int]]:
        out: dict[int, list[int]] = {}
        for ep in self.episodes:
            if (task is not None and ep.task != task) or (variation is not None and ep.variation != variation):
                continue
            c = out.setdefault(ep.seed, [0, 0])
            c[0] += int(ep.success)
            c[1] += 1
        return {s: (k, n) for s, (k, n) in out.items()}

    def task_stats(self, task: str) -> SuccessStats:
        counts = self._counts(task)
        if not counts:
            raise KeyError(f"no episodes of task {task!r}; tasks evaluated: {list(self.tasks)}")
        return success_stats(counts, self.confidence)

    def variations(self, task: str) -> list[int]:
        return sorted({ep.variation for ep in self.episodes if ep.task == task})

    def variation_stats(self, task: str, variation: int) -> SuccessStats:
        counts = self._counts(task, variation)
        if not counts:
            raise KeyError(f"no episodes of task {task!r} variation {variation}; variations: {self.variations(task)}")
        return success_stats(counts, self.confidence)

    def overall(self) -> SuccessStats:
        """The average over tasks: per seed, the mean of the per-task rates; Wilson over all episodes."""
        if not self.episodes:
            raise EvaluationError("no episodes were evaluated")
        per_task = {t: self._counts(t) for t in self.tasks if self._counts(t)}
        seeds = sorted({s for c in per_task.values() for s in c})
        rates = {s: float(np.mean([c[s][0] / c[s][1] for c in per_task.values() if s in c])) for s in seeds}
        k = sum(int(ep.success) for ep in self.episodes)
        return _stats_from_rates(rates, k, len(self.episodes), self.confidence)

    def planner_failures(self, task: str | None = None) -> int:
        return sum(ep.planner_failures for ep in self.episodes if task is None or ep.task == task)

    def metrics(self, prefix: str = "") -> dict[str, float]:
        """Flat metric dict with names identical for every method.

        ``success/mean`` (and ``/std``, ``/ci_low``, ``/ci_high`` = Wilson), ``success/<task>``,
        ``success/<task>/v<k>``, ``planner_failures/<task>``, ``planner_failures/total``.
        """
        out: dict[str, float] = {}
        o = self.overall()
        out["success/mean"] = o.mean
        out["success/mean/ci_low"] = o.wilson_low
        out["success/mean/ci_high"] = o.wilson_high
        if o.n_seeds > 1:
            out["success/mean/std"] = o.std
        for t in self.tasks:
            if not self._counts(t):
                continue
            st = self.task_stats(t)
            out[f"success/{t}"] = st.mean
            if st.n_seeds > 1:
                out[f"success/{t}/std"] = st.std
            for v in self.variations(t):
                out[f"success/{t}/v{v}"] = self.variation_stats(t, v).mean
            out[f"planner_failures/{t}"] = float(self.planner_failures(t))
        out["planner_failures/total"] = float(self.planner_failures())
        out["episodes"] = float(len(self.episodes))
        return {f"{prefix}{k}": v for k, v in out.items()}

    # -- combination and storage
    @classmethod
    def merge(cls, results: Sequence["EvalResult"]) -> "EvalResult":
        """Concatenate evaluations of the same split (e.g. one per separately trained seed)."""
        if not results:
            raise EvaluationError("merge needs at least one EvalResult")
        splits = {r.split for r in results}
        if len(splits) != 1:
            raise EvaluationError(f"cannot merge results of different splits {sorted(splits)}")
        seen: set[tuple[str, int, int]] = set()
        episodes: list[EpisodeOutcome] = []
        for r in results:
            for ep in r.episodes:
                key = (ep.task, ep.seed, ep.episode)
                if key in seen:
                    raise EvaluationError(f"episode {key} (task, seed, episode) appears in more than one result")
                seen.add(key)
                episodes.append(ep)
        tasks = tuple(dict.fromkeys(t for r in results for t in r.tasks))
        seeds = tuple(sorted({s for r in results for s in r.seeds}))
        ckpts = [r.checkpoint for r in results if r.checkpoint]
        return cls(split=results[0].split, tasks=tasks, seeds=seeds, episodes=episodes,
                   checkpoint=";".join(ckpts) or None, confidence=results[0].confidence,
                   info={"merged": [r.info for r in results]})

    def to_dict(self) -> dict[str, Any]:
        summary: dict[str, Any] = {"overall": self.overall().to_dict() if self.episodes else None, "tasks": {}}
        for t in self.tasks:
            if self._counts(t):
                summary["tasks"][t] = {"stats": self.task_stats(t).to_dict(), "planner_failures": self.planner_failures(t),
                                       "variations": {str(v): self.variation_stats(t, v).to_dict() for v in self.variations(t)}}
        return {"split": self.split, "tasks": list(self.tasks), "seeds": list(self.seeds), "checkpoint": self.checkpoint,
                "confidence": self.confidence, "info": self.info, "summary": summary,
                "episodes": [dataclasses.asdict(e) for e in self.episodes]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "EvalResult":
        try:
            return cls(split=d["split"], tasks=tuple(d["tasks"]), seeds=tuple(d["seeds"]),
                       episodes=[EpisodeOutcome.from_dict(e) for e in d["episodes"]], checkpoint=d.get("checkpoint"),
                       confidence=float(d.get("confidence", 0.95)), info=dict(d.get("info", {})))
        except (KeyError, TypeError) as e:
            raise EvaluationError(f"not an EvalResult dict: missing or bad field {e}") from e

    def save(self, path: str | Path) -> Path:
        from storage.atomic import atomic_write_text

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(path, json.dumps(_nan_to_none(self.to_dict()), indent=1, default=_json_default))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "EvalResult":
        path = Path(path)
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except json.JSONDecodeError as e:
            raise EvaluationError(f"evaluation result {path} is not valid JSON: {e}") from e


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer, np.floating, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, float) and math.isnan(o):
        return None
    raise TypeError(f"cannot serialise {type(o).__name__}")


# ============================================================================ protocol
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
                     episodes: int | None = None, num_variations: Callable[[str], int] | Mapping[str, int] | None = None
                     ) -> list[EpisodeSpec]:
    """Every episode of an evaluation, in play order (task, seed, episode)."""
    if split not in SPLITS:
        raise EvaluationError(f"unknown split {split!r}; expected one of {SPLITS}")
    seeds = tuple(cfg.eval.seeds if seeds is None else seeds)
    check_seed_separation(cfg, seeds)
    n = episodes if episodes is not None else (cfg.eval.episodes_per_task if split == "test" else cfg.eval.validation_episodes)
    if not 0 < n <= 1000:
        raise EvaluationError(f"episodes per task must be in [1, 1000] (1000 env seeds per evaluation seed), got {n}")
    base = cfg.eval.seed_base if split == "test" else cfg.eval.validation_seed_base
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
            for e in range(n):
                out.append(EpisodeSpec(task=t, variation=e % v_count, seed=int(s), episode=e, env_seed=base + 1000 * int(s) + e))
    return out


# ============================================================================ policies for checking the protocol
def _find_task_env(env: Any) -> Any:
    """The ManiSkill task env (with ``expert_keyframes``) behind a TorchRL env, however wrapped."""
    seen: set[int] = set()
    stack = [env]
    while stack:
        obj = stack.pop()
        if obj is None or id(obj) in seen:
            continue
        seen.add(id(obj))
        if callable(getattr(obj, "expert_keyframes", None)):
            return obj
        for name in ("unwrapped", "_sim", "simulator", "sim", "base_env", "env", "_env"):
            try:
                stack.append(getattr(obj, name, None))
            except Exception:  # noqa: BLE001 - properties of half-built envs may raise
                continue
    raise EvaluationError(f"cannot find a task env with expert_keyframes() behind {type(env).__name__}")


class OraclePolicy(TensorDictModuleBase):
    """Acts with the task's scripted expert: ``ACTION`` = the next ``expert_keyframes()`` keyframe.

    Bound to the episode's env by :func:`evaluate_policy` (``bind_env``). The expert generator
    is computed from the simulator's current state, so the oracle sees where objects are after
    each executed keyframe. Calls at an unchanged ``KEYFRAME_INDEX`` (the collector probes
    the policy once at construction) return the same action without advancing the expert.
    When the expert has no keyframe left it repeats the last one.
    """

    in_keys = [keys.KEYFRAME_INDEX]
    out_keys = [keys.ACTION]

    def __init__(self) -> None:
        super().__init__()
        self._env: Any = None
        self._task_env: Any = None
        self._expert = None
        self._last_index: int | None = None
        self._last_action: torch.Tensor | None = None

    def bind_env(self, env: Any) -> None:
        """Act in ``env`` from now on (its task env is looked up at the first call, after reset)."""
        self._env = env
        self._task_env = None
        self._expert = None
        self._last_index = None
        self._last_action = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._env is None:
            raise EvaluationError("OraclePolicy is not bound to an env; call bind_env(env) first")
        if self._task_env is None:
            self._task_env = _find_task_env(self._env)
        index = int(tensordict.get(keys.KEYFRAME_INDEX).reshape(-1)[0]) if keys.KEYFRAME_INDEX in tensordict.keys() else None
        if index == 0 and self._last_index not in (None, 0):
            self._expert = None  # a new episode in the same env
            self._task_env = _find_task_env(self._env)
            self._last_action = None
        if self._last_action is None or index is None or index != self._last_index:
            if self._expert is None:
                self._expert = iter(self._task_env.expert_keyframes())
            try:
                action = np.asarray(next(self._expert), dtype=np.float32)
                self._last_action = torch.as_tensor(action).reshape(9)
            except StopIteration:
                if self._last_action is None:
                    raise EvaluationError("the expert produced no keyframe") from None
            self._last_index = index
        tensordict.set(keys.ACTION, self._last_action.expand(*tensordict.batch_size, 9).clone())
        return tensordict


class RandomKeyframePolicy(TensorDictModuleBase):
    """Uniformly random keyframe actions inside the workspace: the chance-level reference.

    Position uniform in ``bounds``, orientation a uniform random unit quaternion (wxyz),
    open and collision flags fair coins. Draws from the global torch RNG, which
    :func:`evaluate_policy` seeds per episode.
    """

    in_keys = [keys.KEYFRAME_INDEX]
    out_keys = [keys.ACTION]

    def __init__(self, bounds: tuple[tuple[float, float, float], tuple[float, float, float]]) -> None:
        super().__init__()
        lo, hi = (torch.tensor(b, dtype=torch.float32) for b in bounds)
        if lo.shape != (3,) or hi.shape != (3,) or not bool((lo < hi).all()):
            raise ValueError(f"bounds must be ((x0,y0,z0),(x1,y1,z1)) with lower < upper, got {bounds}")
        self.register_buffer("lo", lo)
        self.register_buffer("hi", hi)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        pos = self.lo + (self.hi - self.lo) * torch.rand(*shape, 3)
        q = torch.randn(*shape, 4)
        q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-8)
        q = torch.where(q[..., :1] < 0, -q, q)
        flags = torch.randint(0, 2, (*shape, 2)).float()
        tensordict.set(keys.ACTION, torch.cat([pos, q, flags], dim=-1))
        return tensordict


# ============================================================================ rollout
#: Observation key added by :class:`EpisodeScheduleTransform`: index of the episode in the schedule.
EVAL_EPISODE = "eval_episode"
#: Reset-TensorDict key the suite env reads the episode seed from (``envs.torchrl_env.SEED_KEY``).
RESET_SEED_KEY = "seed"


class EpisodeScheduleTransform(Transform):
    """Plays a fixed list of episodes: each reset asks the env for the next (seed, variation).

    Writes ``"seed"`` and ``VARIATION`` into the reset TensorDict (read by the suite env,
    see ``envs.torchrl_env``) and stamps every observation with ``EVAL_EPISODE``, the index
    of the episode being played, so trajectories map to their schedule entries exactly.
    Resets past the end of the schedule replay its last episode.
    """

    def __init__(self, specs: Sequence[EpisodeSpec]) -> None:
        super().__init__(in_keys=[], out_keys=[EVAL_EPISODE])
        if not specs:
            raise EvaluationError("an episode schedule needs at least one episode")
        self.specs = list(specs)
        self.resets = 0
        self.current = 0

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        self.current = min(self.resets, len(self.specs) - 1)
        self.resets += 1
        spec = self.specs[self.current]
        td = tensordict.copy() if tensordict is not None else TensorDict({}, batch_size=[])
        td.set(RESET_SEED_KEY, torch.tensor(spec.env_seed, dtype=torch.int64))
        td.set(keys.VARIATION, torch.tensor(spec.variation, dtype=torch.int64))
        return td

    def _stamp(self, td: TensorDictBase) -> TensorDictBase:
        td.set(EVAL_EPISODE, torch.tensor(self.current, dtype=torch.int64))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._stamp(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._stamp(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        observation_spec[EVAL_EPISODE] = Unbounded(shape=(), dtype=torch.int64)
        return observation_spec


def _private_generators(policy: Any) -> list[torch.Generator]:
    """The ``generator`` attributes (``torch.Generator``) of the policy's submodules (point/DDPM samplers)."""
    mods = policy.modules() if isinstance(policy, torch.nn.Module) else [policy]
    gens = []
    for m in mods:
        g = getattr(m, "generator", None)
        if isinstance(g, torch.Generator) and all(g is not h for h in gens):
            gens.append(g)
    return gens


class _SeededPolicy(TensorDictModuleBase):
    """Seeds the policy's randomness with the episode's env seed before its first call in the episode.

    The global torch RNG and every private ``generator`` of the policy's submodules (the point
    sampler's, the DDPM sampler's) are reseeded at each call with ``KEYFRAME_INDEX == 0`` (the
    collector may probe the policy once on the first reset), so an episode's policy randomness
    depends on its env seed only, not on the episodes played before it.
    """

    def __init__(self, policy: TensorDictModuleBase, specs: Sequence[EpisodeSpec]) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(dict.fromkeys([*getattr(policy, "in_keys", []), EVAL_EPISODE, keys.KEYFRAME_INDEX]))
        self.out_keys = list(getattr(policy, "out_keys", [keys.ACTION]))
        self.seeds = [s.env_seed for s in specs]
        self.generators = _private_generators(policy)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if EVAL_EPISODE in tensordict.keys() and keys.KEYFRAME_INDEX in tensordict.keys():
            if int(tensordict.get(keys.KEYFRAME_INDEX).reshape(-1)[0]) == 0:
                seed = self.seeds[int(tensordict.get(EVAL_EPISODE).reshape(-1)[0])]
                torch.manual_seed(seed)
                for i, g in enumerate(self.generators):
                    g.manual_seed(seed * 1009 + i)
        return self.policy(tensordict)


class _CachedLanguageEncoder:
    """Wraps a language encoder so each instruction is encoded once per evaluation."""

    def __init__(self, encoder: Callable[[list[str]], torch.Tensor]) -> None:
        self.encoder = encoder
        self.cache: dict[str, torch.Tensor] = {}

    def __call__(self, texts: list[str]) -> torch.Tensor:
        missing = [t for t in dict.fromkeys(texts) if t not in self.cache]
        if missing:
            emb = self.encoder(missing)
            for t, e in zip(missing, emb):
                self.cache[t] = e.detach()
        return torch.stack([self.cache[t] for t in texts])


def make_env_factory(cfg: DNActConfig, language_encoder: Callable[[list[str]], torch.Tensor] | None = None) -> EnvFactory:
    """The suite env of one task: ``envs.make_env(task, config=cfg.env, language_encoder=...)``.

    The language encoder defaults to ``make_language_encoder(cfg.features)`` (the policy's),
    created once and shared by every env the factory makes.
    """
    import envs

    holder: dict[str, Callable[[list[str]], torch.Tensor]] = {}

    def encoder(texts: list[str]) -> torch.Tensor:
        if "enc" not in holder:
            if language_encoder is not None:
                holder["enc"] = _CachedLanguageEncoder(language_encoder)
            else:
                from dnact_rl.features.language import make_language_encoder

                holder["enc"] = _CachedLanguageEncoder(make_language_encoder(cfg.features))
        return holder["enc"](texts)

    def factory(task: str):
        return envs.make_env(task, config=cfg.env, language_encoder=encoder)

    return factory


def _first_camera_frames(traj: TensorDictBase) -> list[np.ndarray]:
    if keys.RGB not in traj.keys():
        return []
    rgb = traj.get(keys.RGB)  # (T, C, H, W, 3)
    frames = [rgb[i, 0].cpu().numpy() for i in range(rgb.shape[0])]
    if ("next", keys.RGB) in traj.keys(True):
        frames.append(traj.get(("next", keys.RGB))[-1, 0].cpu().numpy())
    return [np.asarray(f, dtype=np.uint8) for f in frames]


def _flag(traj: TensorDictBase, key: tuple[str, str]) -> torch.Tensor:
    if key in traj.keys(True):
        return traj.get(key).reshape(traj.shape[0], -1).any(-1)
    return torch.zeros(traj.shape[0], dtype=torch.bool)


def run_episodes(policy: TensorDictModuleBase, env: Any, specs: Sequence[EpisodeSpec], max_keyframes: int,
                 keep_frames: Callable[[EpisodeSpec], bool] | None = None
                 ) -> Iterable[tuple[EpisodeOutcome, list[np.ndarray]]]:
    """Play ``specs`` (episodes of one task) in ``env`` with ``policy`` through one ``Collector``.

    The env is wrapped in :class:`EpisodeScheduleTransform`; the collector yields one complete
    trajectory per batch (``trajs_per_batch=1``) of at most ``max_keyframes`` keyframe actions.
    Yields ``(outcome, frames)`` per episode in schedule order (frames: first camera's RGB per
    keyframe, when ``keep_frames(spec)``). The global RNG is restored and the env closed after.
    """
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    specs = list(specs)
    if hasattr(policy, "bind_env"):
        policy.bind_env(env)
    wrapped_env = TransformedEnv(env, EpisodeScheduleTransform(specs))
    seeded = _SeededPolicy(policy, specs)
    generator_states = [g.get_state() for g in seeded.generators]
    collector = None
    with torch.random.fork_rng(devices=[]), set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        try:
            collector = Collector(wrapped_env, seeded, frames_per_batch=1, total_frames=-1, trajs_per_batch=1,
                                  traj_format="cat", max_frames_per_traj=max_keyframes,
                                  exploration_type=ExplorationType.DETERMINISTIC, auto_register_policy_transforms=False)
            t0 = time.perf_counter()
            done: set[int] = set()
            for traj in collector:
                traj = traj.reshape(-1)
                index = int(traj.get(EVAL_EPISODE)[0])
                if index in done or index != len(done):
                    raise EvaluationError(f"collector returned episode {index} out of order (played: {sorted(done)})")
                done.add(index)
                spec = specs[index]
                now = time.perf_counter()
                yield _outcome(traj, spec, now - t0), (_first_camera_frames(traj) if keep_frames and keep_frames(spec) else [])
                t0 = time.perf_counter()
                if len(done) == len(specs):
                    break
        finally:
            if collector is not None:
                collector.shutdown(close_env=True, raise_on_error=False)
            for g, st in zip(seeded.generators, generator_states):
                g.set_state(st)


def _outcome(traj: TensorDictBase, spec: EpisodeSpec, wall_s: float) -> EpisodeOutcome:
    if keys.VARIATION in traj.keys():
        reported = int(traj.get(keys.VARIATION).reshape(-1)[0])
        if reported != spec.variation:
            raise EvaluationError(f"env for {spec.task} reports variation {reported}, expected {spec.variation}")
    success = bool(_flag(traj, ("next", keys.SUCCESS)).any())
    return EpisodeOutcome(task=spec.task, variation=spec.variation, seed=spec.seed, episode=spec.episode,
                          env_seed=spec.env_seed, success=success, keyframes=int(traj.shape[0]),
                          planner_failures=int(_flag(traj, ("next", keys.PLANNER_FAILED)).sum()),
                          truncated=bool(_flag(traj, ("next", keys.TRUNCATED))[-1]) and not success, wall_s=wall_s)


#: Rollouts in one process run one at a time: each episode reseeds the process-wide torch RNG
#: (``SeededPolicy``) and steps SAPIEN, so episodes of two threads interleaving would no longer be a
#: function of their seeds (measured: the same checkpoint scored 1/10 vs 2/10 on a task with the
#: pipeline's thread-pool fan-out vs sequentially). Processes (Prefect's process runner, Dask, Ray)
#: still evaluate in parallel.
_ROLLOUT_LOCK = threading.Lock()


def evaluate_policy(actor: TensorDictModuleBase, cfg: DNActConfig, tasks: Sequence[str] | None = None,
                    split: str = "test", logger: Any = None, *, seeds: Sequence[int] | None = None,
                    episodes: int | None = None, env_factory: EnvFactory | None = None,
                    num_variations: Callable[[str], int] | Mapping[str, int] | None = None,
                    language_encoder: Callable[[list[str]], torch.Tensor] | None = None,
                    checkpoint: str | Path | None = None, step: int | None = None, metric_prefix: str = "",
                    frames_dir: str | Path | None = None, progress: bool = False) -> EvalResult:
    """Roll ``actor`` out on every episode of :func:`episode_schedule` and collect the outcomes.

    Args:
        actor: TorchRL policy (observation TensorDict → ``ACTION`` (9,)); a ``bind_env(env)``
            method, if present, is called with each task's env (see :class:`OraclePolicy`).
        tasks: env ids (default :func:`default_tasks`).
        split: ``"test"`` (``eval.seed_base``) or ``"validation"`` (``eval.validation_seed_base``).
        seeds / episodes: override ``cfg.eval.seeds`` / the split's episodes per task.
        env_factory: ``task -> EnvBase`` whose reset reads ``"seed"`` and ``VARIATION`` from the
            reset TensorDict (default :func:`make_env_factory`: the suite env).
        num_variations: variations per task (default: the task's ``SPEC``).
        logger: a ``MetricLogger``; receives :meth:`EvalResult.metrics` (with ``metric_prefix``) at ``step``
            and, with ``frames_dir``, the PNG/GIF of the first episode of each task.
        frames_dir: where to write ``<task>.png`` (frame strip) and ``<task>.gif`` of each task's first episode.
    """
    tasks = list(default_tasks(cfg) if tasks is None else tasks)
    if not tasks:
        raise EvaluationError("no tasks to evaluate")
    if len(set(tasks)) != len(tasks):
        raise EvaluationError(f"task listed twice in {tasks}")
    schedule = episode_schedule(cfg, tasks, split, seeds, episodes, num_variations)
    if env_factory is None:
        env_factory = make_env_factory(cfg, language_encoder)
    was_training = bool(getattr(actor, "training", False))
    if hasattr(actor, "eval"):
        actor.eval()
    outcomes: list[EpisodeOutcome] = []
    frames_written: list[Path] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(schedule), desc=f"evaluate ({split})", unit="episode")
    first = schedule[0].seed
    try:
        with _ROLLOUT_LOCK:
            t0 = time.perf_counter()  # the wall time of this evaluation's own rollouts, not of the wait
            for task in tasks:
                specs = [s for s in schedule if s.task == task]
                env = env_factory(task)
                keep = (lambda sp: sp.seed == first and sp.episode == 0) if frames_dir is not None else None
                for outcome, frames in run_episodes(actor, env, specs, keyframe_budget(cfg, task), keep):
                    outcomes.append(outcome)
                    if bar is not None:
                        bar.update(1)
                    log.debug("%s seed %d episode %d (v%d, env seed %d): success=%s keyframes=%d planner_failures=%d",
                              task, outcome.seed, outcome.episode, outcome.variation, outcome.env_seed, outcome.success,
                              outcome.keyframes, outcome.planner_failures)
                    if frames:
                        from dnact_rl.plots import save_frame_strip, save_gif

                        verdict = "success" if outcome.success else "failure"
                        frames_written.append(save_frame_strip(
                            frames, Path(frames_dir) / f"{task}.png",
                            title=f"{task} v{outcome.variation} env seed {outcome.env_seed}: {verdict}"))
                        frames_written.append(save_gif(frames, Path(frames_dir) / f"{task}.gif"))
    finally:
        if bar is not None:
            bar.close()
        if was_training and hasattr(actor, "train"):
            actor.train()
    wall = time.perf_counter() - t0
    result = EvalResult(split=split, tasks=tuple(tasks), seeds=tuple(sorted({s.seed for s in schedule})), episodes=outcomes,
                        checkpoint=str(checkpoint) if checkpoint is not None else None, confidence=cfg.eval.confidence,
                        info={"wall_s": wall, "episodes_per_minute": 60.0 * len(outcomes) / max(wall, 1e-9),
                              "max_keyframes": cfg.env.max_keyframes, "frames": [str(p) for p in frames_written]})
    if logger is not None:
        logger.log_metrics(result.metrics(metric_prefix), step=step)
        for p in frames_written:
            logger.log_artifact(p, "rollouts")
    return result


# ============================================================================ checkpoints
LoadFn = Callable[[Path], tuple[TensorDictModuleBase, Any]]


def _default_load_fn() -> LoadFn:
    from dnact_rl.train import load_policy

    return load_policy


def checkpoint_step(path: str | Path) -> int | None:
    """The step number of a ``step_000100``-style checkpoint folder, or None."""
    name = Path(path).name
    digits = name.rsplit("_", 1)[-1]
    return int(digits) if digits.isdigit() else None


@dataclass
class CheckpointSelection:
    """Validation results of every checkpoint and the one chosen."""

    best: Path
    validation: dict[str, EvalResult]  # checkpoint path -> validation result

    def curve(self) -> list[tuple[int | None, float]]:
        return [(checkpoint_step(p), r.overall().mean) for p, r in self.validation.items()]


def best_checkpoint(validation: Mapping[str | Path, EvalResult]) -> Path:
    """The protocol's choice among checkpoints (in training order): the highest mean validation success
    over all tasks; ties go to the later checkpoint. Used by every evaluation path."""
    if not validation:
        raise EvaluationError("best_checkpoint needs at least one validation result")
    best: tuple[float, int] | None = None
    chosen: str | Path | None = None
    for i, (ck, res) in enumerate(validation.items()):
        score = (res.overall().mean, i)
        if best is None or score >= best:
            best, chosen = score, ck
    return Path(chosen)


def select_best_checkpoint(checkpoints: Sequence[str | Path], cfg: DNActConfig, tasks: Sequence[str] | None = None,
                           logger: Any = None, load_fn: LoadFn | None = None, **eval_kwargs: Any) -> CheckpointSelection:
    """Evaluate each checkpoint on the **validation** split and pick one by :func:`best_checkpoint`."""
    if not checkpoints:
        raise EvaluationError("select_best_checkpoint needs at least one checkpoint")
    load_fn = load_fn or _default_load_fn()
    results: dict[str, EvalResult] = {}
    for i, ck in enumerate(checkpoints):
        ck = Path(ck)
        actor, _ = load_fn(ck)
        step = checkpoint_step(ck)
        results[str(ck)] = evaluate_policy(actor, cfg, tasks, split="validation", logger=logger, checkpoint=ck,
                                           step=step if step is not None else i, metric_prefix="val/", **eval_kwargs)
    return CheckpointSelection(best=best_checkpoint(results), validation=results)


@dataclass
class RunEvaluation:
    """Everything the paper reports for one trained method: final and best checkpoints, generalization."""

    final: EvalResult
    best: EvalResult
    best_checkpoint: Path
    final_checkpoint: Path
    selection: CheckpointSelection | None = None
    generalization: EvalResult | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"final_checkpoint": str(self.final_checkpoint), "best_checkpoint": str(self.best_checkpoint),
                "final": self.final.to_dict(), "best": self.best.to_dict(),
                "generalization": self.generalization.to_dict() if self.generalization else None,
                "validation_curve": self.selection.curve() if self.selection else []}


def evaluate_run(checkpoints: Sequence[str | Path], cfg: DNActConfig, tasks: Sequence[str] | None = None,
                 logger: Any = None, load_fn: LoadFn | None = None, generalization: bool | Sequence[str] | None = None,
                 **eval_kwargs: Any) -> RunEvaluation:
    """The paper's reports for one training run: test success of the final checkpoint (the last of
    ``checkpoints``), of the best checkpoint chosen on validation, and generalization of the final one
    (``generalization``: None = ``cfg.eval.generalization``, True = the suite's variants of the evaluated
    ``tasks``, or the task ids; skipped with a warning when there are none).

    ``logger`` receives ``val/...`` at each checkpoint's step, ``success/...`` (final), ``best/success/...``
    and ``generalization/success/...``.
    """
    if not checkpoints:
        raise EvaluationError("evaluate_run needs at least one checkpoint")
    load_fn = load_fn or _default_load_fn()
    checkpoints = [Path(c) for c in checkpoints]
    final_ck = checkpoints[-1]
    selection = select_best_checkpoint(checkpoints, cfg, tasks, logger=logger, load_fn=load_fn, **eval_kwargs) \
        if len(checkpoints) > 1 else None
    best_ck = selection.best if selection else final_ck
    actor, _ = load_fn(final_ck)
    final = evaluate_policy(actor, cfg, tasks, "test", logger=logger, checkpoint=final_ck, **eval_kwargs)
    if best_ck == final_ck:
        best = dataclasses.replace(final, checkpoint=str(best_ck))
        if logger is not None:
            logger.log_metrics(best.metrics("best/"))
    else:
        best_actor, _ = load_fn(best_ck)
        best = evaluate_policy(best_actor, cfg, tasks, "test", logger=logger, checkpoint=best_ck, metric_prefix="best/",
                               **eval_kwargs)
    gen = None
    if generalization is None:
        generalization = cfg.eval.generalization
    # variants of the tasks this policy was trained on only (as the pipeline's evaluate stage does)
    trained = list(tasks) if tasks is not None else default_tasks(cfg)
    gen_tasks = (generalization_tasks(trained) if generalization is True else list(generalization)) if generalization else []
    if generalization and not gen_tasks:
        log.warning("eval.generalization is on but the suite has no variants of %s; skipped", trained)
    if gen_tasks:
        gen = evaluate_policy(actor, cfg, gen_tasks, "test", logger=logger, checkpoint=final_ck,
                              metric_prefix="generalization/", **eval_kwargs)
    return RunEvaluation(final=final, best=best, best_checkpoint=best_ck, final_checkpoint=final_ck, selection=selection,
                         generalization=gen)


# ============================================================================ tables
def _pct(x: float) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def _cell(st: SuccessStats) -> str:
    sd = f" ± {_pct(st.std)}" if st.n_seeds > 1 else ""
    return f"{_pct(st.mean)}{sd} [{_pct(st.wilson_low)}, {_pct(st.wilson_high)}]"


def results_rows(results: Mapping[str, EvalResult]) -> list[dict[str, Any]]:
    """Long-format rows (method, task, variation, statistics) for CSV; ``task="average"`` is the mean over tasks."""
    rows: list[dict[str, Any]] = []

    def row(method: str, task: str, variation: str, st: SuccessStats, pf: int | str) -> dict[str, Any]:
        return {"method": method, "task": task, "variation": variation, "mean": st.mean, "std": st.std, "n_seeds": st.n_seeds,
                "ci_low_t": st.t_low, "ci_high_t": st.t_high, "ci_low_wilson": st.wilson_low, "ci_high_wilson": st.wilson_high,
                "successes": st.successes, "episodes": st.episodes, "planner_failures": pf,
                "per_seed": ";".join(f"{s}:{r:.4f}" for s, r in st.per_seed.items())}

    for m, res in results.items():
        for t in res.tasks:
            if not res._counts(t):
                continue
            rows.append(row(m, t, "", res.task_stats(t), res.planner_failures(t)))
            for v in res.variations(t):
                rows.append(row(m, t, str(v), res.variation_stats(t, v), ""))
        rows.append(row(m, "average", "", res.overall(), res.planner_failures()))
    return rows


def format_results_markdown(results: Mapping[str, EvalResult], title: str | None = None) -> str:
    """Task × method table: ``mean ± std [95% Wilson CI]`` in percent, plus an ``Average`` row."""
    if not results:
        raise EvaluationError("no results to tabulate")
    methods = list(results)
    tasks = list(dict.fromkeys(t for r in results.values() for t in r.tasks))
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines.append("| Task | " + " | ".join(methods) + " |")
    lines.append("|---|" + "---|" * len(methods))
    for t in tasks:
        cells = [(_cell(results[m].task_stats(t)) if results[m]._counts(t) else "–") for m in methods]
        lines.append(f"| {t} | " + " | ".join(cells) + " |")
    lines.append("| **Average** | " + " | ".join(f"**{_cell(results[m].overall())}**" for m in methods) + " |")
    any_r = next(iter(results.values()))
    eps = {m: len(r.episodes) for m, r in results.items()}
    pf = {m: r.planner_failures() for m, r in results.items()}
    lines += ["", f"Success rate (%) on the {any_r.split} split: mean ± std over seeds {list(any_r.seeds)} "
                  f"[{int(round(100 * any_r.confidence))}% Wilson interval over all episodes]. "
                  f"Episodes per method: {eps}. Planner failures (keyframes): {pf}."]
    return "\n".join(lines) + "\n"


def write_results(results: Mapping[str, EvalResult], out_dir: str | Path, title: str | None = None,
                  extra: Mapping[str, Any] | None = None) -> dict[str, Path]:
    """Write ``results.md``, ``results.csv`` and ``results.json`` into ``out_dir``; return their paths."""
    import csv
    import io

    from storage.atomic import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md = format_results_markdown(results, title)
    rows = results_rows(results)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    for r in rows:
        writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()})
    doc = {"title": title, "results": {m: r.to_dict() for m, r in results.items()}, **(dict(extra) if extra else {})}
    paths = {"md": out / "results.md", "csv": out / "results.csv", "json": out / "results.json"}
    atomic_write_text(paths["md"], md)
    atomic_write_text(paths["csv"], buf.getvalue())
    atomic_write_text(paths["json"], json.dumps(_nan_to_none(doc), indent=1, default=_json_default))
    return paths


def _nan_to_none(o: Any) -> Any:
    if isinstance(o, float) and math.isnan(o):
        return None
    if isinstance(o, dict):
        return {k: _nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_to_none(v) for v in o]
    return o

