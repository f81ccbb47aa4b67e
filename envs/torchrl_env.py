"""The task suite as a TorchRL env: one step = one keyframe action executed by the motion planner.

:class:`DNActEnv` wraps one :class:`envs.simulator.KeyframeSimulator` per task (created when a
task is first reset) and exposes them as one ``EnvBase`` with ``batch_size=[]``:

* **reset** — the task, variation and seed of the episode come from the reset TensorDict
  (``TASK_ID`` — index into ``envs.list_tasks()``; ``VARIATION``, -1 = let the seed decide;
  ``"seed"``), else from the constructor (``variation``; ``seed``: episode ``k`` gets
  ``seed + k``), else they are drawn from the env's generator (``set_seed``). With several
  tasks, a task is drawn uniformly per reset.
* **step** — ``ACTION`` ``(9,)`` ``(x, y, z, qw, qx, qy, qz, open, ignore_collisions)`` →
  ``("next", obs)``, ``("next", SUCCESS)``, ``("next", PLANNER_FAILED)``, ``("next", REWARD)``
  (1 on success), ``terminated`` on success or planner failure (an invalid action ends the
  episode, as in RLBench/PerAct), ``truncated`` after ``EnvConfig.max_keyframes`` keyframes.
* **observation** — ``RGB, DEPTH, INTRINSICS, EXTRINSICS, POINT_MAP, POINT_MASK, PROPRIO,
  LANG_EMB, TASK_ID, VARIATION, KEYFRAME_INDEX`` (:mod:`dnact_rl.keys`).

``TASK_ID`` is the suite index of the task (for a generalization variant: of the task it
generalises), so a policy trained on the suite sees the same ids at evaluation.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from dnact_rl import keys
from dnact_rl.config import EnvConfig
from envs.language import HashedBagOfWords

log = logging.getLogger(__name__)

SEED_KEY = "seed"
#: Key of the episode's env id (a string, non-tensor) — informative, not part of the specs.
TASK_NAME = "task"


class DNActEnv(EnvBase):
    """Keyframe-action TorchRL env over one or several suite tasks (see the module docstring).

    tasks: env ids (``envs.list_tasks()`` / ``envs.list_generalization_tasks()``); variation:
    fixed variation of every episode (None: decided by the seed); seed: seed of the first
    episode (then +1 per episode; None: drawn); config: ``EnvConfig``; language_encoder:
    ``Callable[[list[str]], Tensor (B, L)]`` for ``LANG_EMB`` — a policy's, e.g.
    ``dnact_rl.features.language.make_language_encoder(cfg.features)`` (the env sits below the feature
    extractors, so the caller injects it); None: :class:`envs.language.HashedBagOfWords`, a model-free
    stand-in no trained policy reads;
    terminate_on_planner_failure: end the episode when a
    keyframe cannot be planned (default True).
    """

    def __init__(self, tasks: Sequence[str], variation: int | None = None, seed: int | None = None,
                 config: EnvConfig | None = None, *, language_encoder: Callable[[list[str]], torch.Tensor] | None = None,
                 terminate_on_planner_failure: bool = True, env_kwargs: dict[str, Any] | None = None) -> None:
        from envs import check_tasks, list_tasks
        from envs.tasks import get_task_class

        super().__init__(device="cpu", batch_size=torch.Size([]))
        self.config = config if config is not None else EnvConfig()
        if not isinstance(self.config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig, got {type(self.config).__name__}")
        tasks = list(tasks)
        if not tasks:
            raise ValueError("expected at least one task id, got none")
        check_tasks(tasks)
        suite = list_tasks()
        self.tasks = tasks
        self.suite = suite
        self._classes = {t: get_task_class(t) for t in tasks}
        if variation is not None:
            for t in tasks:
                self._classes[t].SPEC.check_variation(variation)
        self.variation = variation
        self.base_seed = seed
        self.terminate_on_planner_failure = bool(terminate_on_planner_failure)
        self.env_kwargs = dict(env_kwargs or {})
        if language_encoder is None:
            language_encoder = HashedBagOfWords()
            log.info("LANG_EMB from %r, a model-free stand-in: pass language_encoder= the policy's encoder "
                     "(dnact_rl.features.language.make_language_encoder) to run a trained policy", language_encoder)
        if not callable(language_encoder):
            raise TypeError(f"language_encoder must map a list of instructions to (B, L) embeddings, got {language_encoder!r}")
        self._language_encoder = language_encoder
        self._lang_cache: dict[str, torch.Tensor] = {}
        self._sims: dict[str, Any] = {}
        self._sim = None
        self._task = None
        self._episode = 0
        self._rng = np.random.default_rng(seed)
        lang_dim = int(self._encode(self._classes[tasks[0]].instruction_for(0)).shape[-1])
        self._make_specs(lang_dim)

    # ------------------------------------------------------------------ helpers
    def task_id(self, task: str) -> int:
        """Suite index of a task (of the task a generalization variant generalises)."""
        spec = self._classes[task].SPEC if task in self._classes else None
        base = spec.generalization_of if spec is not None and spec.generalization_of else task
        return self.suite.index(base)

    def _encode(self, instruction: str) -> torch.Tensor:
        if instruction not in self._lang_cache:
            with torch.no_grad():
                emb = torch.as_tensor(self._language_encoder([instruction]), dtype=torch.float32)
            if emb.ndim != 2 or emb.shape[0] != 1:
                raise ValueError(f"language_encoder must return (B, L) for B instructions; got {tuple(emb.shape)} for 1")
            self._lang_cache[instruction] = emb[0].detach().cpu()
        return self._lang_cache[instruction]

    def simulator(self, task: str):
        """The :class:`KeyframeSimulator` of a task (created on first use)."""
        from envs.simulator import KeyframeSimulator

        if task not in self._sims:
            self._sims[task] = KeyframeSimulator(task, self.config, render=True, env_kwargs=self.env_kwargs)
        return self._sims[task]

    def _make_specs(self, lang_dim: int) -> None:
        c, s = len(self.config.camera_names), int(self.config.image_size)
        self.observation_spec = Composite(
            {
                keys.RGB: Bounded(0, 255, shape=(c, s, s, 3), dtype=torch.uint8),
                keys.DEPTH: Unbounded(shape=(c, s, s), dtype=torch.float32),
                keys.INTRINSICS: Unbounded(shape=(c, 3, 3), dtype=torch.float32),
                keys.EXTRINSICS: Unbounded(shape=(c, 4, 4), dtype=torch.float32),
                keys.POINT_MAP: Unbounded(shape=(c, s, s, 3), dtype=torch.float32),
                keys.POINT_MASK: Categorical(2, shape=(c, s, s), dtype=torch.bool),
                keys.PROPRIO: Unbounded(shape=(18,), dtype=torch.float32),
                keys.LANG_EMB: Unbounded(shape=(lang_dim,), dtype=torch.float32),
                keys.TASK_ID: Bounded(0, max(len(self.suite) - 1, 0), shape=(), dtype=torch.int64),
                keys.VARIATION: Unbounded(shape=(), dtype=torch.int64),
                keys.KEYFRAME_INDEX: Bounded(0, int(self.config.max_keyframes), shape=(), dtype=torch.int64),
                keys.SUCCESS: Categorical(2, shape=(1,), dtype=torch.bool),
                keys.PLANNER_FAILED: Categorical(2, shape=(1,), dtype=torch.bool),
            },
            shape=(),
        )
        lo, hi = (torch.tensor(b, dtype=torch.float32) for b in self.config.bounds)
        self.action_spec = Bounded(
            low=torch.cat([lo, -torch.ones(4), torch.zeros(2)]),
            high=torch.cat([hi, torch.ones(4), torch.ones(2)]),
            shape=(9,), dtype=torch.float32,
        )
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(1,), dtype=torch.bool) for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)},
            shape=(),
        )

    def _observation(self, obs: dict[str, Any], success: bool, failed: bool) -> TensorDict:
        sim = self._sim
        out = {k: torch.as_tensor(np.ascontiguousarray(obs[k])) for k in
               (keys.RGB, keys.DEPTH, keys.INTRINSICS, keys.EXTRINSICS, keys.POINT_MAP, keys.POINT_MASK, keys.PROPRIO)}
        out[keys.LANG_EMB] = self._encode(obs["instruction"]).clone()
        out[keys.TASK_ID] = torch.tensor(self.task_id(self._task), dtype=torch.int64)
        out[keys.VARIATION] = torch.tensor(sim.variation, dtype=torch.int64)
        out[keys.KEYFRAME_INDEX] = torch.tensor(min(sim.keyframe_index, self.config.max_keyframes), dtype=torch.int64)
        out[keys.SUCCESS] = torch.tensor([success])
        out[keys.PLANNER_FAILED] = torch.tensor([failed])
        return TensorDict(out, batch_size=[])

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        td = tensordict if tensordict is not None else TensorDict({}, batch_size=[])
        if keys.TASK_ID in td.keys():
            idx = int(td.get(keys.TASK_ID))
            if not 0 <= idx < len(self.suite) or self.suite[idx] not in self.tasks:
                raise KeyError(f"reset {keys.TASK_ID}={idx} is not one of this env's tasks "
                               f"{ {self.suite.index(t) if t in self.suite else None: t for t in self.tasks} }")
            task = self.suite[idx]
        else:
            task = self.tasks[int(self._rng.integers(len(self.tasks)))] if len(self.tasks) > 1 else self.tasks[0]
        variation = self.variation
        if keys.VARIATION in td.keys() and int(td.get(keys.VARIATION)) >= 0:
            variation = self._classes[task].SPEC.check_variation(int(td.get(keys.VARIATION)))
        if SEED_KEY in td.keys():
            seed = int(td.get(SEED_KEY))
        elif self.base_seed is not None:
            seed = self.base_seed + self._episode
        else:
            seed = int(self._rng.integers(2**31 - 1))
        self._episode += 1
        self._task = task
        self._sim = self.simulator(task)
        obs = self._sim.reset(seed=seed, variation=variation)
        out = self._observation(obs, False, False)
        false = torch.zeros(1, dtype=torch.bool)
        out.update({keys.DONE: false.clone(), keys.TERMINATED: false.clone(), keys.TRUNCATED: false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._sim is None:
            raise RuntimeError("reset the env before stepping it")
        action = tensordict.get(keys.ACTION).detach().cpu().numpy().astype(np.float64)
        result = self._sim.execute_keyframe(action)
        if result.planner_failed:
            log.info("%s keyframe %d: %s", self._task, self._sim.keyframe_index, result.error)
        obs = self._sim.observe()
        success = self._sim.success()
        failed = bool(result.planner_failed)
        terminated = success or (failed and self.terminate_on_planner_failure)
        truncated = (not terminated) and self._sim.keyframe_index >= self.config.max_keyframes
        out = self._observation(obs, success, failed)
        out.update({
            keys.REWARD: torch.tensor([1.0 if success else 0.0]),
            keys.DONE: torch.tensor([terminated or truncated]),
            keys.TERMINATED: torch.tensor([terminated]),
            keys.TRUNCATED: torch.tensor([truncated]),
        })
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        if seed is not None and self.base_seed is None:
            self._episode = 0

    def close(self, *, raise_if_closed: bool = True) -> None:
        for sim in self._sims.values():
            try:
                sim.close()
            except Exception:  # pragma: no cover — closing a half-built env
                pass
        self._sims.clear()
        try:
            super().close(raise_if_closed=raise_if_closed)
        except TypeError:  # older signature
            super().close()
