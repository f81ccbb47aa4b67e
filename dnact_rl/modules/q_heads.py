"""Policy MLP: Q_trans, Q_rot, Q_open, Q_collision from the fused feature v_f.

Paper (Appendix "Policy MLP"): the translation output has its own MLP; rotation,
collision and gripper-open share another. Translation is a continuous 3-D coordinate
(L1 loss); rotation is 72 bins of 5° per Euler axis, open and collision are 2-way logits
(cross-entropy).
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
    """The Q heads: ``v_f (..., D_f) → (q_trans (..., 3), q_rot (..., 3, R), q_open (..., 2), q_collision (..., 2))``."""

    def __init__(self, in_dim: int, hidden_dim: int, rotation_bins: int, bounds: Sequence[Sequence[float]]) -> None:
        super().__init__()
        self.in_dim = in_dim
        self.translation = TranslationHead(in_dim, hidden_dim, bounds)
        self.discrete = DiscreteActionHead(in_dim, hidden_dim, rotation_bins)

    def forward(self, fused: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if fused.shape[-1] != self.in_dim:
            raise ValueError(f"expected fused_feature of shape (..., {self.in_dim}), got {tuple(fused.shape)}")
        q_rot, q_open, q_collision = self.discrete(fused)
        return self.translation(fused), q_rot, q_open, q_collision
