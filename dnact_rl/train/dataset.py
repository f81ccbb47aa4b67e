"""What the training loop feeds on: the keyframe dataset with its point pool, the v_s cache and
SE(3) augmentation (per batch, and as augmented copies whose v_s is computed on the moved scene)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from dnact_rl import keys as K
from dnact_rl.agent import semantic_features
from dnact_rl.config import DNActConfig


# ----------------------------------------------------------------------------- v_s cache
def compute_semantic_features(dataset: TensorDictBase, encoder: nn.Module, cfg: DNActConfig, batch_size: int = 4,
                              progress: bool = False) -> TensorDict:
    """The v_s cache: frozen-encoder features at every keyframe sample's ``POINTS``.

    Args:
        dataset: TensorDict[K] with ``POINT_MAP, POINT_MASK, RGB`` (the full point cloud) and ``POINTS``.
        encoder: the frozen 3D encoder (``dnact_rl.pretrain.load_encoder``).
        cfg: configuration (``env.bounds``, ``voxel.resolution``).
        batch_size: observations voxelised and encoded at once.

    Returns:
        TensorDict[K] with ``SEMANTIC_FEATURES`` (K, N, D_s) float32.
    """
    missing = [k for k in (K.POINT_MAP, K.POINT_MASK, K.RGB, K.POINTS) if k not in dataset.keys()]
    if missing:
        raise KeyError(f"compute_semantic_features: the dataset lacks {missing}")
    module = semantic_features(cfg, encoder)
    module.eval()
    device = next(module.encoder.parameters()).device
    n = dataset.shape[0]
    out = []
    rows = range(0, n, batch_size)
    if progress:
        from tqdm.auto import tqdm

        rows = tqdm(rows, desc="v_s cache", unit="batch")
    for s in rows:
        b = dataset[s:s + batch_size].select(K.POINT_MAP, K.POINT_MASK, K.RGB, K.POINTS).to(device)
        out.append(module(b[K.POINT_MAP], b[K.POINT_MASK], b[K.RGB], b[K.POINTS]).float().cpu())
    return TensorDict({K.SEMANTIC_FEATURES: torch.cat(out)}, batch_size=[n])


# ----------------------------------------------------------------------------- point pool
def training_dataset(store_dir: str | Path, cfg: DNActConfig, language_encoder: Any, **kwargs: Any) -> TensorDict:
    """The keyframe dataset ``train_policy`` expects: ``train.point_pool × pointnext.num_points`` points
    per keyframe (see :func:`subsample_points`); ``kwargs`` go to ``build_keyframe_dataset``."""
    from dnact_rl.data.replay import build_keyframe_dataset

    pooled = cfg.replace(**{"pointnext.num_points": cfg.pointnext.num_points * cfg.train.point_pool})
    return build_keyframe_dataset(store_dir, pooled, language_encoder, **kwargs)


def with_point_views(dataset: TensorDictBase, cfg: DNActConfig, model: Any, chunk: int = 64) -> TensorDictBase:
    """``dataset`` with ``train.point_views`` fixed draws of ``pointnext.num_points`` points from every sample's
    point pool and the neighbour indices PointNeXt and the fusion decoder search on them, computed once.

    Adds ``POINT_VIEWS`` (R, V, N) (indices into the pool, int16 where the pool allows) and ``POINT_PLAN``, a nested
    TensorDict of batch size (R, V) (``model.point_encoder.pointnext.plan`` and ``model.fusion.plan`` of each
    view's points: they depend on the points and the config only, not on the weights). Drawn from a private RNG
    stream seeded by ``train.seed``, so the same config gives the same views. :func:`draw_views` picks one per step.
    """
    views_per_sample, n = int(cfg.train.point_views), int(cfg.pointnext.num_points)
    if views_per_sample < 1:
        raise ValueError(f"with_point_views needs train.point_views >= 1, got {views_per_sample}")
    points = dataset[K.POINTS]
    rows, pool = points.shape[0], points.shape[-2]
    if pool < n:
        raise ValueError(f"dataset POINTS has {pool} points per sample, fewer than pointnext.num_points={n}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(cfg.train.seed) + 15_485_863)
        views = torch.rand(rows, views_per_sample, pool).topk(n, dim=-1, largest=False, sorted=True).indices
    index_dtype = torch.int16 if pool <= torch.iinfo(torch.int16).max else torch.int32
    parts: dict[str, list[Tensor]] = {}
    for s in range(0, rows, chunk):
        v = views[s:s + chunk]  # (r, V, N)
        pts = points[s:s + chunk].unsqueeze(1).expand(-1, views_per_sample, -1, -1)
        pts = torch.gather(pts, 2, v.unsqueeze(-1).expand(*v.shape, 3)).reshape(-1, n, 3)
        plan = model.point_encoder.pointnext.plan(pts) | model.fusion.plan(pts)
        for name, t in plan.items():
            t = t.reshape(v.shape[0], views_per_sample, *t.shape[1:])
            parts.setdefault(name, []).append(t if t.is_floating_point() else t.to(index_dtype))
    out = dataset.clone(False)
    out[K.POINT_VIEWS] = views.to(index_dtype)
    out[K.POINT_PLAN] = TensorDict({name: torch.cat(ts) for name, ts in parts.items()}, batch_size=[rows, views_per_sample])
    return out


def draw_views(batch: TensorDictBase) -> TensorDictBase:
    """One of each sample's ``POINT_VIEWS`` (:func:`with_point_views`), drawn uniformly with the (checkpointed)
    global torch RNG: its ``POINTS``, ``POINT_RGB`` and cached ``SEMANTIC_FEATURES`` and its ``POINT_PLAN``
    (indices as int64), in place of the sample's pool and all of its views."""
    views = batch[K.POINT_VIEWS]
    b, count = views.shape[:2]
    rows = torch.arange(b)
    pick = torch.randint(count, (b,))
    idx = views[rows, pick].long()  # (B, N)
    out = _gather_points(batch, batch.exclude(K.POINT_VIEWS, K.POINT_PLAN), idx)
    plan = batch[K.POINT_PLAN]
    out.set(K.POINT_PLAN, TensorDict({name: (t[rows, pick] if t.is_floating_point() else t[rows, pick].long())
                                      for name, t in plan.items()}, batch_size=[b]))
    return out


def subsample_points(batch: TensorDictBase, num_points: int) -> TensorDictBase:
    """Draw ``num_points`` of each sample's stored point pool (``train.point_pool``), the same indices for
    ``POINTS``, ``POINT_RGB`` and the cached ``SEMANTIC_FEATURES``; uses the (checkpointed) global torch RNG."""
    pool = batch[K.POINTS].shape[-2]
    if pool == num_points:
        return batch
    if pool < num_points:
        raise ValueError(f"batch has {pool} points per sample, fewer than pointnext.num_points={num_points}")
    lead = batch[K.POINTS].shape[:-2]
    # the num_points smallest of uniform keys, ascending: argsort()[..., :num_points]'s indices (ties have probability 0)
    # by a partial sort, 2.7x faster at 512 of 2048
    idx = torch.rand(*lead, pool).topk(num_points, dim=-1, largest=False, sorted=True).indices
    return _gather_points(batch, batch.clone(False), idx)


def _gather_points(batch: TensorDictBase, out: TensorDictBase, idx: Tensor) -> TensorDictBase:
    """``out`` with ``batch``'s per-point keys (``POINTS``, ``POINT_RGB``, cached ``SEMANTIC_FEATURES``) at the points
    ``idx`` (..., N) of each sample's pool, the same indices for every key."""
    for key in (K.POINTS, K.POINT_RGB, K.SEMANTIC_FEATURES):
        if key in batch.keys():
            v = batch[key]
            out.set(key, torch.gather(v, -2, idx.unsqueeze(-1).expand(*idx.shape, v.shape[-1])))
    return out


# ----------------------------------------------------------------------------- augmentation
def augment_batch(batch: TensorDictBase, cfg: DNActConfig, max_tries: int = 10) -> TensorDictBase:
    """SE(3) augmentation: a random translation (±``train.augment_translation`` m per axis) and yaw
    (±``train.augment_yaw_deg``) about the vertical axis through the workspace centre.

    Applied consistently to ``POINTS, POINT_MAP`` (the full cloud, for the v_s recompute),
    the TCP pose in ``PROPRIO``, ``TARGET_TRANS``, ``TARGET_ROT`` and ``ACTION_SEQ``.
    Perturbations that would move the target outside the workspace are redrawn (up to
    ``max_tries``; a sample that never fits is left unchanged). Draws from the global RNG,
    so checkpointed RNG states make resumed runs exact. ``SEMANTIC_FEATURES`` are dropped: stale after
    the move, they are recomputed on the moved scene (by the network, or for :func:`augmented_copies`
    before the v_s cache).
    """
    from dnact_rl.actions import denormalize_action, normalize_action
    from dnact_rl.rotation import bins_to_quaternion, quaternion_to_bins
    from dnact_rl.geometry import matrix_to_quaternion, quaternion_to_matrix

    td = batch.clone(False)
    B = td.shape[0]
    bounds = torch.as_tensor(cfg.env.bounds, dtype=torch.float32)
    lo, hi = bounds[0], bounds[1]
    centre = (lo + hi) / 2
    centre = torch.stack([centre[0], centre[1], torch.tensor(0.0)])
    t_max, yaw_max = cfg.train.augment_translation, math.radians(cfg.train.augment_yaw_deg)
    target = td[K.TARGET_TRANS].float()
    shift = torch.zeros(B, 3)
    rot = torch.eye(3).expand(B, 3, 3).clone()
    pending = torch.ones(B, dtype=torch.bool)
    for _ in range(max_tries):
        s = (torch.rand(B, 3) * 2 - 1) * t_max
        a = (torch.rand(B) * 2 - 1) * yaw_max
        c, sn = torch.cos(a), torch.sin(a)
        r = torch.zeros(B, 3, 3)
        r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -sn, sn, c, 1.0
        moved = torch.einsum("bij,bj->bi", r, target - centre) + centre + s
        ok = pending & ((moved >= lo) & (moved <= hi)).all(-1)
        shift[ok], rot[ok] = s[ok], r[ok]
        pending &= ~ok
        if not bool(pending.any()):
            break

    def move(p: torch.Tensor) -> torch.Tensor:  # (B, ..., 3) world points
        flat = p.reshape(B, -1, 3).float()
        out = torch.einsum("bij,bnj->bni", rot, flat - centre) + centre + shift.unsqueeze(1)
        return out.reshape(p.shape).to(p.dtype)

    def turn(q: torch.Tensor) -> torch.Tensor:  # (B, ..., 4) wxyz
        m = quaternion_to_matrix(q.reshape(B, -1, 4).double())
        out = matrix_to_quaternion(rot.double().unsqueeze(1) @ m)
        return out.reshape(q.shape).to(q.dtype)

    td[K.POINTS] = move(td[K.POINTS])
    if K.POINT_MAP in td.keys():
        td[K.POINT_MAP] = move(td[K.POINT_MAP])
    td[K.TARGET_TRANS] = move(td[K.TARGET_TRANS].unsqueeze(1)).squeeze(1)
    q_target = bins_to_quaternion(td[K.TARGET_ROT].reshape(B, 3), cfg.policy.rotation_bins)
    td[K.TARGET_ROT] = quaternion_to_bins(turn(q_target.unsqueeze(1)).squeeze(1), cfg.policy.rotation_bins).reshape(td[K.TARGET_ROT].shape)
    prop = td[K.PROPRIO].clone()
    prop[:, :3] = move(prop[:, :3].unsqueeze(1)).squeeze(1)
    prop[:, 3:7] = turn(prop[:, 3:7].unsqueeze(1)).squeeze(1)
    td[K.PROPRIO] = prop
    if K.ACTION_SEQ in td.keys():
        seq = denormalize_action(td[K.ACTION_SEQ].float(), cfg.env.bounds)
        seq = torch.cat([move(seq[..., :3]), turn(seq[..., 3:7]), seq[..., 7:]], dim=-1)
        td[K.ACTION_SEQ] = normalize_action(seq, cfg.env.bounds).to(td[K.ACTION_SEQ].dtype)
    td.pop(K.SEMANTIC_FEATURES, None)
    return td


def augmented_copies(dataset: TensorDictBase, cfg: DNActConfig) -> TensorDictBase:
    """``dataset`` followed by ``train.augment_copies`` SE(3)-augmented copies of every row (:func:`augment_batch`).

    The copies move the full point cloud (``POINT_MAP``) with the points and targets, so the v_s
    computed afterwards from the moved scene matches the moved points — augmentation
    consistent with the cached v_s. Drawn from a private RNG stream seeded by ``train.seed``
    (the global RNG is left as it was), so the same config gives the same copies.
    """
    copies = int(cfg.train.augment_copies)
    if copies == 0:
        return dataset
    if K.POINT_MAP not in dataset.keys():
        raise KeyError("train.augment_copies > 0 needs the full point clouds (POINT_MAP) in the dataset "
                       "(build it with include_images=True)")
    if K.SEMANTIC_FEATURES in dataset.keys():
        raise ValueError("train.augment_copies > 0: augment the dataset before its v_s cache is computed, not after")
    base = dataset.to_tensordict() if hasattr(dataset, "to_tensordict") else dataset
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(cfg.train.seed) + 104_729)
        moved = [augment_batch(base, cfg) for _ in range(copies)]
    return torch.cat([base, *moved])
