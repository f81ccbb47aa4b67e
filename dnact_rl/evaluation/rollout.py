"""Rollouts: a policy played keyframe by keyframe in one task's env through a TorchRL ``Collector``.

One env per task (``envs.make_env``), one ``Collector`` per task (``trajs_per_batch=1``: each
batch is one complete episode of at most :func:`~dnact_rl.evaluation.protocol.keyframe_budget`
keyframe actions). Which episode a reset starts is decided by :class:`EpisodeScheduleTransform`,
which writes the episode's ``"seed"`` and ``VARIATION`` into the reset TensorDict and stamps each
trajectory with its schedule index. Planner failures (``("next", PLANNER_FAILED)``) are tallied
and an episode without ``("next", SUCCESS)`` counts as a failure, whatever the reason. The
policy's own randomness is seeded with the env seed (:class:`~dnact_rl.evaluation.policies.SeededPolicy`).
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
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
from dnact_rl.evaluation.policies import SeededPolicy
from dnact_rl.evaluation.protocol import default_tasks, episode_schedule, keyframe_budget
from dnact_rl.evaluation.report import save_frame_strip, save_gif
from dnact_rl.evaluation.results import EpisodeOutcome, EpisodeSpec, EvalResult, EvaluationError

log = logging.getLogger(__name__)

#: A factory for one task's evaluation env: ``task -> EnvBase`` (reset reads ``"seed"`` and ``VARIATION``).
EnvFactory = Callable[[str], Any]
#: Reset-TensorDict key the suite env reads the episode seed from (``envs.torchrl_env.SEED_KEY``).
RESET_SEED_KEY = "seed"


class EpisodeScheduleTransform(Transform):
    """Plays a fixed list of episodes: each reset asks the env for the next (seed, variation).

    Writes ``"seed"`` and ``VARIATION`` into the reset TensorDict (read by the suite env,
    see ``envs.torchrl_env``) and stamps every observation with ``keys.EVAL_EPISODE``, the index
    of the episode being played, so trajectories map to their schedule entries exactly.
    Resets past the end of the schedule replay its last episode.
    """

    def __init__(self, specs: Sequence[EpisodeSpec]) -> None:
        super().__init__(in_keys=[], out_keys=[keys.EVAL_EPISODE])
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
        td.set(keys.EVAL_EPISODE, torch.tensor(self.current, dtype=torch.int64))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._stamp(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._stamp(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        observation_spec[keys.EVAL_EPISODE] = Unbounded(shape=(), dtype=torch.int64)
        return observation_spec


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
    from torchrl import set_auto_unwrap_transformed_env
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    specs = list(specs)
    if hasattr(policy, "bind_env"):
        policy.bind_env(env)
    wrapped_env = TransformedEnv(env, EpisodeScheduleTransform(specs))
    seeded = SeededPolicy(policy, specs)
    generator_states = [g.get_state() for g in seeded.generators]
    collector = None
    with torch.random.fork_rng(devices=[]), set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        try:
            # the collector adds its step counter as a TransformedEnv around ours: say explicitly that it flattens
            # the two (torchrl's current default, which it warns about when left implicit)
            with set_auto_unwrap_transformed_env(True):
                collector = Collector(wrapped_env, seeded, frames_per_batch=1, total_frames=-1, trajs_per_batch=1,
                                      traj_format="cat", max_frames_per_traj=max_keyframes,
                                      exploration_type=ExplorationType.DETERMINISTIC, auto_register_policy_transforms=False)
            t0 = time.perf_counter()
            done: set[int] = set()
            for traj in collector:
                traj = traj.reshape(-1)
                index = int(traj.get(keys.EVAL_EPISODE)[0])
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
#: function of their seeds (docs/experiments.md). Processes (Prefect's process runner, Dask, Ray)
#: still evaluate in parallel.
_ROLLOUT_LOCK = threading.Lock()


def evaluate_policy(actor: TensorDictModuleBase, cfg: DNActConfig, tasks: Sequence[str] | None = None,
                    split: str = "test", logger: Any = None, *, seeds: Sequence[int] | None = None,
                    episodes: int | None = None, env_factory: EnvFactory | None = None,
                    num_variations: Callable[[str], int] | Mapping[str, int] | None = None,
                    language_encoder: Callable[[list[str]], torch.Tensor] | None = None,
                    checkpoint: str | Path | None = None, step: int | None = None, metric_prefix: str = "",
                    frames_dir: str | Path | None = None, progress: bool = False,
                    episode_range: tuple[int, int] | None = None) -> EvalResult:
    """Roll ``actor`` out on every episode of :func:`episode_schedule` and collect the outcomes.

    Args:
        actor: TorchRL policy (observation TensorDict → ``ACTION`` (9,)); a ``bind_env(env)``
            method, if present, is called with each task's env (see :class:`OraclePolicy`).
        tasks: env ids (default :func:`default_tasks`).
        split: ``"test"`` (``eval.seed_base``) or ``"validation"`` (``eval.validation_seed_base``).
        seeds / episodes: override ``cfg.eval.seeds`` / the split's episodes per task.
        episode_range: ``(start, stop)``: play only these episode indices of each task and seed (an
            evaluation unit's share; :meth:`EvalResult.merge` joins the shares).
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
    schedule = episode_schedule(cfg, tasks, split, seeds, episodes, num_variations, episode_range)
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
