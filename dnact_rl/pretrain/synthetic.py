"""Analytic scenes of coloured boxes on a table, ray-cast exactly: pretraining without a simulator
(tests and benchmarks)."""
from __future__ import annotations

import math

import torch
from torch import Tensor

from dnact_rl.config import DNActConfig
from dnact_rl.data.voxelize import as_bounds
from dnact_rl.modules.nerf import camera_rays, pixel_centers
from dnact_rl.pretrain.scenes import SceneViews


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
