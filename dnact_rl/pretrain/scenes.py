"""The pretraining's data: :class:`SceneViews` (one keyframe), its voxels and rays, the keyframes
of a demo store with their cached 2D features, the held-out split and the feature statistics."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor

from dnact_rl.config import DNActConfig
from dnact_rl.data.voxelize import voxelize_observation
from dnact_rl.modules.nerf import camera_rays


# ----------------------------------------------------------------------------- data
@dataclass
class SceneViews:
    """One keyframe: its point cloud (voxel input) and its supervision views.

    Shapes: ``C`` cameras of ``H × W`` pixels, 2D features of size ``D × H_f × W_f``
    (any ``H_f × W_f``; pixels are mapped to feature cells by scaling).
    """

    rgb: Tensor  # (C, H, W, 3) uint8
    depth: Tensor  # (C, H, W) float camera-z depth in metres
    intrinsics: Tensor  # (C, 3, 3)
    extrinsics: Tensor  # (C, 4, 4) camera-to-world, OpenCV
    point_map: Tensor  # (C, H, W, 3) world xyz
    point_mask: Tensor  # (C, H, W) bool
    features: Tensor  # (C, D, H_f, W_f) float16/float32 2D foundation-model features
    name: str = ""
    group: str = ""  # scenes of one group (an episode) go to the same split

    def __post_init__(self) -> None:
        C, H, W = self.depth.shape[-3:] if self.depth.dim() == 3 else (None, None, None)
        if C is None:
            raise ValueError(f"scene {self.name!r}: expected depth of shape (C, H, W), got {tuple(self.depth.shape)}")
        checks = {"rgb": (self.rgb, (C, H, W, 3)), "intrinsics": (self.intrinsics, (C, 3, 3)),
                  "extrinsics": (self.extrinsics, (C, 4, 4)), "point_map": (self.point_map, (C, H, W, 3)),
                  "point_mask": (self.point_mask, (C, H, W))}
        for key, (t, shape) in checks.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"scene {self.name!r}: expected {key} of shape {shape}, got {tuple(t.shape)}")
        if self.features.dim() != 4 or self.features.shape[0] != C:
            raise ValueError(f"scene {self.name!r}: expected features of shape ({C}, D, H_f, W_f), got {tuple(self.features.shape)}")

    @property
    def feature_dim(self) -> int:
        return int(self.features.shape[1])


def scene_voxels(scene: SceneViews, cfg: DNActConfig) -> Tensor:
    """(1, 10, R, R, R) voxel grid of the keyframe's fused point cloud."""
    return voxelize_observation(scene.point_map, scene.point_mask, scene.rgb, cfg.env.bounds, cfg.voxel.resolution).unsqueeze(0)


def scene_rays(scene: SceneViews, num_rays: int | None, generator: torch.Generator | None = None,
               cameras: Sequence[int] | None = None) -> dict[str, Tensor]:
    """Rays through valid pixels of the scene's cameras with their targets.

    ``num_rays`` random valid pixels (with replacement), or every valid pixel if None.
    Returns (N, ·) tensors ``origin, direction, rgb ∈ [0,1], feature, depth`` and the pixel
    index ``(camera, row, col)``.
    """
    mask = scene.point_mask.to(torch.bool)
    if cameras is not None:
        keep = torch.zeros_like(mask)
        keep[list(cameras)] = True
        mask = mask & keep
    valid = mask.reshape(-1).nonzero().squeeze(-1)
    if valid.numel() == 0:
        raise ValueError(f"scene {scene.name!r} has no valid pixel (point_mask is all False)")
    if num_rays is not None:
        valid = valid[torch.randint(valid.numel(), (num_rays,), generator=generator)]
    C, H, W = mask.shape
    cam, rem = valid // (H * W), valid % (H * W)
    row, col = rem // W, rem % W
    pixels = torch.stack([col.to(torch.float32) + 0.5, row.to(torch.float32) + 0.5], dim=-1)
    origin, direction = camera_rays(scene.intrinsics[cam], scene.extrinsics[cam], pixels.unsqueeze(-2))
    Hf, Wf = scene.features.shape[-2:]
    rf = (row * Hf) // H
    cf = (col * Wf) // W
    feature = scene.features[cam, :, rf, cf].to(torch.float32)  # (N, D)
    rgb = scene.rgb[cam, row, col]
    rgb = rgb.to(torch.float32) / 255.0 if rgb.dtype == torch.uint8 else rgb.to(torch.float32)
    return {"origin": origin.squeeze(-2), "direction": direction.squeeze(-2), "rgb": rgb, "feature": feature,
            "depth": scene.depth[cam, row, col].to(torch.float32), "camera": cam, "row": row, "col": col}


def ray_batch(scene: SceneViews, cfg: DNActConfig, num_rays: int, generator: torch.Generator | None = None) -> TensorDict:
    """The :class:`RenderingLoss` input for one keyframe: batch ``[1]``."""
    r = scene_rays(scene, num_rays, generator)
    return TensorDict({
        "voxels": scene_voxels(scene, cfg),
        "ray_origin": r["origin"].unsqueeze(0), "ray_direction": r["direction"].unsqueeze(0),
        "ray_rgb": r["rgb"].unsqueeze(0), "ray_feature": r["feature"].unsqueeze(0), "ray_depth": r["depth"].unsqueeze(0),
    }, batch_size=[1])


# ----------------------------------------------------------------------------- splits and feature statistics
def split_holdout(groups: Sequence[str], holdout_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Indices (train, holdout) of items labelled by ``groups`` (episode ids).

    Whole groups are held out (``round(fraction · #groups)``, at least one, never all);
    with a single group, single items are held out instead. ``fraction == 0`` or a single
    item → no holdout.
    """
    n = len(groups)
    if holdout_fraction <= 0 or n < 2:
        return list(range(n)), []
    g = torch.Generator().manual_seed(seed)
    names = sorted(set(groups))
    if len(names) >= 2:
        order = [names[i] for i in torch.randperm(len(names), generator=g).tolist()]
        k = min(len(names) - 1, max(1, round(holdout_fraction * len(names))))
        held = set(order[:k])
        return [i for i in range(n) if groups[i] not in held], [i for i in range(n) if groups[i] in held]
    order = torch.randperm(n, generator=g).tolist()
    k = min(n - 1, max(1, round(holdout_fraction * n)))
    return sorted(order[k:]), sorted(order[:k])


def split_scenes(scenes: Sequence[SceneViews], holdout_fraction: float, seed: int) -> tuple[list[SceneViews], list[SceneViews]]:
    """(train, holdout) scenes by :func:`split_holdout` over their groups."""
    tr, ho = split_holdout([s.group or s.name or str(i) for i, s in enumerate(scenes)], holdout_fraction, seed)
    return [scenes[i] for i in tr], [scenes[i] for i in ho]


def feature_statistics(scenes: Sequence[SceneViews], max_scenes: int) -> tuple[Tensor, Tensor]:
    """Per-channel ``(mean, std)`` (D,) of the feature targets of ``scenes``' valid pixels (as rays read them).

    Uses at most ``max_scenes`` scenes, evenly spaced over the sequence; ``std`` is clamped
    to ≥ 1e-6 so a constant channel does not divide by zero.
    """
    if len(scenes) == 0 or max_scenes <= 0:
        raise ValueError(f"feature statistics need at least one scene and max_scenes > 0, got {len(scenes)} and {max_scenes}")
    picks = np.unique(np.linspace(0, len(scenes) - 1, min(len(scenes), max_scenes)).round().astype(int))
    total, total_sq, count = None, None, 0
    for i in picks:
        f = scene_rays(scenes[int(i)], None)["feature"].to(torch.float64)  # (N, D)
        total = f.sum(0) if total is None else total + f.sum(0)
        total_sq = (f ** 2).sum(0) if total_sq is None else total_sq + (f ** 2).sum(0)
        count += f.shape[0]
    mean = total / count
    std = (total_sq / count - mean ** 2).clamp_min(0.0).sqrt().clamp_min(1e-6)
    return mean.to(torch.float32), std.to(torch.float32)


# ----------------------------------------------------------------------------- from demos + feature cache
class _StoreScenes(Sequence[SceneViews]):
    """Keyframes of a demo store with their cached 2D features, loaded on demand (small episode cache).

    Each episode is checked against the feature cache when first loaded (demo checksum), so
    features computed from other demo content raise ``FeatureCacheStale``.
    """

    def __init__(self, store: Any, cache: Any, items: list[tuple[str, int]], cache_size: int = 4) -> None:
        self.store, self.cache, self.items = store, cache, items
        self._episodes: dict[str, Any] = {}
        self._cache_size = cache_size

    def __len__(self) -> int:
        return len(self.items)

    def _episode(self, episode_id: str) -> Any:
        from dnact_rl import keys

        if episode_id not in self._episodes:
            if len(self._episodes) >= self._cache_size:
                self._episodes.pop(next(iter(self._episodes)))
            ep = self.store.load_episode(episode_id)
            self.cache.assert_fresh(episode_id, ep.keyframes[keys.RGB], str(ep.meta.get("instruction", "")))
            self._episodes[episode_id] = ep
        return self._episodes[episode_id]

    def __getitem__(self, i: int) -> SceneViews:  # type: ignore[override]
        from dnact_rl import keys

        episode_id, k = self.items[i]
        kf = self._episode(episode_id).keyframes[k]
        cams = range(kf[keys.RGB].shape[0])
        feats = torch.stack([self.cache.load(episode_id, k, c) for c in cams])  # cache cameras are in episode order
        return SceneViews(rgb=kf[keys.RGB], depth=kf[keys.DEPTH], intrinsics=kf[keys.INTRINSICS], extrinsics=kf[keys.EXTRINSICS],
                          point_map=kf[keys.POINT_MAP], point_mask=kf[keys.POINT_MASK].to(torch.bool), features=feats,
                          name=f"{episode_id}/kf{k}", group=episode_id)
