"""Neural-rendering loss that pretrains the 3D encoder (paper Eq. L_recon).

``L = ‖C − Ĉ‖² + λ_feat ‖F − F̂‖²`` over a batch of rays (``cfg.render.ray_batch``, paper
512), with ``λ_feat = cfg.render.feature_weight`` (paper 0.01). Both terms are element-wise
mean squared errors (GNFactor's reduction) and, when importance sampling is on, are summed
over the coarse and the fine pass (as NeRF / GNFactor do). ``loss_feature`` already
carries ``λ_feat``; the total is the sum of the output's ``loss_*`` terms (:func:`total_loss`).

Two departures from the paper's objective, both off at the paper preset:

* ``cfg.normalize_features``: the target is ``(F − μ) / s`` with per-channel statistics
  ``μ, s`` of the training features (given as ``feature_stats``), so ``λ_feat`` weighs a
  unit-variance target whatever the 2D extractor's scale; the field then renders
  standardised features.
* ``cfg.depth_weight > 0``: ``loss_depth = λ_depth · |D − D̂|`` (mean over rays, metres,
  summed over the passes) against the observed camera-z depth ``ray_depth``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives.common import LossModule

from dnact_rl.config import RenderConfig
from dnact_rl.data.voxelize import BoundsLike, as_bounds
from dnact_rl.modules.nerf import NeuralFeatureField, RenderOutput, render_rays, volume_field_fn
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D

#: Default TensorDict keys of a ray batch (the pretraining-only keys; see ``_AcceptedKeys``).
VOXELS = "voxels"  # (B, 10, R, R, R)
RAY_ORIGIN = "ray_origin"  # (B, N, 3) world
RAY_DIRECTION = "ray_direction"  # (B, N, 3) camera-z-unit directions (t = depth)
RAY_RGB = "ray_rgb"  # (B, N, 3) ground-truth colour C(r) in [0, 1]
RAY_FEATURE = "ray_feature"  # (B, N, D) ground-truth 2D foundation-model feature F(r)
RAY_DEPTH = "ray_depth"  # (B, N) ground-truth camera-z depth (optional; only for the depth metric)


def psnr(mse: Tensor) -> Tensor:
    """PSNR in dB of colours in [0, 1] from their MSE."""
    return -10.0 * torch.log10(mse.clamp_min(1e-10))


def total_loss(out: TensorDictBase) -> Tensor:
    """Sum of the ``loss_*`` entries of a :class:`RenderingLoss` output (what the optimiser minimises)."""
    return sum(v for k, v in out.items() if isinstance(k, str) and k.startswith("loss_"))


class RenderingLoss(LossModule):
    """Encode voxels with the 3D UNet, render rays through the neural feature field, compare.

    Args:
        encoder: the :class:`VoxelUNet3D` being pretrained.
        field: the :class:`NeuralFeatureField` decoder (discarded after pretraining).
        cfg: render settings (samples, importance samples, near/far, feature weight).
        bounds: workspace bounds of the voxel grid.
        feature_stats: ``(mean, std)`` (D,) per-channel statistics of the training feature
            targets; required when ``cfg.normalize_features`` (else ignored).

    Input TensorDict (batch ``[B]``, one entry per scene): ``voxels``, ``ray_origin``,
    ``ray_direction``, ``ray_rgb``, ``ray_feature`` and ``ray_depth`` (optional unless
    ``cfg.depth_weight > 0``; keys configurable with :meth:`set_keys`).

    Output TensorDict: ``loss_rgb``, ``loss_feature`` (weighted by λ_feat), ``loss_depth``
    (only when ``cfg.depth_weight > 0``), and detached metrics ``psnr`` (fine pass if any),
    ``mse_rgb``, ``mse_feature`` (against the normalised target when
    ``cfg.normalize_features``) and, when ``ray_depth`` is given, ``depth_abs_error``
    (metres).
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (defaults are this module's constants)."""

        voxels: NestedKey = VOXELS
        ray_origin: NestedKey = RAY_ORIGIN
        ray_direction: NestedKey = RAY_DIRECTION
        ray_rgb: NestedKey = RAY_RGB
        ray_feature: NestedKey = RAY_FEATURE
        ray_depth: NestedKey = RAY_DEPTH

    default_keys = _AcceptedKeys
    out_keys = ["loss_rgb", "loss_feature", "psnr", "mse_rgb", "mse_feature"]

    def __init__(self, encoder: VoxelUNet3D, field: NeuralFeatureField, cfg: RenderConfig, bounds: BoundsLike,
                 feature_stats: tuple[Tensor, Tensor] | None = None) -> None:
        super().__init__()
        self.encoder = encoder
        self.field = field
        self.cfg = cfg
        self.register_buffer("bounds", as_bounds(bounds), persistent=False)
        D = field.feature_dim
        mean, std = torch.zeros(D), torch.ones(D)
        if cfg.normalize_features:
            if feature_stats is None:
                raise ValueError("render.normalize_features is on but no feature_stats (mean, std) were given")
            mean, std = (torch.as_tensor(t, dtype=torch.float32).reshape(-1) for t in feature_stats)
            if mean.shape != (D,) or std.shape != (D,):
                raise ValueError(f"expected feature_stats of shape ({D},) each, got {tuple(mean.shape)} and {tuple(std.shape)}")
            if not bool((std > 0).all()) or not bool(torch.isfinite(mean).all() & torch.isfinite(std).all()):
                raise ValueError(f"expected finite feature_stats with std > 0, got std min {float(std.min())}")
        self.register_buffer("feature_mean", mean, persistent=False)
        self.register_buffer("feature_std", std, persistent=False)

    def normalize_feature(self, feature: Tensor) -> Tensor:
        """(..., D) 2D feature → the target the field renders: standardised if ``cfg.normalize_features``, else as is."""
        if not self.cfg.normalize_features:
            return feature
        return (feature - self.feature_mean) / self.feature_std

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.voxels, k.ray_origin, k.ray_direction, k.ray_rgb, k.ray_feature]

    def render(self, voxels: Tensor, origins: Tensor, directions: Tensor, perturb: bool | None = None,
               generator: torch.Generator | None = None) -> tuple[RenderOutput, RenderOutput | None]:
        """voxels (B, 10, R, R, R), rays (B, N, 3) → (coarse, fine) renders with (B, N, ...) outputs."""
        volume = self.encoder(voxels)
        return self.render_volume(volume, origins, directions, perturb, generator)

    def render_volume(self, volume: Tensor, origins: Tensor, directions: Tensor, perturb: bool | None = None,
                      generator: torch.Generator | None = None) -> tuple[RenderOutput, RenderOutput | None]:
        """Like :meth:`render` from an already encoded volume feature (B, C_v, R, R, R)."""
        if origins.dim() != 3 or origins.shape[0] != volume.shape[0]:
            raise ValueError(f"expected ray origins of shape ({volume.shape[0]}, N, 3), got {tuple(origins.shape)}")
        c = self.cfg
        return render_rays(volume_field_fn(self.field, volume, self.bounds), origins, directions, self.bounds,
                           c.num_samples, c.num_importance, c.near, c.far,
                           perturb=self.training if perturb is None else perturb, generator=generator)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        k = self.tensor_keys
        voxels = tensordict.get(k.voxels)
        origins, directions = tensordict.get(k.ray_origin), tensordict.get(k.ray_direction)
        target_rgb, target_feature = tensordict.get(k.ray_rgb), tensordict.get(k.ray_feature)
        if target_rgb.shape != origins.shape:
            raise ValueError(f"expected {k.ray_rgb} of shape {tuple(origins.shape)}, got {tuple(target_rgb.shape)}")
        if target_feature.shape != (*origins.shape[:-1], self.field.feature_dim):
            raise ValueError(f"expected {k.ray_feature} of shape {(*origins.shape[:-1], self.field.feature_dim)}, got {tuple(target_feature.shape)}")
        target_rgb = target_rgb.to(torch.float32)
        target_feature = self.normalize_feature(target_feature.to(torch.float32))
        coarse, fine = self.render(voxels, origins, directions)
        passes = [coarse] if fine is None else [coarse, fine]
        loss_rgb = sum(F.mse_loss(p.rgb, target_rgb) for p in passes)
        mse_feature_terms = [F.mse_loss(p.feature, target_feature) for p in passes]
        loss_feature = self.cfg.feature_weight * sum(mse_feature_terms)
        last = passes[-1]
        mse_rgb = F.mse_loss(last.rgb.detach(), target_rgb)
        out = {
            "loss_rgb": loss_rgb,
            "loss_feature": loss_feature,
            "psnr": psnr(mse_rgb),
            "mse_rgb": mse_rgb,
            "mse_feature": mse_feature_terms[-1].detach(),
        }
        depth = tensordict.get(k.ray_depth, None)
        if depth is not None:
            if depth.shape != origins.shape[:-1]:
                raise ValueError(f"expected {k.ray_depth} of shape {tuple(origins.shape[:-1])}, got {tuple(depth.shape)}")
            depth = depth.to(torch.float32)
            out["depth_abs_error"] = (last.depth.detach() - depth).abs().mean()
        if self.cfg.depth_weight > 0:
            if depth is None:
                raise ValueError(f"render.depth_weight = {self.cfg.depth_weight} needs the observed depth {k.ray_depth!r} in the input")
            out["loss_depth"] = self.cfg.depth_weight * sum((p.depth - depth).abs().mean() for p in passes)
        return TensorDict(out, batch_size=[])
