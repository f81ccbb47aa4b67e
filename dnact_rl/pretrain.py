"""Pretrain the 3D encoder by neural rendering, then hand it to the policy frozen.

Library entry points:

* :func:`pretrain_encoder` — from a demo store (keyframe observations) and a 2D feature
  cache: the public stage used by the CLI and the flows.
* :func:`pretrain_on_scenes` — the same loop on in-memory :class:`SceneViews` (tensors);
  :func:`synthetic_box_scenes` makes analytic scenes of coloured boxes for tests and
  benchmarks that need no simulator.
* :func:`load_encoder` — the pretrained :class:`VoxelUNet3D`, frozen, in eval mode.

One training step (paper: Adam, 512 rays): pick one training keyframe, voxelise the fused
point cloud of all its cameras (``cfg.voxel.resolution``³ over ``cfg.env.bounds``), encode
it, and render ``cfg.render.ray_batch`` rays drawn uniformly among the valid pixels
(``POINT_MASK``) of that keyframe's observation cameras; the rays are supervised with the
pixel colour and the cached 2D feature (:class:`RenderingLoss`). Pixels outside the
workspace (mask False) are not supervised: the voxel grid knows nothing about them.
Extra rendered views (``cfg.render.extra_views > 0``, GNFactor's 21 orbiting cameras)
would need re-simulating every keyframe and are not implemented: such a config is
rejected.

Held-out evaluation: whole episodes (or, with one episode, whole keyframes) are held out
(``cfg.pretrain.holdout_fraction``); their PSNR is measured before training and every
``eval_every`` steps on a fixed set of rays, deterministic sample positions, encoder in
eval mode (as the policy will use it). The **volume swap** check renders each evaluated
keyframe's rays with the volume of the next evaluated keyframe (a cyclic shift of the
list, so every ray is rendered once with its own and once with another scene's volume);
``volume_swap_cost`` = normal PSNR − swapped PSNR (dB) says how much the render depends on
the encoded scene (≈ 0: the field ignores ``v``).

With ``cfg.render.normalize_features`` the feature targets are standardised per channel
with statistics of the training features (:func:`feature_statistics` over
``cfg.pretrain.feature_stats_keyframes`` keyframes); they are saved with every
checkpoint and read back by :func:`load_feature_stats`.

Outputs under ``out_dir``: ``checkpoints/step_XXXXXX`` (full state, for resuming),
``encoder`` (final encoder + config; what :func:`load_encoder` reads), ``metrics.json``,
``curves.png`` (loss and PSNR) and ``views.png`` (held-out views: ground-truth and rendered
RGB, PCA of ground-truth and rendered features, ground-truth and rendered depth).
"""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tensordict import TensorDict
from torch import Tensor

from dnact_rl.config import DNActConfig, ConfigError, EncoderConfig
from dnact_rl.data.voxelize import as_bounds, voxelize_observation
from dnact_rl.evaluation.report import pretrain_curves_chart, pyplot, save_figure
from dnact_rl.modules.nerf import NeuralFeatureField, camera_rays, pixel_centers
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D, count_parameters
from dnact_rl.objectives.rendering_loss import RenderingLoss, psnr, total_loss
from dnact_rl.tracking import MetricLogger
from storage.atomic import atomic_write_text
from storage.checkpoints import CheckpointError, latest_checkpoint, load_checkpoint, rng_state, save_checkpoint, set_rng_state

log = logging.getLogger(__name__)

ENCODER_CHECKPOINT_KIND = "dnact-voxel-encoder"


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


# ----------------------------------------------------------------------------- synthetic scenes
def _look_at(position: Tensor, target: Tensor) -> Tensor:
    """OpenCV camera-to-world (x right, y down, z forward) looking from position at target, world z up."""
    f = torch.nn.functional.normalize(target - position, dim=0)
    r = torch.nn.functional.normalize(torch.linalg.cross(f, torch.tensor([0.0, 0.0, 1.0])), dim=0)
    d = torch.linalg.cross(f, r)
    T = torch.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, position
    return T


def synthetic_box_scenes(num_scenes: int, cfg: DNActConfig, seed: int = 0, num_boxes: int = 3, num_cameras: int = 3,
                         image_size: int | None = None) -> list[SceneViews]:
    """Analytic scenes: a grey table (z = 0) with coloured axis-aligned boxes, ray-cast exactly.

    Cameras orbit the workspace at ~1.2 m looking at its centre (60° field of view).
    The "2D features" are a fixed random unit vector per object class (table, each box
    colour) times 2, so the feature targets are semantic (per object), as a foundation
    model's would be. Size ``image_size`` (default ``cfg.env.image_size``), feature
    dimension ``cfg.features.feature_dim``.
    """
    g = torch.Generator().manual_seed(seed)
    H = W = int(image_size or cfg.env.image_size)
    D = cfg.features.feature_dim
    b = as_bounds(cfg.env.bounds)
    centre = (b[0] + b[1]) / 2
    extent = b[1] - b[0]
    palette = torch.tensor([[0.85, 0.15, 0.15], [0.15, 0.7, 0.2], [0.2, 0.3, 0.9], [0.95, 0.8, 0.1], [0.7, 0.2, 0.8], [0.1, 0.8, 0.8]])
    class_features = torch.nn.functional.normalize(torch.randn(1 + len(palette), D, generator=torch.Generator().manual_seed(1234)), dim=-1) * 2.0
    table_rgb = torch.tensor([0.55, 0.5, 0.45])
    fx = W / (2 * math.tan(math.radians(30)))
    K = torch.tensor([[fx, 0, W / 2], [0, fx, H / 2], [0, 0, 1.0]])
    table_lo = torch.stack([b[0][0] + 0.05 * extent[0], b[0][1] + 0.05 * extent[1], b[0][2]])
    table_hi = torch.stack([b[1][0] - 0.05 * extent[0], b[1][1] - 0.05 * extent[1], torch.tensor(0.0)])
    target = torch.stack([centre[0], centre[1], torch.tensor(0.1)])
    pix = pixel_centers(H, W).reshape(-1, 2)
    scenes = []
    for s in range(num_scenes):
        sizes = 0.08 + 0.14 * torch.rand(num_boxes, 3, generator=g)
        xy = table_lo[:2] + 0.15 + (table_hi[:2] - table_lo[:2] - 0.3) * torch.rand(num_boxes, 2, generator=g)
        lo = torch.cat([xy - sizes[:, :2] / 2, torch.zeros(num_boxes, 1)], dim=-1)
        hi = torch.cat([xy + sizes[:, :2] / 2, sizes[:, 2:]], dim=-1)
        cls = torch.randperm(len(palette), generator=g)[:num_boxes]
        box_lo = torch.cat([table_lo.unsqueeze(0) - torch.tensor([0.0, 0.0, 0.02]), lo])
        box_hi = torch.cat([table_hi.unsqueeze(0), hi])
        box_rgb = torch.cat([table_rgb.unsqueeze(0), palette[cls]])
        box_feat = torch.cat([class_features[:1], class_features[1 + cls]])
        yaw0 = 2 * math.pi * float(torch.rand((), generator=g))
        views = {k: [] for k in ("rgb", "depth", "intrinsics", "extrinsics", "point_map", "point_mask", "features")}
        for c in range(num_cameras):
            yaw = yaw0 + 2 * math.pi * c / num_cameras
            pos = torch.stack([centre[0] + 1.1 * torch.tensor(math.cos(yaw)), centre[1] + 1.1 * torch.tensor(math.sin(yaw)),
                               torch.tensor(0.75 + 0.1 * (c % 2))])
            T = _look_at(pos, target)
            o, d = camera_rays(K, T, pix)  # (P, 3)
            safe = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
            t0 = (box_lo.unsqueeze(0) - o.unsqueeze(1)) / safe.unsqueeze(1)  # (P, nb, 3)
            t1 = (box_hi.unsqueeze(0) - o.unsqueeze(1)) / safe.unsqueeze(1)
            tin = torch.minimum(t0, t1).amax(-1)
            tout = torch.maximum(t0, t1).amin(-1)
            hit = (tout >= tin) & (tin > 0)
            t_hit = torch.where(hit, tin, torch.full_like(tin, float("inf")))
            t_min, which = t_hit.min(-1)
            any_hit = torch.isfinite(t_min)
            depth = torch.where(any_hit, t_min, torch.zeros_like(t_min))
            pts = o + depth.unsqueeze(-1) * d
            inside = any_hit & ((pts >= b[0]) & (pts <= b[1])).all(-1)
            # simple shading so the three box faces differ: brighter on top
            hit_pts = pts
            face_top = (hit_pts[:, 2] - box_hi[which, 2]).abs() < 1e-4
            shade = torch.where(face_top, torch.tensor(1.0), torch.tensor(0.8)).unsqueeze(-1)
            col = (box_rgb[which] * shade).clamp(0, 1) * any_hit.unsqueeze(-1)
            feat = box_feat[which] * any_hit.unsqueeze(-1)
            views["rgb"].append((col * 255).round().to(torch.uint8).view(H, W, 3))
            views["depth"].append(depth.view(H, W))
            views["intrinsics"].append(K.clone())
            views["extrinsics"].append(T)
            views["point_map"].append(torch.where(any_hit.unsqueeze(-1), pts, torch.zeros_like(pts)).view(H, W, 3))
            views["point_mask"].append(inside.view(H, W))
            views["features"].append(feat.view(H, W, D).permute(2, 0, 1).to(torch.float16))
        scenes.append(SceneViews(**{k: torch.stack(v) for k, v in views.items()}, name=f"synthetic_{seed}_{s}", group=f"synthetic_{seed}_{s}"))
    return scenes


# ----------------------------------------------------------------------------- results
@dataclass
class PretrainResult:
    """What :func:`pretrain_encoder` produced."""

    checkpoint: Path  # final encoder checkpoint folder (read by load_encoder)
    metrics: dict[str, Any]  # holdout_psnr_before/after, final losses, timings, sizes
    history: list[dict[str, float]] = field(default_factory=list)  # logged training/eval rows
    artifacts: dict[str, Path] = field(default_factory=dict)  # curves.png, views.png, metrics.json


# ----------------------------------------------------------------------------- evaluation
def _device_of(module: torch.nn.Module) -> torch.device:
    return next(module.parameters()).device


@torch.no_grad()
def evaluate_rendering(loss_fn: RenderingLoss, scenes: Sequence[SceneViews], cfg: DNActConfig, rays_per_scene: int, seed: int) -> dict[str, float]:
    """PSNR / feature MSE / depth error on fixed rays of ``scenes`` (eval mode, deterministic samples).

    With two or more scenes also ``volume_swap_psnr`` (every scene's rays rendered with the
    next scene's volume, cyclically) and ``volume_swap_cost`` = ``psnr − volume_swap_psnr``
    (dB). Feature MSE is against the target the field renders (normalised if
    ``cfg.render.normalize_features``).
    """
    was_training = loss_fn.training
    loss_fn.eval()
    device = _device_of(loss_fn)
    se_rgb, se_swap, se_feat, abs_depth, n, n_feat = 0.0, 0.0, 0.0, 0.0, 0, 0
    rays = [ray_batch(scene, cfg, rays_per_scene, torch.Generator().manual_seed(seed + i)) for i, scene in enumerate(scenes)]

    def render(volume: Tensor, td: TensorDict) -> Any:
        coarse, fine = loss_fn.render_volume(volume, td["ray_origin"], td["ray_direction"], perturb=False)
        return fine if fine is not None else coarse

    try:
        for i, td in enumerate(rays):
            td = td.to(device)
            volume = loss_fn.encoder(td["voxels"])
            out = render(volume, td)
            se_rgb += float(((out.rgb - td["ray_rgb"]) ** 2).sum())
            se_feat += float(((out.feature - loss_fn.normalize_feature(td["ray_feature"])) ** 2).sum())
            abs_depth += float((out.depth - td["ray_depth"]).abs().sum())
            n += td["ray_rgb"].shape[1]
            n_feat += td["ray_feature"][0].numel()
            if len(rays) > 1:  # this volume renders the previous scene's rays: each scene's rays once with another volume
                other = rays[i - 1].to(device)
                se_swap += float(((render(volume, other).rgb - other["ray_rgb"]) ** 2).sum())
    finally:
        loss_fn.train(was_training)
    mse = se_rgb / (3 * n)
    result = {"psnr": float(psnr(torch.tensor(mse))), "mse_rgb": mse, "mse_feature": se_feat / n_feat, "depth_abs_error": abs_depth / n}
    if len(rays) > 1:
        result["volume_swap_psnr"] = float(psnr(torch.tensor(se_swap / (3 * n))))
        result["volume_swap_cost"] = result["psnr"] - result["volume_swap_psnr"]
    return result


@torch.no_grad()
def render_scene_views(loss_fn: RenderingLoss, scene: SceneViews, cfg: DNActConfig, cameras: Sequence[int] | None = None,
                       chunk: int = 1024) -> dict[str, Tensor]:
    """Render full images of the scene's cameras (eval mode, deterministic): (C', H, W, ·) rgb, feature, depth."""
    was_training = loss_fn.training
    loss_fn.eval()
    try:
        C, H, W = scene.point_mask.shape
        cams = list(range(C)) if cameras is None else list(cameras)
        device = _device_of(loss_fn)
        volume = loss_fn.encoder(scene_voxels(scene, cfg).to(device))
        pix = pixel_centers(H, W).reshape(-1, 2)
        rgbs, feats, depths = [], [], []
        for c in cams:
            o, d = (t.to(device) for t in camera_rays(scene.intrinsics[c], scene.extrinsics[c], pix))
            parts = []
            for s in range(0, o.shape[0], chunk):
                coarse, fine = loss_fn.render_volume(volume, o[None, s:s + chunk], d[None, s:s + chunk], perturb=False)
                parts.append(fine if fine is not None else coarse)
            rgbs.append(torch.cat([p.rgb[0] for p in parts]).view(H, W, 3))
            feats.append(torch.cat([p.feature[0] for p in parts]).view(H, W, -1))
            depths.append(torch.cat([p.depth[0] for p in parts]).view(H, W))
    finally:
        loss_fn.train(was_training)
    return {"rgb": torch.stack(rgbs).cpu(), "feature": torch.stack(feats).cpu(), "depth": torch.stack(depths).cpu()}


def save_views_png(path: Path, loss_fn: RenderingLoss, scenes: Sequence[SceneViews], cfg: DNActConfig, max_views: int = 3) -> Path:
    """PNG grid, one row per held-out view: GT RGB, rendered RGB, GT feature PCA, rendered feature PCA, GT depth, rendered depth."""
    from dnact_rl.features.pca import feature_pca_rgb, fit_pca_basis

    rows = []
    for scene in scenes:
        for c in range(scene.point_mask.shape[0]):
            if len(rows) < max_views:
                rows.append((scene, c))
    fig, axes = pyplot().subplots(len(rows), 6, figsize=(13, 2.3 * len(rows)), squeeze=False)
    titles = ["GT RGB", "rendered RGB", "GT feature (PCA)", "rendered feature (PCA)", "GT depth", "rendered depth"]
    for r, (scene, c) in enumerate(rows):
        rend = render_scene_views(loss_fn, scene, cfg, cameras=[c])
        Hf, Wf = scene.features.shape[-2:]
        H, W = scene.point_mask.shape[-2:]
        gt_feat = torch.nn.functional.interpolate(scene.features[c:c + 1].to(torch.float32), size=(H, W), mode="nearest")[0].permute(1, 2, 0)
        gt_feat = loss_fn.normalize_feature(gt_feat.to(_device_of(loss_fn))).cpu()  # the target the field renders
        mask = scene.point_mask[c]
        basis = fit_pca_basis(gt_feat.permute(2, 0, 1))  # one basis: equal colours = equal features
        pca_gt = feature_pca_rgb(gt_feat.permute(2, 0, 1), basis)
        pca_rend = feature_pca_rgb(rend["feature"][0].permute(2, 0, 1), basis)
        vmax = float(scene.depth[c].max()) or 1.0
        images = [scene.rgb[c].numpy(), rend["rgb"][0].clamp(0, 1).numpy(), pca_gt, pca_rend,
                  scene.depth[c].numpy(), (rend["depth"][0] * mask).numpy()]
        for j, img in enumerate(images):
            ax = axes[r, j]
            ax.imshow(img, vmin=0, vmax=vmax) if j >= 4 else ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[j], fontsize=9)
        axes[r, 0].set_ylabel(f"{scene.name} cam {c}", fontsize=7)
    return save_figure(fig, path, dpi=90)


# ----------------------------------------------------------------------------- training
def _check_config(cfg: DNActConfig) -> None:
    if cfg.render.extra_views > 0:
        raise ConfigError(f"render.extra_views > 0 is not supported by pretraining (would need re-simulated views), got {cfg.render.extra_views}")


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


def build_models(cfg: DNActConfig, feature_dim: int, feature_stats: tuple[Tensor, Tensor] | None = None) -> RenderingLoss:
    """Fresh encoder + feature field wrapped in the rendering loss (``feature_stats`` for ``render.normalize_features``)."""
    encoder = VoxelUNet3D(cfg.encoder, in_channels=cfg.voxel.in_channels)
    nff = NeuralFeatureField(cfg.render, cfg.encoder.out_channels, feature_dim, cfg.env.bounds, cfg.voxel.resolution)
    return RenderingLoss(encoder, nff, cfg.render, cfg.env.bounds, feature_stats=feature_stats)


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


def pretrain_on_scenes(cfg: DNActConfig, train_scenes: Sequence[SceneViews], holdout_scenes: Sequence[SceneViews], out_dir: str | Path,
                       logger: MetricLogger | None = None, progress: bool = True, resume: bool = True,
                       source: dict[str, Any] | None = None, device: str | torch.device | None = None) -> PretrainResult:
    """The pretraining loop on in-memory (or lazily loaded) scenes; see the module docstring.

    ``holdout_scenes`` may be empty: the before/after PSNR is then measured on (fixed rays
    of) the training scenes and ``metrics["eval_split"] == "train"``. Evaluation uses
    ``cfg.pretrain.eval_keyframes`` keyframes spread over the pool, ``cfg.pretrain.eval_rays``
    fixed rays each. ``device`` (default: CUDA when available, else CPU) runs encoder and
    field; scenes stay on the CPU and each step's voxels and rays are moved over. Resuming is
    bit-exact on CPU (the CUDA RNG is not checkpointed).
    """
    _check_config(cfg)
    if len(train_scenes) == 0:
        raise ValueError("pretraining needs at least one training scene, got none")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    p = cfg.pretrain
    feature_dim = train_scenes[0].feature_dim
    if feature_dim != cfg.features.feature_dim:
        raise ConfigError(f"features.feature_dim is {cfg.features.feature_dim} but the 2D features have {feature_dim} channels")
    torch.manual_seed(p.seed)
    gen = torch.Generator().manual_seed(p.seed)
    device = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    ckpt_dir = out_dir / "checkpoints"
    latest = latest_checkpoint(ckpt_dir) if resume else None
    feature_stats: tuple[Tensor, Tensor] | None = None
    if cfg.render.normalize_features:
        if latest is not None:  # the resumed run keeps the statistics it started with
            feature_stats = load_feature_stats(latest)
        else:
            feature_stats = feature_statistics(train_scenes, p.feature_stats_keyframes)
    loss_fn = build_models(cfg, feature_dim, feature_stats).to(device)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=p.lr)
    eval_split = "holdout" if len(holdout_scenes) else "train"
    pool = holdout_scenes if len(holdout_scenes) else train_scenes
    n_eval = min(len(pool), p.eval_keyframes)
    eval_scenes = [pool[int(i)] for i in np.linspace(0, len(pool) - 1, n_eval).round().astype(int)]  # loaded once
    eval_rays = p.eval_rays
    history: list[dict[str, float]] = []
    start = 0
    before: dict[str, float] | None = None
    train_seconds = 0.0
    if latest is not None:
        state, meta = load_checkpoint(latest)
        if meta.get("config", {}).get("encoder") != cfg.encoder.to_dict() or meta.get("feature_dim") != feature_dim:
            raise CheckpointError(f"checkpoint {latest} was made with another encoder config or feature size; use another out_dir or resume=False")
        loss_fn.encoder.load_state_dict(state["encoder"])
        loss_fn.field.load_state_dict(state["field"])
        optimizer.load_state_dict(state["optimizer"])
        set_rng_state(state["rng"])
        gen.set_state(state["generator"])
        start, history, before = int(meta["step"]), list(meta["history"]), dict(meta["before"])
        train_seconds = float(meta.get("train_seconds", 0.0))
        log.info("resuming pretraining from %s (step %d)", latest, start)
    if logger is not None and start == 0:
        logger.log_params({f"pretrain.{k}": v for k, v in p.to_dict().items()} | {
            "pretrain.train_scenes": len(train_scenes), "pretrain.holdout_scenes": len(holdout_scenes),
            "pretrain.encoder_parameters": count_parameters(loss_fn.encoder), "pretrain.voxel_resolution": cfg.voxel.resolution})
    if before is None:
        before = evaluate_rendering(loss_fn, eval_scenes, cfg, eval_rays, seed=10_000)
        row = {"step": 0.0, **{f"eval/{k}": v for k, v in before.items()}}
        history.append(row)
        if logger is not None:
            logger.log_metrics({k: v for k, v in row.items() if k != "step"}, step=0)

    def save_full(step: int) -> Path:
        state = {"encoder": loss_fn.encoder.state_dict(), "field": loss_fn.field.state_dict(), "optimizer": optimizer.state_dict(),
                 "rng": rng_state(), "generator": gen.get_state(), **_stats_state(feature_stats)}
        meta = {"kind": "dnact-pretrain-state", "step": step, "history": history, "before": before, "feature_dim": feature_dim,
                "config": cfg.to_dict(), "train_seconds": train_seconds}
        return save_checkpoint(ckpt_dir / f"step_{step:06d}", state, meta)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=p.iterations, initial=start, desc="pretrain", unit="it")
    loss_fn.train()
    window: list[dict[str, float]] = []
    for step in range(start + 1, p.iterations + 1):
        t0 = time.perf_counter()
        scene = train_scenes[int(torch.randint(len(train_scenes), (1,), generator=gen))]
        td = ray_batch(scene, cfg, cfg.render.ray_batch, gen).to(device)
        out = loss_fn(td)
        loss = total_loss(out)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        train_seconds += time.perf_counter() - t0
        window.append({"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in out.items() if k.startswith("loss_")},
                       "psnr": float(out["psnr"]), "depth_abs_error": float(out["depth_abs_error"])})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{window[-1]['loss']:.4f}", psnr=f"{window[-1]['psnr']:.1f}", refresh=False)
        if step % p.log_every == 0 or step == p.iterations:
            row = {"step": float(step), **{f"train/{k}": float(np.mean([w[k] for w in window])) for k in window[0]},
                   "train/rays_per_s": cfg.render.ray_batch * step / max(train_seconds, 1e-9)}  # cumulative, across resumes
            window = []
            history.append(row)
            if logger is not None:
                logger.log_metrics({k: v for k, v in row.items() if k != "step"}, step=step)
        if step % p.eval_every == 0 or step == p.iterations:
            ev = evaluate_rendering(loss_fn, eval_scenes, cfg, eval_rays, seed=10_000)
            row = {"step": float(step), **{f"eval/{k}": v for k, v in ev.items()}}
            history.append(row)
            if logger is not None:
                logger.log_metrics({k: v for k, v in row.items() if k != "step"}, step=step)
        if step % p.checkpoint_every == 0 or step == p.iterations:
            save_full(step)
    if bar is not None:
        bar.close()

    after = evaluate_rendering(loss_fn, eval_scenes, cfg, eval_rays, seed=10_000)
    final = save_encoder(out_dir / "encoder", loss_fn.encoder, cfg, meta={"step": p.iterations, "source": source or {}},
                         feature_stats=feature_stats)
    train_rows = [h for h in history if "train/loss" in h]
    metrics: dict[str, Any] = {
        "eval_split": eval_split,
        f"{eval_split}_psnr_before": before["psnr"], f"{eval_split}_psnr_after": after["psnr"],
        "psnr_gain": after["psnr"] - before["psnr"],
        f"{eval_split}_mse_feature_before": before["mse_feature"], f"{eval_split}_mse_feature_after": after["mse_feature"],
        f"{eval_split}_depth_abs_error_before": before["depth_abs_error"], f"{eval_split}_depth_abs_error_after": after["depth_abs_error"],
        **{f"{eval_split}_volume_swap_cost_{when}": ev["volume_swap_cost"] for when, ev in (("before", before), ("after", after))
           if "volume_swap_cost" in ev},
        "train_loss_first": train_rows[0]["train/loss"] if train_rows else float("nan"),
        "train_loss_last": train_rows[-1]["train/loss"] if train_rows else float("nan"),
        "iterations": p.iterations, "train_seconds": train_seconds,
        "rays_per_s": cfg.render.ray_batch * p.iterations / max(train_seconds, 1e-9),  # training steps only, all runs
        "train_scenes": len(train_scenes), "holdout_scenes": len(holdout_scenes),
        "encoder_parameters": count_parameters(loss_fn.encoder), "voxel_resolution": cfg.voxel.resolution,
        "feature_dim": feature_dim, "samples_per_ray": cfg.render.num_samples, "importance_samples_per_ray": cfg.render.num_importance,
    }
    artifacts = {
        "curves": pretrain_curves_chart(history, out_dir / "curves.png"),
        "views": save_views_png(out_dir / "views.png", loss_fn, eval_scenes, cfg),
    }
    metrics_path = out_dir / "metrics.json"
    atomic_write_text(metrics_path, json.dumps(metrics, indent=2, sort_keys=True))
    artifacts["metrics"] = metrics_path
    if logger is not None:
        logger.log_metrics({k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(float(v))}, step=p.iterations)
        for path in artifacts.values():
            logger.log_artifact(path, "pretrain")
    return PretrainResult(checkpoint=final, metrics=metrics, history=history, artifacts=artifacts)


# ----------------------------------------------------------------------------- checkpoints
def _stats_state(feature_stats: tuple[Tensor, Tensor] | None) -> dict[str, Tensor]:
    return {} if feature_stats is None else {"feature_mean": feature_stats[0].cpu(), "feature_std": feature_stats[1].cpu()}


def save_encoder(path: str | Path, encoder: VoxelUNet3D, cfg: DNActConfig, meta: dict[str, Any] | None = None,
                 feature_stats: tuple[Tensor, Tensor] | None = None) -> Path:
    """Write the encoder weights with the config that built it (and the voxel settings it expects).

    ``feature_stats`` (``render.normalize_features``): the per-channel mean / std of the
    feature targets, read back by :func:`load_feature_stats`.
    """
    doc = {"kind": ENCODER_CHECKPOINT_KIND, "config": cfg.to_dict(), "in_channels": encoder.in_channels,
           "voxel_resolution": cfg.voxel.resolution, "bounds": [list(b) for b in cfg.env.bounds], **(meta or {})}
    return save_checkpoint(path, {"encoder": encoder.state_dict(), **_stats_state(feature_stats)}, doc)


def load_feature_stats(checkpoint: str | Path) -> tuple[Tensor, Tensor]:
    """``(mean, std)`` (D,) of the feature targets a checkpoint (encoder or ``step_*`` state) was pretrained against.

    Only runs with ``render.normalize_features`` save them; a checkpoint without them (made
    with normalisation off, or before the statistics were saved) raises
    :class:`CheckpointError` (its features were used un-normalised).
    """
    state, meta = load_checkpoint(checkpoint)
    if "feature_mean" not in state or "feature_std" not in state:
        on = meta.get("config", {}).get("render", {}).get("normalize_features")
        raise CheckpointError(f"checkpoint {checkpoint} holds no feature statistics (render.normalize_features was {on!r}; "
                              "without normalisation the targets were the raw 2D features)")
    return state["feature_mean"], state["feature_std"]


def load_encoder(checkpoint: str | Path) -> VoxelUNet3D:
    """The pretrained encoder of a checkpoint folder (``<out_dir>/encoder`` or a ``step_*`` state), frozen, eval mode."""
    state, meta = load_checkpoint(checkpoint)
    if "encoder" not in state or "config" not in meta or "encoder" not in meta["config"]:
        raise CheckpointError(f"checkpoint {checkpoint} holds no encoder (keys {sorted(state)}, meta kind {meta.get('kind')!r})")
    enc_cfg = EncoderConfig.from_dict(meta["config"]["encoder"])
    in_channels = int(meta.get("in_channels", meta["config"].get("voxel", {}).get("in_channels", 10)))
    encoder = VoxelUNet3D(enc_cfg, in_channels=in_channels)
    try:
        encoder.load_state_dict(state["encoder"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {checkpoint}: encoder weights do not match its config: {e}") from e
    encoder.eval()
    encoder.requires_grad_(False)
    return encoder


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


def pretrain_tasks(cfg: DNActConfig) -> tuple[str, ...]:
    """Tasks whose demos pretrain the encoder: ``cfg.pretrain.tasks``, else ``cfg.demos.tasks`` (empty = all)."""
    return tuple(cfg.pretrain.tasks) or tuple(cfg.demos.tasks)


def open_feature_cache(feature_dir: str | Path, cfg: DNActConfig) -> Any:
    """The feature cache for ``cfg.features`` under ``feature_dir`` (storage.feature_cache)."""
    from storage.feature_cache import FeatureCache

    return FeatureCache.for_config(feature_dir, cfg)


def pretrain_encoder(cfg: DNActConfig, demo_dir: str | Path, feature_dir: str | Path, out_dir: str | Path,
                     logger: MetricLogger | None = None, progress: bool = True, resume: bool = True,
                     device: str | torch.device | None = None) -> PretrainResult:
    """Pretrain the 3D encoder on the keyframes of ``demo_dir`` supervised by the 2D features in ``feature_dir``.

    Uses the episodes of :func:`pretrain_tasks` (``cfg.pretrain.tasks``; empty = the
    training tasks ``cfg.demos.tasks``; both empty = every episode in the store); holds out
    ``cfg.pretrain.holdout_fraction`` of the episodes. See the module docstring for the
    outputs under ``out_dir``.
    """
    from dnact_rl import keys
    from storage.demo_store import DemoStore

    _check_config(cfg)
    store = DemoStore(demo_dir)
    cache = open_feature_cache(feature_dir, cfg)
    tasks = set(pretrain_tasks(cfg))
    items: list[tuple[str, int]] = []
    for episode_id in store.episode_ids():
        meta = store.read_header(episode_id)["meta"]
        if tasks and meta.get("task") not in tasks and meta.get("env_id") not in tasks:
            continue
        _, tensors = store.load_raw(episode_id, verify=False)  # only to count keyframes; verified when loaded
        items.extend((episode_id, k) for k in range(int(tensors[f"keyframes.{keys.ACTION}"].shape[0])))
    if not items:
        raise ValueError(f"no keyframes in demo store {demo_dir} for tasks {sorted(tasks) or 'all'}")
    tr, ho = split_holdout([it[0] for it in items], cfg.pretrain.holdout_fraction, cfg.pretrain.seed)
    train_items, held_items = [items[i] for i in tr], [items[i] for i in ho]
    train = _StoreScenes(store, cache, train_items)
    holdout = _StoreScenes(store, cache, held_items)
    source = {"demo_dir": str(demo_dir), "feature_dir": str(feature_dir), "tasks": sorted(tasks),
              "train_keyframes": len(train_items), "holdout_keyframes": len(held_items),
              "holdout_episodes": sorted({it[0] for it in held_items})}
    return pretrain_on_scenes(cfg, train, holdout, out_dir, logger=logger, progress=progress, resume=resume, source=source,
                              device=device)
