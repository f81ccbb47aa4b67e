"""Keyframe dataset and task-balanced TorchRL replay buffer for policy training.

:func:`build_keyframe_dataset` flattens a demo store into one TensorDict row per keyframe
sample (observation at frame 0 or at a keyframe, target = the next keyframe):

=====================  ===================  =======  ==============================================
key                    shape (per row)      dtype    meaning
=====================  ===================  =======  ==============================================
``POINTS``             (N, 3)               float32  world xyz of the N = cfg.pointnext.num_points
                                                     points sampled once per keyframe
``POINT_RGB``          (N, 3)               float32  their colours in [0, 1]
``PROPRIO``            (18,)                float32  see :mod:`dnact_rl.keys`
``LANG_EMB``           (L,)                 float32  ``language_encoder([instruction])``
``TASK_ID``            ()                   int64    index in ``envs.list_tasks()`` (see below)
``VARIATION``          ()                   int64
``KEYFRAME_INDEX``     ()                   int64    0 at reset
``ACTION``             (9,)                 float32  raw next-keyframe action
``TARGET_TRANS``       (3,)                 float32
``TARGET_ROT``         (3,)                 int64    72 bins per Euler axis
``TARGET_OPEN``        ()                   int64
``TARGET_COLLISION``   ()                   int64
``ACTION_SEQ``         (T, 9)               float32  next T keyframe actions, normalised, padded
``POINT_MAP``          (C, H, W, 3)         float32  for recomputing ``SEMANTIC_FEATURES`` (with
``POINT_MASK``         (C, H, W)            bool     augmentation) through the 3D encoder;
``RGB``                (C, H, W, 3)         uint8    dropped with ``include_images=False``
``episode_index``      ()                   int64    position of the episode in the sorted
                                                     ``DemoStore.episode_ids()`` used
=====================  ===================  =======  ==============================================

Points are sampled with :func:`dnact_rl.data.points.sample_points` and a generator seeded by
``point_seed(episode_id, keyframe_index, cfg.train.seed)``: the same keyframe always gets the same
points, so features of the frozen encoder at ``POINTS`` can be cached.

Task ids come from the episode files (the collector stores the index in ``envs.list_tasks()``);
episodes of envs outside the suite (``task_id = -1``, e.g. ManiSkill imports) get ids after the
largest known one, one per env id in sorted order.

:func:`make_replay_buffer` puts the dataset into a ``TensorDictReplayBuffer`` over
``LazyMemmapStorage`` (``cfg.train.buffer_storage = "memmap"``) or ``LazyTensorStorage``
(``"memory"``) with a :class:`TaskBalancedSampler`: every batch holds
``batch_size // num_tasks`` samples of each task, and the remaining ``batch_size % num_tasks``
go to distinct tasks drawn uniformly, so each task is equally likely in every batch whatever
the number of keyframes per task. Batches also carry the buffer's ``"index"`` key.
:func:`save_replay_buffer` / :func:`load_replay_buffer` write / read it with TorchRL's
``dumps`` / ``loads``.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import Sampler

from dnact_rl import keys
from dnact_rl.data.points import point_seed, sample_points
from dnact_rl.errors import UnknownTaskError

log = logging.getLogger(__name__)

__all__ = [
    "EPISODE_INDEX",
    "IMAGE_KEYS",
    "TaskBalancedSampler",
    "build_keyframe_dataset",
    "load_replay_buffer",
    "make_replay_buffer",
    "save_replay_buffer",
]

#: () int64 index of the sample's episode in the sorted episode ids of the store.
EPISODE_INDEX = "episode_index"
#: per-camera image keys kept for recomputing the encoder features (``include_images``)
IMAGE_KEYS = (keys.POINT_MAP, keys.POINT_MASK, keys.RGB)
_ROW_KEYS = (keys.PROPRIO, keys.TASK_ID, keys.VARIATION, keys.KEYFRAME_INDEX, keys.ACTION) + keys.TARGET_KEYS


def build_keyframe_dataset(
    store_dir: str | Path,
    cfg: Any,
    language_encoder: Callable[[list[str]], torch.Tensor],
    *,
    tasks: Sequence[str] | None = None,
    episode_ids: Sequence[str] | None = None,
    include_images: bool = True,
    out_dir: str | Path | None = None,
    progress: bool = False,
    skip_corrupt: bool = False,
) -> TensorDict:
    """One row per keyframe sample of the store at ``store_dir`` (keys in the module docstring).

    Args:
        cfg: a ``DNActConfig`` (uses ``pointnext.num_points``, ``demos.action_seq_len``,
            ``env.bounds``, ``train.seed``, ``policy.rotation_bins``, ``demos.tasks``).
        language_encoder: ``Callable[[list[str]], Tensor (B, L)]``.
        tasks: env ids to include (default ``cfg.demos.tasks``; empty = every env in the store).
        episode_ids: explicit episodes (overrides ``tasks``).
        include_images: keep ``POINT_MAP, POINT_MASK, RGB``.
        out_dir: write the dataset as a memory-mapped TensorDict there (for datasets larger
            than memory) instead of keeping it in RAM.
        skip_corrupt: leave out (with a warning) episodes whose file is corrupt instead of
            raising the store's ``DemoStoreError``.
    """
    from storage.demo_store import DemoStore, DemoStoreError

    store = DemoStore(store_dir)
    all_ids = store.episode_ids()
    if episode_ids is not None:
        unknown = sorted(set(episode_ids) - set(all_ids))
        if unknown:
            raise KeyError(f"episodes {unknown} are not in the demo store {store_dir}")
        ids = sorted(episode_ids)
    else:
        wanted = tuple(tasks) if tasks is not None else tuple(cfg.demos.tasks)
        ids = [e for e in all_ids if not wanted or e.split("/")[0] in wanted]
        if wanted:
            missing = sorted(set(wanted) - {e.split("/")[0] for e in ids})
            if missing:
                raise UnknownTaskError(f"no episodes of {missing} in the demo store {store_dir} (it has {sorted({e.split('/')[0] for e in all_ids})})")
    if not ids:
        raise ValueError(f"the demo store {store_dir} has no episodes to build a dataset from")
    episode_index = {eid: all_ids.index(eid) for eid in ids}

    if skip_corrupt:
        bad = store.verify(ids)
        for eid, err in bad.items():
            log.warning("leaving out episode %s: %s", eid, err)
        ids = [e for e in ids if e not in bad]
        if not ids:
            raise DemoStoreError(f"every selected episode of the demo store {store_dir} is corrupt")
    headers = {eid: store.read_header(eid) for eid in ids}
    task_of = _task_ids({eid: h["meta"] for eid, h in headers.items()})
    instructions = sorted({str(h["meta"]["instruction"]) for h in headers.values()})
    emb = language_encoder(instructions)
    if not isinstance(emb, torch.Tensor) or emb.ndim != 2 or emb.shape[0] != len(instructions):
        raise ValueError(f"language_encoder must return a (B, L) tensor for B = {len(instructions)} texts, got "
                         f"{getattr(emb, 'shape', type(emb).__name__)}")
    emb = emb.detach().to(torch.float32).cpu()
    lang = {t: emb[i] for i, t in enumerate(instructions)}
    total = sum(int(h["meta"]["num_keyframe_samples"]) for h in headers.values())

    n_points = int(cfg.pointnext.num_points)
    above_fraction, above_height = float(cfg.pointnext.above_table_fraction), float(cfg.pointnext.above_height)
    T = int(cfg.demos.action_seq_len)
    bounds = cfg.env.bounds
    seed = int(cfg.train.seed)
    num_bins = int(cfg.policy.rotation_bins)
    data: TensorDict | None = None
    row = 0
    it = ids
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(ids, desc="keyframe dataset", unit="episode")
    for eid in it:
        ep = store.load_episode(eid, bounds=bounds, action_seq_len=T, num_bins=num_bins)
        kf = ep.keyframes
        seeds = [point_seed(eid, int(j), seed) for j in kf[keys.KEYFRAME_INDEX]]
        K = kf.batch_size[0]
        pts, cols = [], []
        for j in range(K):
            g = torch.Generator().manual_seed(seeds[j])
            try:
                p, c = sample_points(kf[keys.POINT_MAP][j], kf[keys.POINT_MASK][j], kf[keys.RGB][j], n_points, g,
                                     above_fraction, above_height)
            except ValueError as e:
                raise ValueError(f"episode {eid} sample {j}: {e}") from e
            pts.append(p)
            cols.append(c)
        rows = {k: kf[k] for k in _ROW_KEYS}
        rows[keys.TASK_ID] = torch.full((K,), task_of[eid], dtype=torch.int64)
        rows[keys.POINTS] = torch.stack(pts)
        rows[keys.POINT_RGB] = torch.stack(cols)
        rows[keys.LANG_EMB] = lang[str(ep.meta["instruction"])].expand(K, -1).clone()
        rows[EPISODE_INDEX] = torch.full((K,), episode_index[eid], dtype=torch.int64)
        if include_images:
            for k in IMAGE_KEYS:
                rows[k] = kf[k]
        chunk = TensorDict(rows, batch_size=[K])
        if data is None:
            data = _allocate(chunk, total, out_dir)
        else:
            _check_like(data, chunk, eid)
        data[row: row + K] = chunk
        row += K
    assert data is not None and row == total, (row, total)
    return data


def _allocate(like: TensorDict, n: int, out_dir: str | Path | None) -> TensorDict:
    empty = TensorDict({k: torch.zeros((n, *v.shape[1:]), dtype=v.dtype) for k, v in like.items()}, batch_size=[n])
    if out_dir is None:
        return empty
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"dataset folder {out} is not empty")
    return empty.memmap_(prefix=str(out))


def _check_like(data: TensorDict, chunk: TensorDict, eid: str) -> None:
    for k, v in chunk.items():
        want = data.get(k)
        if tuple(v.shape[1:]) != tuple(want.shape[1:]) or v.dtype != want.dtype:
            raise ValueError(f"episode {eid}: {k} has per-row shape {tuple(v.shape[1:])} {v.dtype}, the dataset has "
                             f"{tuple(want.shape[1:])} {want.dtype} (episodes recorded with different cameras / image sizes?)")


def _task_ids(metas: dict[str, dict[str, Any]]) -> dict[str, int]:
    known = {eid: int(m.get("task_id", -1)) for eid, m in metas.items()}
    outside = sorted({m["env_id"] for eid, m in metas.items() if known[eid] < 0})
    base = max([v for v in known.values() if v >= 0], default=-1) + 1
    extra = {env_id: base + i for i, env_id in enumerate(outside)}
    if extra:
        log.info("envs outside the task suite get task ids %s", extra)
    return {eid: (known[eid] if known[eid] >= 0 else extra[metas[eid]["env_id"]]) for eid in metas}


# ----------------------------------------------------------------------------- sampler
class TaskBalancedSampler(Sampler):
    """Samples every task equally often per batch, uniformly (with replacement) within a task.

    ``task_ids`` ``(n,)`` int64 is the task of each storage row (the dataset's ``TASK_ID``); when
    the storage grows beyond it, the missing ids are read from the storage's ``TASK_ID`` column.
    """

    def __init__(self, task_ids: torch.Tensor | Sequence[int] | None = None) -> None:
        self._task_ids = torch.as_tensor(task_ids, dtype=torch.int64) if task_ids is not None else torch.zeros(0, dtype=torch.int64)
        if self._task_ids.ndim != 1:
            raise ValueError(f"expected task_ids of shape (n,), got {tuple(self._task_ids.shape)}")
        self._groups: list[torch.Tensor] | None = None

    @property
    def task_ids(self) -> torch.Tensor:
        return self._task_ids

    def _refresh(self, storage) -> None:
        n = len(storage)
        if self._task_ids.numel() < n:
            col = storage._storage.get(keys.TASK_ID)  # noqa: SLF001 - only the id column, not whole rows
            self._task_ids = torch.as_tensor(col[:n]).to(torch.int64).reshape(n).clone()
            self._groups = None
        if self._groups is None or sum(int(g.numel()) for g in self._groups) != n:
            ids = self._task_ids[:n]
            self._groups = [torch.nonzero(ids == t).squeeze(1) for t in torch.unique(ids)]

    def sample(self, storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if len(storage) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer")
        self._refresh(storage)
        groups = self._groups
        M = len(groups)
        q, r = divmod(int(batch_size), M)
        counts = torch.full((M,), q, dtype=torch.int64)
        if r:
            counts[torch.randperm(M, generator=self._rng)[:r]] += 1
        parts = [g[torch.randint(g.numel(), (int(c),), generator=self._rng)] for g, c in zip(groups, counts) if c > 0]
        index = torch.cat(parts)
        return index[torch.randperm(index.numel(), generator=self._rng)], {}

    def _empty(self) -> None:
        self._task_ids = torch.zeros(0, dtype=torch.int64)
        self._groups = None

    def state_dict(self) -> dict[str, Any]:
        return {"task_ids": self._task_ids.clone()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self._task_ids = torch.as_tensor(state_dict["task_ids"], dtype=torch.int64)
        self._groups = None

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        (path / "task_balanced_sampler.json").write_text(json.dumps({"task_ids": self._task_ids.tolist()}))

    def loads(self, path) -> None:
        f = Path(path) / "task_balanced_sampler.json"
        try:
            self._task_ids = torch.tensor(json.loads(f.read_text())["task_ids"], dtype=torch.int64)
        except (OSError, KeyError, json.JSONDecodeError) as e:
            raise RuntimeError(f"replay buffer sampler state {f} is missing or corrupt: {e}") from e
        self._groups = None

    def __repr__(self) -> str:
        n_tasks = int(torch.unique(self._task_ids).numel()) if self._task_ids.numel() else 0
        return f"{type(self).__name__}(rows={self._task_ids.numel()}, tasks={n_tasks})"


# ----------------------------------------------------------------------------- buffer
def _storage(cfg: Any, size: int, path: str | Path | None):
    kind = cfg.train.buffer_storage
    if kind == "memmap":
        return LazyMemmapStorage(size, scratch_dir=None if path is None else str(Path(path) / "scratch"), existsok=True)
    if kind == "memory":
        return LazyTensorStorage(size)
    raise ValueError(f"train.buffer_storage must be 'memmap' or 'memory', got {kind!r}")


def make_replay_buffer(dataset: TensorDict, cfg: Any, path: str | Path | None = None, seed: int | None = None) -> TensorDictReplayBuffer:
    """A task-balanced ``TensorDictReplayBuffer`` holding ``dataset``, batch size ``cfg.train.batch_size``.

    ``path`` is where a memmap storage keeps its files (default: a temporary folder); ``seed``
    (default ``cfg.train.seed``) seeds the buffer's sampling generator.
    """
    if not isinstance(dataset, TensorDict) or dataset.batch_dims != 1:
        raise ValueError(f"expected a TensorDict of keyframe samples with one batch dim, got {type(dataset).__name__}"
                         f"{'' if not isinstance(dataset, TensorDict) else ' of batch size ' + str(tuple(dataset.batch_size))}")
    if keys.TASK_ID not in dataset.keys():
        raise KeyError(f"the dataset has no {keys.TASK_ID!r} column (keys: {sorted(dataset.keys())})")
    n = dataset.batch_size[0]
    if n == 0:
        raise ValueError("cannot make a replay buffer from an empty dataset")
    gen = torch.Generator().manual_seed(int(cfg.train.seed if seed is None else seed))
    rb = TensorDictReplayBuffer(
        storage=_storage(cfg, n, path),
        sampler=TaskBalancedSampler(dataset.get(keys.TASK_ID)),
        batch_size=int(cfg.train.batch_size),
        generator=gen,
    )
    rb.extend(dataset)
    return rb


def save_replay_buffer(rb: TensorDictReplayBuffer, path: str | Path) -> Path:
    """``rb.dumps(path)`` (storage, sampler, writer, RNG state)."""
    path = Path(path)
    rb.dumps(path)
    return path


def load_replay_buffer(path: str | Path, cfg: Any) -> TensorDictReplayBuffer:
    """A replay buffer restored from :func:`save_replay_buffer`'s folder."""
    path = Path(path)
    meta = path / "buffer_metadata.json"
    if not meta.is_file():
        raise FileNotFoundError(f"{path} is not a saved replay buffer (no {meta.name})")
    # the storage size is in the saved storage metadata; a lazy storage of size 1 grows on load
    size = _saved_size(path)
    rb = TensorDictReplayBuffer(storage=_storage(cfg, size, None), sampler=TaskBalancedSampler(), batch_size=int(cfg.train.batch_size))
    rb.loads(path)
    return rb


def _saved_size(path: Path) -> int:
    f = path / "sampler" / "task_balanced_sampler.json"
    try:
        return max(1, len(json.loads(f.read_text())["task_ids"]))
    except (OSError, KeyError, json.JSONDecodeError) as e:
        raise RuntimeError(f"replay buffer at {path}: sampler state {f} is missing or corrupt: {e}") from e

