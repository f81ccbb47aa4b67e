"""Policy MLP: Q_trans, Q_rot, Q_open, Q_collision from the fused feature v_f.

Paper (Appendix "Policy MLP"): the translation output has its own MLP; rotation,
collision and gripper-open share another. Translation is a continuous 3-D coordinate
(L1 loss); rotation is 72 bins of 5° per Euler axis, open and collision are 2-way logits
(cross-entropy).

Two translation heads (``policy.translation``):

* ``"mlp"`` (paper) — :class:`TranslationHead`, an MLP regressing xyz from the global v_f.
* ``"point_vote"`` — :class:`PointVoteTranslationHead`: every sampled point scores itself and
  proposes an offset from its own features (colour, v_p, v_s) joined with v_f; the translation is the
  softmax-weighted mean of ``point + offset``. The same L1 loss trains it. A global regressor
  has to learn the map from a pooled feature to metres from few scenes; voting reads the
  coordinates off the points themselves and is exact under translation of the scene (the tiny
  preset uses it; the paper preset keeps ``"mlp"``; README gives the measured difference).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn


def _mlp(in_dim: int, hidden_dim: int, out_dim: int, num_hidden: int = 2) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(num_hidden):
        layers += [nn.Linear(d, hidden_dim), nn.LayerNorm(hidden_dim), nn.ReLU(inplace=True)]
        d = hidden_dim
    layers.append(nn.Linear(d, out_dim))
    return nn.Sequential(*layers)


class TranslationHead(nn.Module):
    """Q_trans: v_f (..., D_f) → translation (..., 3) in world metres.

    The MLP predicts a point in the normalised workspace cube ``[-1, 1]³`` and the fixed
    affine map of the workspace ``bounds`` turns it into metres (no clamping), so the
    network works at unit scale whatever the workspace size.
    """

    def __init__(self, in_dim: int, hidden_dim: int, bounds: Sequence[Sequence[float]]) -> None:
        super().__init__()
        self.mlp = _mlp(in_dim, hidden_dim, 3)
        b = torch.as_tensor(bounds, dtype=torch.float32)
        if b.shape != (2, 3):
            raise ValueError(f"expected bounds of shape (2, 3), got {tuple(b.shape)}")
        self.register_buffer("centre", (b[0] + b[1]) / 2, persistent=False)
        self.register_buffer("half_extent", (b[1] - b[0]) / 2, persistent=False)

    def forward(self, fused: Tensor) -> Tensor:
        return self.centre + self.half_extent * self.mlp(fused)


class PointVoteTranslationHead(nn.Module):
    """Q_trans by voting over points: ``v_f (..., D_f), xyz (..., N, 3), point_features (..., N, D_p) → (..., 3)``.

    Per point i: ``h_i = ReLU(W_p f_i + W_f v_f)`` then an MLP gives a score s_i and an
    offset ``o_i = max_offset · tanh(·)`` (metres); the translation is
    ``Σ_i softmax(s)_i (x_i + o_i)``, so it stays within ``max_offset`` of the points' hull.
    """

    def __init__(self, in_dim: int, point_dim: int, hidden_dim: int, max_offset: float) -> None:
        super().__init__()
        if point_dim <= 0:
            raise ValueError(f"point-vote translation needs per-point features (point_dim > 0), got {point_dim}")
        if max_offset <= 0:
            raise ValueError(f"max_offset must be > 0, got {max_offset}")
        self.point_dim, self.max_offset = point_dim, float(max_offset)
        self.point_proj = nn.Linear(point_dim, hidden_dim)
        self.fused_proj = nn.Linear(in_dim, hidden_dim)
        self.mlp = nn.Sequential(nn.ReLU(inplace=False), nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True),
                                 nn.Linear(hidden_dim, 4))

    def forward(self, fused: Tensor, xyz: Tensor, point_features: Tensor) -> Tensor:
        lead = fused.shape[:-1]
        if xyz.shape[:-2] != lead or xyz.shape[-1] != 3:
            raise ValueError(f"expected points of shape {(*lead, 'N', 3)}, got {tuple(xyz.shape)}")
        if point_features.shape != (*xyz.shape[:-1], self.point_dim):
            raise ValueError(f"expected point features of shape {(*xyz.shape[:-1], self.point_dim)}, got {tuple(point_features.shape)}")
        h = self.point_proj(point_features.to(fused.dtype)) + self.fused_proj(fused).unsqueeze(-2)
        out = self.mlp(h)
        weights = torch.softmax(out[..., 0], dim=-1).unsqueeze(-1)
        votes = xyz.to(fused.dtype) + self.max_offset * torch.tanh(out[..., 1:])
        return (weights * votes).sum(dim=-2)


class DiscreteActionHead(nn.Module):
    """Shared MLP for Q_rot (..., 3, R), Q_open (..., 2) and Q_collision (..., 2) from v_f (..., D_f)."""

    def __init__(self, in_dim: int, hidden_dim: int, rotation_bins: int) -> None:
        super().__init__()
        self.rotation_bins = rotation_bins
        self.mlp = _mlp(in_dim, hidden_dim, 3 * rotation_bins + 4)

    def forward(self, fused: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        out = self.mlp(fused)
        R = self.rotation_bins
        q_rot = out[..., : 3 * R].unflatten(-1, (3, R))
        return q_rot, out[..., 3 * R: 3 * R + 2], out[..., 3 * R + 2:]


class PolicyMLP(nn.Module):
    """The Q heads: ``v_f (..., D_f)[, xyz (..., N, 3), rgb (..., N, 3), v_p (..., N, D_p)[, v_s (..., N, D_s)]]
    → (q_trans (..., 3), q_rot (..., 3, R), q_open (..., 2), q_collision (..., 2))``.

    Args:
        translation: ``"mlp"`` (paper, reads v_f only) or ``"point_vote"`` (also reads the
            points and their features: colour, v_p, and v_s when ``semantic_dim > 0``).
        point_dim, semantic_dim: D_p and D_s for ``"point_vote"``.
        vote_offset: largest offset (m) a point may propose.
    """

    def __init__(self, in_dim: int, hidden_dim: int, rotation_bins: int, bounds: Sequence[Sequence[float]],
                 translation: str = "mlp", point_dim: int = 0, semantic_dim: int = 0, vote_offset: float = 0.1) -> None:
        super().__init__()
        if translation not in ("mlp", "point_vote"):
            raise ValueError(f"translation must be 'mlp' or 'point_vote', got {translation!r}")
        self.in_dim, self.mode, self.semantic_dim = in_dim, translation, semantic_dim
        if translation == "mlp":
            self.translation = TranslationHead(in_dim, hidden_dim, bounds)
        else:
            self.translation = PointVoteTranslationHead(in_dim, 3 + point_dim + semantic_dim, hidden_dim, vote_offset)
        self.discrete = DiscreteActionHead(in_dim, hidden_dim, rotation_bins)

    def forward(self, fused: Tensor, xyz: Tensor | None = None, point_rgb: Tensor | None = None,
                point_features: Tensor | None = None, semantic_features: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if fused.shape[-1] != self.in_dim:
            raise ValueError(f"expected fused_feature of shape (..., {self.in_dim}), got {tuple(fused.shape)}")
        q_rot, q_open, q_collision = self.discrete(fused)
        if self.mode == "mlp":
            return self.translation(fused), q_rot, q_open, q_collision
        if xyz is None or point_rgb is None or point_features is None:
            raise ValueError("point_vote translation needs the points, their colours and their point features (got None)")
        if point_rgb.shape != xyz.shape:
            raise ValueError(f"expected point_rgb of shape {tuple(xyz.shape)} (like the points), got {tuple(point_rgb.shape)}")
        parts = [point_rgb.to(point_features.dtype), point_features]
        if self.semantic_dim:
            if semantic_features is None:
                raise ValueError(f"point_vote translation built with semantic_dim={self.semantic_dim} needs semantic_features (got None)")
            parts.append(semantic_features.to(point_features.dtype))
        return self.translation(fused, xyz, torch.cat(parts, dim=-1)), q_rot, q_open, q_collision
