"""The diagnostic's samples: which episodes of a demo store, their keyframe samples with the candidate
targets of every variation, and the instruction swap."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict

from dnact_rl import keys as K
from dnact_rl.diagnose.metrics import CANDIDATE_TRANS
from dnact_rl.errors import DNActError


class DiagnoseError(DNActError, ValueError):
    """Bad input to the diagnostic (unknown task, empty store, ...); the message names the value."""


# ----------------------------------------------------------------------------- data
@dataclass
class DiagnosticSet:
    """Keyframe samples of one split with their candidates.

    ``data``: TensorDict[N] of :func:`dnact_rl.data.replay.build_keyframe_dataset` plus
    :data:`CANDIDATE_TRANS` ``(N, V_max, 3)``; ``tasks``: the env id of each sample;
    ``simulated``: episodes whose candidates were recomputed through the simulator.
    """

    data: TensorDict
    tasks: list[str]
    simulated: list[str] = field(default_factory=list)


def _store_envs(store: Any) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for eid in store.episode_ids():
        out.setdefault(eid.split("/")[0], []).append(eid)
    return out


def select_episodes(store_dir: str | Path, cfg: Any, tasks: Sequence[str] | None = None,
                    max_episodes: int | None = None) -> list[str]:
    """The episodes of a demo store the diagnostic reads, checked readable (sorted ids).

    ``tasks`` default to ``cfg.demos.tasks`` found in the store, else every env in it; a task the
    store lacks is a :class:`DiagnoseError`, a corrupt episode the store's ``DemoStoreError``.
    ``max_episodes``: at most this many per task, the first by seed (None = all).
    """
    from storage.demo_store import DemoStore, DemoStoreError

    store_dir = Path(store_dir)
    if not store_dir.is_dir():
        raise DiagnoseError(f"demo store folder {store_dir} does not exist")
    store = DemoStore(store_dir)
    by_env = _store_envs(store)
    if not by_env:
        raise DiagnoseError(f"the demo store {store_dir} has no episodes")
    if tasks:
        missing = [t for t in tasks if t not in by_env]
        if missing:
            raise DiagnoseError(f"task(s) {missing} have no episodes in the demo store {store_dir} (it has {sorted(by_env)})")
        wanted = list(tasks)
    else:
        wanted = [t for t in cfg.demos.tasks if t in by_env] or sorted(by_env)
    if max_episodes is not None and max_episodes < 1:
        raise DiagnoseError(f"max_episodes must be >= 1 (or None for all), got {max_episodes}")
    ids = sorted(e for t in wanted for e in (by_env[t] if max_episodes is None else by_env[t][:max_episodes]))
    bad = store.verify(ids)
    if bad:
        raise DemoStoreError(next(iter(bad.values())) + (f" (and {len(bad) - 1} more corrupt episode(s))" if len(bad) > 1 else ""))
    return ids


def diagnostic_set(store_dir: str | Path, cfg: Any, language_encoder: Callable[[list[str]], torch.Tensor],
                   tasks: Sequence[str] | None = None, max_episodes: int | None = None, simulate: bool = True,
                   episode_ids: Sequence[str] | None = None) -> DiagnosticSet:
    """The keyframe samples of a demo store with their candidate targets.

    Args:
        store_dir: a demo store folder.
        cfg: the checkpoint's ``DNActConfig`` (points, bounds, bins, ``env`` for the simulator).
        tasks, max_episodes: which episodes (:func:`select_episodes`), unless ``episode_ids`` names them.
        simulate: recompute missing candidates through the simulator (suite tasks only); without
            it (or outside the suite) a sample's only candidate is its own target.
    """
    from dnact_rl.data.collect import CANDIDATES_EXTRA
    from dnact_rl.data.replay import build_keyframe_dataset
    from storage.demo_store import DemoStore

    store_dir = Path(store_dir)
    ids = sorted(episode_ids) if episode_ids is not None else select_episodes(store_dir, cfg, tasks, max_episodes)
    store = DemoStore(store_dir)
    data = build_keyframe_dataset(store_dir, cfg, language_encoder, episode_ids=ids, include_images=True)

    per_episode: list[np.ndarray] = []
    need_sim: dict[str, list[int]] = {}
    metas: list[dict[str, Any]] = []
    raws: list[dict[str, torch.Tensor]] = []
    for i, eid in enumerate(ids):
        header, tensors = store.load_raw(eid, verify=False)  # verified by build_keyframe_dataset
        metas.append(header["meta"])
        raws.append(tensors)
        c = tensors.get(f"extra.{CANDIDATES_EXTRA}")
        per_episode.append(c.numpy().astype(np.float32) if c is not None else None)
        if c is None:
            need_sim.setdefault(eid.split("/")[0], []).append(i)
    simulated = []
    for env_id, idx in need_sim.items():
        got = simulate_candidates(env_id, [metas[i] for i in idx], [raws[i] for i in idx], cfg) if simulate else None
        for n, i in enumerate(idx):
            if got is not None:
                per_episode[i] = got[n]
                simulated.append(ids[i])
            else:
                K_i = int(raws[i][f"keyframes.{K.ACTION}"].shape[0])
                per_episode[i] = np.full((K_i, int(metas[i]["variation"]) + 1, 3), np.nan, np.float32)
    V = max(c.shape[1] for c in per_episode)
    cand = np.full((data.shape[0], V, 3), np.nan, np.float32)
    row = 0
    for c in per_episode:
        cand[row: row + c.shape[0], : c.shape[1]] = c
        row += c.shape[0]
    if row != data.shape[0]:
        raise DiagnoseError(f"candidates cover {row} keyframe samples, the dataset has {data.shape[0]} (store {store_dir} changed?)")
    cand_t = torch.from_numpy(cand)
    own = data[K.VARIATION].to(torch.int64)
    if int(own.max()) >= V:
        cand_t = torch.cat([cand_t, torch.full((cand_t.shape[0], int(own.max()) + 1 - V, 3), float("nan"))], dim=1)
    cand_t[torch.arange(cand_t.shape[0]), own] = data[K.TARGET_TRANS].float()  # the own candidate is the stored target
    data.set(CANDIDATE_TRANS, cand_t)
    env_of = [eid.split("/")[0] for eid, c in zip(ids, per_episode) for _ in range(c.shape[0])]
    return DiagnosticSet(data, env_of, simulated)


def simulate_candidates(env_id: str, metas: list[dict[str, Any]], raws: list[dict[str, torch.Tensor]], cfg: Any) -> list[np.ndarray] | None:
    """:func:`expert_candidates` of stored episodes of a suite task, replayed from their sim states (None outside the suite)."""
    import envs
    from dnact_rl.data.collect import expert_candidates

    try:
        spec = envs.task_spec(env_id)
    except KeyError:
        return None
    from envs.simulator import KeyframeSimulator

    sim = KeyframeSimulator(env_id, cfg.env, render=False)
    try:
        out = []
        for meta, t in zip(metas, raws):
            sim.reset(seed=int(meta["seed"]), variation=int(meta["variation"]))
            frames = t["keyframes.frame"].numpy().astype(np.int64)
            out.append(expert_candidates(sim, t["steps.state"].numpy()[frames], spec.num_variations))
        return out
    finally:
        sim.close()


def language_keys(data: TensorDict) -> list[str]:
    """Instruction-derived keys of a dataset: every :mod:`dnact_rl.keys` constant named ``LANG_*`` that it holds."""
    names = [v for n, v in vars(K).items() if n.startswith("LANG") and isinstance(v, str)]
    return [k for k in names if k in data.keys()]


def swap_variations(data: TensorDict, tasks: Sequence[str], donors: TensorDict | None = None,
                    donor_tasks: Sequence[str] | None = None) -> tuple[torch.Tensor, TensorDict]:
    """The instruction swap: variation ``(v + 1) mod V`` of each sample, and its instruction-derived keys.

    ``V`` counts the variations with a candidate (:data:`CANDIDATE_TRANS`); the keys come from a
    sample of the same task with that variation, in ``data`` or else in ``donors``. Returns
    ``(swapped (N,) int64, -1 where no swap; TensorDict[N] of the language keys to use)``.
    """
    lk = language_keys(data)
    if not lk:
        raise DiagnoseError(f"the dataset has no instruction keys (LANG_*); it has {sorted(data.keys())}")
    pools = [(data, list(tasks))] + ([(donors, list(donor_tasks or []))] if donors is not None else [])
    table: dict[tuple[str, int], TensorDict] = {}
    for pool, names in pools:
        var = pool[K.VARIATION].reshape(-1).tolist()
        for i, (t, v) in enumerate(zip(names, var)):
            table.setdefault((t, int(v)), pool[i].select(*lk))
    n = data.shape[0]
    cand = data[CANDIDATE_TRANS]
    has = torch.isfinite(cand).all(-1)  # (N, V)
    swapped = torch.full((n,), -1, dtype=torch.int64)
    lang = data.select(*lk).clone()
    var = data[K.VARIATION].reshape(-1).tolist()
    for i in range(n):
        avail = [v for v in range(cand.shape[1]) if bool(has[i, v])]
        if len(avail) < 2 or var[i] not in avail:
            continue
        j = avail[(avail.index(var[i]) + 1) % len(avail)]
        donor = table.get((tasks[i], j))
        if donor is None:
            continue
        swapped[i] = j
        lang[i] = donor
    return swapped, lang
