"""Fusion decoder: per-point (v_s, v_p, language, proprioception) → fused feature v_f.

Paper ("Diffusion-Guided Feature Learning with Action Sequences", Appendix "Fusion
Decoder"): the language embedding is projected to 64-d and the proprioception to 32-d by
linear layers, both attached to every sampled point and concatenated with the frozen
encoder's semantic features v_s (64-d) and the PointNeXt features v_p (32-d); several
set-abstraction layers then fuse them, and a global pooling after the last one gives the
vision-language embedding v_f (1024-d) shared by the policy MLP and the noise predictor.

Here: ``len(cfg.sa_points)`` :class:`~dnact_rl.modules.pointnext.SetAbstraction` layers
(``sa_points[i]`` centroids, radius ``sa_radius[i]``, width ``sa_widths[i]``), then a
group-all layer — a shared ``Linear(sa_widths[-1] + 3 → fused_dim)`` on every remaining
centroid (xyz relative to the centroid mean) followed by max pooling.
"""
from __future__ import annotations

from typing import Mapping

import torch
from torch import Tensor, nn

from dnact_rl.config import FusionConfig
from dnact_rl.modules.pointnext import SetAbstraction, flatten_plan, group, mlp


class FusionDecoder(nn.Module):
    """Set-abstraction fusion of per-point features into v_f.

    Args:
        cfg: :class:`~dnact_rl.config.FusionConfig`.
        semantic_dim: D_s of v_s (0 = learning from scratch, no v_s input).
        point_dim: D_p of v_p.
        language_embed_dim: size L of the language embedding (``cfg.features.language_embed_dim``), projected to
            ``cfg.language_proj_dim``.
        proprio_in_dim: P (18, see :mod:`dnact_rl.keys`).

    Forward:
        ``xyz (..., N, 3), point_features (..., N, D_p), lang_emb (..., L), proprio (..., P),
        semantic_features (..., N, D_s) | None → v_f (..., fused_dim)``.
    """

    def __init__(self, cfg: FusionConfig, semantic_dim: int, point_dim: int, language_embed_dim: int, proprio_in_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.semantic_dim, self.point_dim = semantic_dim, point_dim
        self.language_embed_dim, self.proprio_in_dim = language_embed_dim, proprio_in_dim
        self.language_proj = nn.Linear(language_embed_dim, cfg.language_proj_dim)
        self.proprio_proj = nn.Linear(proprio_in_dim, cfg.proprio_dim)
        in_dim = semantic_dim + point_dim + cfg.language_proj_dim + cfg.proprio_dim
        self.input_dim = in_dim
        self.sa = nn.ModuleList()
        for m, w, r in zip(cfg.sa_points, cfg.sa_widths, cfg.sa_radius):
            self.sa.append(SetAbstraction(in_dim, w, r, cfg.num_neighbors, num_centroids=m, num_layers=2,
                                          pool_norm=cfg.pool_norm))
            in_dim = w
        self.global_mlp = mlp([in_dim + 3, cfg.fused_dim], last_act=False)

    @torch.no_grad()
    def plan(self, xyz: Tensor) -> dict[str, Tensor]:
        """The set abstractions' neighbour indices, from the points alone: xyz (B, N, 3) → ``fu{i}_centres`` (B, M_i)
        and ``fu{i}_ball`` (B, M_i, k), indices into layer i's input points (what the forward computes without one)."""
        out: dict[str, Tensor] = {}
        p = xyz
        for i, sa in enumerate(self.sa):
            centres, ball, _ = sa.neighbourhood(p)
            out[f"fu{i}_centres"], out[f"fu{i}_ball"] = centres, ball
            p = group(p, centres.unsqueeze(-1)).squeeze(2)
        return out

    def forward(self, xyz: Tensor, point_features: Tensor, lang_emb: Tensor, proprio: Tensor,
                semantic_features: Tensor | None = None, plan: Mapping[str, Tensor] | None = None) -> Tensor:
        """``plan``: :meth:`plan` of ``xyz`` computed beforehand (leading shape as xyz's), used instead of searching."""
        if xyz.dim() < 2 or xyz.shape[-1] != 3:
            raise ValueError(f"expected xyz of shape (..., N, 3), got {tuple(xyz.shape)}")
        lead, N = xyz.shape[:-2], xyz.shape[-2]
        if point_features.shape != (*lead, N, self.point_dim):
            raise ValueError(f"expected point_features of shape {(*lead, N, self.point_dim)}, got {tuple(point_features.shape)}")
        if not self.semantic_dim and semantic_features is not None:
            raise ValueError("this fusion decoder was built without semantic features (semantic_dim=0) but got some")
        if self.semantic_dim:
            if semantic_features is None:
                raise ValueError(f"this fusion decoder expects semantic_features of shape {(*lead, N, self.semantic_dim)}, got None")
            if semantic_features.shape != (*lead, N, self.semantic_dim):
                raise ValueError(f"expected semantic_features of shape {(*lead, N, self.semantic_dim)}, got {tuple(semantic_features.shape)}")
        if lang_emb.shape != (*lead, self.language_embed_dim):
            raise ValueError(f"expected lang_emb of shape {(*lead, self.language_embed_dim)}, got {tuple(lang_emb.shape)}")
        if proprio.shape != (*lead, self.proprio_in_dim):
            raise ValueError(f"expected proprio of shape {(*lead, self.proprio_in_dim)}, got {tuple(proprio.shape)}")
        xyz = xyz.reshape(-1, N, 3)
        B = xyz.shape[0]
        lang = self.language_proj(lang_emb.reshape(B, -1))
        prop = self.proprio_proj(proprio.reshape(B, -1))
        parts = [point_features.reshape(B, N, -1)]
        if self.semantic_dim:
            parts.insert(0, semantic_features.reshape(B, N, -1).to(point_features.dtype))
        # the first set abstraction reads [v_s, v_p, lang, proprio] per point; lang and proprio are the same at every
        # point, so they enter its first layer once per sample (SetAbstraction's ``constant``), not as N copies
        h = torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]
        constant = torch.cat([lang, prop], dim=-1)
        plan = flatten_plan(plan, lead, "fu") if plan is not None else self.plan(xyz)
        p = xyz
        for i, sa in enumerate(self.sa):
            p, h = sa(p, h, constant, neighbours=(plan[f"fu{i}_centres"], plan[f"fu{i}_ball"]))
            constant = None
        rel = p - p.mean(dim=1, keepdim=True)
        v_f = self.global_mlp(torch.cat([rel, h], dim=-1)).amax(dim=1)
        return v_f.reshape(*lead, -1)
