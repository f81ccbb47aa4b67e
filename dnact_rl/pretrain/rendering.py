"""What the encoder renders: held-out metrics (PSNR, feature MSE, depth error, the volume-swap cost),
full rendered views, and ``views.png`` (ground truth beside rendering: RGB, feature PCA, depth)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import torch
from tensordict import TensorDict
from torch import Tensor

from dnact_rl.config import DNActConfig
from dnact_rl.modules.nerf import camera_rays, pixel_centers
from dnact_rl.objectives.rendering_loss import RenderingLoss, psnr
from dnact_rl.plots import pyplot, save_figure
from dnact_rl.pretrain.scenes import SceneViews, ray_batch, scene_voxels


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
