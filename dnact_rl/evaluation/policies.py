"""Policies the protocol plays besides a trained one, and the per-episode seeding of any policy.

* :class:`OraclePolicy`: the task's scripted expert (expects ~100 %): the protocol's sanity check.
* :class:`RandomKeyframePolicy`: uniformly random keyframes, the chance level.
* :class:`SeededPolicy`: seeds a policy's randomness with the episode's env seed, so an
  evaluation is a deterministic function of (policy, config, tasks, seeds).
* :func:`load_actor`: a checkpoint folder (or ``"oracle"`` / ``"random"``) as the actor to roll out,
  optionally under inference-only config overrides.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from dnact_rl import keys
from dnact_rl.config import DNActConfig
from dnact_rl.evaluation.results import EpisodeSpec, EvaluationError

#: Names :func:`load_actor` accepts instead of a checkpoint folder.
REFERENCE_POLICIES = ("oracle", "random")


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


def private_generators(policy: Any) -> list[torch.Generator]:
    """The ``generator`` attributes (``torch.Generator``) of the policy's submodules (point/DDPM samplers)."""
    mods = policy.modules() if isinstance(policy, torch.nn.Module) else [policy]
    gens = []
    for m in mods:
        g = getattr(m, "generator", None)
        if isinstance(g, torch.Generator) and all(g is not h for h in gens):
            gens.append(g)
    return gens


class SeededPolicy(TensorDictModuleBase):
    """Seeds the policy's randomness with the episode's env seed before its first call in the episode.

    The global torch RNG and every private ``generator`` of the policy's submodules (the point
    sampler's, the DDPM sampler's) are reseeded at each call with ``KEYFRAME_INDEX == 0`` (the
    collector may probe the policy once on the first reset), so an episode's policy randomness
    depends on its env seed only, not on the episodes played before it.
    """

    def __init__(self, policy: TensorDictModuleBase, specs: Sequence[EpisodeSpec]) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(dict.fromkeys([*getattr(policy, "in_keys", []), keys.EVAL_EPISODE, keys.KEYFRAME_INDEX]))
        self.out_keys = list(getattr(policy, "out_keys", [keys.ACTION]))
        self.seeds = [s.env_seed for s in specs]
        self.generators = private_generators(policy)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if keys.EVAL_EPISODE in tensordict.keys() and keys.KEYFRAME_INDEX in tensordict.keys():
            if int(tensordict.get(keys.KEYFRAME_INDEX).reshape(-1)[0]) == 0:
                seed = self.seeds[int(tensordict.get(keys.EVAL_EPISODE).reshape(-1)[0])]
                torch.manual_seed(seed)
                for i, g in enumerate(self.generators):
                    g.manual_seed(seed * 1009 + i)
        return self.policy(tensordict)


def load_actor(source: str | Path, cfg: DNActConfig, inference_overrides: Mapping[str, Any] | None = None
               ) -> TensorDictModuleBase:
    """The actor an evaluation unit rolls out.

    ``source``: a checkpoint folder (``train.load_policy``), or ``"oracle"`` / ``"random"``
    (:data:`REFERENCE_POLICIES`, built for ``cfg``). ``inference_overrides``: config overrides that
    change only how the trained weights act (e.g. ``variant.actions_from_diffusion``): the
    checkpoint's model re-wrapped by ``make_actor`` under its config plus those overrides.
    """
    if str(source) == "oracle":
        return OraclePolicy()
    if str(source) == "random":
        return RandomKeyframePolicy(cfg.env.bounds)
    from dnact_rl.train import load_model, load_policy

    if not inference_overrides:
        actor, _ = load_policy(Path(source))
        return actor
    from dnact_rl.agent import make_actor

    model, encoder, ck_cfg = load_model(Path(source))
    actor = make_actor(ck_cfg.replace(**dict(inference_overrides)), encoder=encoder, model=model)
    actor.eval()
    return actor
