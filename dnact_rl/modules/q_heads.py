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
  preset uses it; the paper preset keeps ``"mlp"``; docs/paper-vs-code.md gives the reason).

Language that selects (departures from the paper, flags the tiny preset turns on):

* :class:`InstructionWhitening` (``policy.instruction_whitening``) — the sentence embeddings of
  one task's instructions are nearly parallel (MiniLM cosine 0.96 for "turn left / right tap");
  whitening them over the distinct training instructions makes every instruction an equally
  distinct code. Its statistics are buffers, saved with the model.
* ``language_film`` — the instruction code FiLM-modulates every point's hidden feature in the
  point-vote head (``h_i ← h_i ⊙ (1 + γ(l)) + β(l)``), so the instruction decides which points
  win the vote instead of reaching them only through the max-pooled v_f.
* ``pooled_heads`` — the rotation / open / collision MLP also reads ``Σ_i w_i ReLU(h_i)``, the
  point features pooled with the vote's own weights: the features of the object the vote picked.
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


class InstructionWhitening(nn.Module):
    """Instruction embedding (..., L) → code (..., L), whitened over the distinct training instructions.

    :meth:`fit` takes the embeddings of the training instructions; with ``M`` distinct ones,
    centred ``E = U S Vᵀ`` (rank ``r ≤ M − 1``), the code is ``(e − μ) V_r diag(√(M/r) / S_r) V_rᵀ``:
    the training instructions get unit mean squared norm and equal pairwise distances (a
    regular simplex), however close their raw embeddings were. Directions no training
    instruction spans are dropped. One instruction (``M = 1``) gives the zero code.
    ``mean`` (L,), ``matrix`` (L, L) and ``fitted`` () are persistent buffers, saved with the
    model; before :meth:`fit` (an untrained model) the map is the identity.
    """

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = int(dim)
        self.register_buffer("mean", torch.zeros(self.dim))
        self.register_buffer("matrix", torch.eye(self.dim))
        self.register_buffer("fitted", torch.zeros(()))

    @torch.no_grad()
    def fit(self, embeddings: Tensor, tol: float = 1e-6) -> "InstructionWhitening":
        """Set the statistics from ``embeddings (n, L)`` (repeated rows count once)."""
        if embeddings.dim() != 2 or embeddings.shape[-1] != self.dim:
            raise ValueError(f"expected instruction embeddings of shape (n, {self.dim}), got {tuple(embeddings.shape)}")
        if embeddings.shape[0] == 0:
            raise ValueError("cannot fit the instruction whitening on zero instructions")
        distinct = torch.unique(embeddings.detach().to(torch.float64).cpu(), dim=0)
        M = distinct.shape[0]
        mean = distinct.mean(0)
        _, S, Vh = torch.linalg.svd(distinct - mean, full_matrices=False)
        keep = S > tol * max(float(S.max()) if S.numel() else 0.0, 1e-12)
        r = int(keep.sum())
        V = Vh[keep].T  # (L, r)
        matrix = (V * ((M / r) ** 0.5 / S[keep])) @ V.T if r else torch.zeros(self.dim, self.dim, dtype=torch.float64)
        self.mean.copy_(mean.to(self.mean))
        self.matrix.copy_(matrix.to(self.matrix))
        self.fitted.fill_(1.0)
        return self

    def forward(self, lang_emb: Tensor) -> Tensor:
        if lang_emb.shape[-1] != self.dim:
            raise ValueError(f"expected lang_emb of shape (..., {self.dim}), got {tuple(lang_emb.shape)}")
        return (lang_emb.to(self.matrix.dtype) - self.mean) @ self.matrix


class PointVoteTranslationHead(nn.Module):
    """Q_trans by voting over points: ``v_f (..., D_f), xyz (..., N, 3), point_features (..., N, D_p)[, lang (..., L)]
    → (translation (..., 3), pooled (..., H), logits (..., N))``.

    Per point i: ``h_i = W_p f_i + W_f v_f``, with a language code ``h_i ← h_i ⊙ (1 + γ(l)) + β(l)``
    (FiLM, ``film_dim > 0``; γ, β start at zero); an MLP of ``ReLU(h_i)`` gives a score s_i
    and an offset ``o_i = max_offset · tanh(·)`` (metres); the translation is
    ``Σ_i softmax(s)_i (x_i + o_i)``, so it stays within ``max_offset`` of the points' hull.
    ``pooled = Σ_i softmax(s)_i ReLU(h_i)`` is the vote-weighted point feature; ``logits`` are the s_i.
    """

    def __init__(self, in_dim: int, point_dim: int, hidden_dim: int, max_offset: float, film_dim: int = 0) -> None:
        super().__init__()
        if point_dim <= 0:
            raise ValueError(f"point-vote translation needs per-point features (point_dim > 0), got {point_dim}")
        if max_offset <= 0:
            raise ValueError(f"max_offset must be > 0, got {max_offset}")
        self.point_dim, self.max_offset, self.film_dim = point_dim, float(max_offset), int(film_dim)
        self.hidden_dim = hidden_dim
        self.point_proj = nn.Linear(point_dim, hidden_dim)
        self.fused_proj = nn.Linear(in_dim, hidden_dim)
        self.film = None
        if self.film_dim:
            self.film = nn.Linear(self.film_dim, 2 * hidden_dim)
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)
        self.mlp = nn.Sequential(nn.ReLU(inplace=False), nn.Linear(hidden_dim, hidden_dim), nn.ReLU(inplace=True),
                                 nn.Linear(hidden_dim, 4))

    def forward(self, fused: Tensor, xyz: Tensor, point_features: Tensor, lang: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        lead = fused.shape[:-1]
        if xyz.shape[:-2] != lead or xyz.shape[-1] != 3:
            raise ValueError(f"expected points of shape {(*lead, 'N', 3)}, got {tuple(xyz.shape)}")
        if point_features.shape != (*xyz.shape[:-1], self.point_dim):
            raise ValueError(f"expected point features of shape {(*xyz.shape[:-1], self.point_dim)}, got {tuple(point_features.shape)}")
        features = point_features.to(fused.dtype)
        if self.film is None:
            h = self.point_proj(features) + self.fused_proj(fused).unsqueeze(-2)
        else:
            if lang is None or lang.shape != (*lead, self.film_dim):
                raise ValueError(f"expected a language code of shape {(*lead, self.film_dim)} for FiLM, "
                                 f"got {None if lang is None else tuple(lang.shape)}")
            h = self._film_hidden(features, fused, lang.to(fused.dtype))
        xyz = xyz.to(torch.promote_types(fused.dtype, torch.float32))
        r = torch.relu(h)  # ReLU(h_i): read by the score / offset MLP (its first layer) and by the pooled feature
        out = self.mlp[1:](r).to(xyz.dtype)  # scores and offsets at the coordinates' precision (float32 under autocast)
        weights = torch.softmax(out[..., 0], dim=-1).unsqueeze(-2)  # (..., 1, N)
        votes = xyz + self.max_offset * torch.tanh(out[..., 1:].contiguous())  # strided tanh: 5x slower on CPU
        pooled = (weights.to(r.dtype) @ r).squeeze(-2)  # Σ_i w_i ReLU(h_i) as one batched matmul, no (..., N, H) product
        with torch.autocast(xyz.device.type, enabled=False):  # the translation itself never in bfloat16 (~2 mm at 0.5 m)
            translation = (weights @ votes).squeeze(-2)
        return translation, pooled, out[..., 0]

    def _film_hidden(self, features: Tensor, fused: Tensor, lang: Tensor) -> Tensor:
        """``h_i = (W_p f_i + b_p + W_f v_f) ⊙ (1 + γ) + β`` as one batched matmul-add: (1 + γ) folded into a
        per-sample copy of W_p (D × H, small) instead of two more passes over the (..., N, H) hidden features.
        features (..., N, D), fused (..., D_f), lang (..., L) → h (..., N, H)."""
        gamma, beta = self.film(lang).chunk(2, dim=-1)
        scale = 1 + gamma  # (..., H)
        offset = (self.fused_proj(fused) + self.point_proj.bias) * scale + beta  # (..., H)
        weight = self.point_proj.weight.t() * scale.unsqueeze(-2)  # (..., D, H)
        lead, (N, D) = fused.shape[:-1], features.shape[-2:]
        h = torch.baddbmm(offset.reshape(-1, 1, self.hidden_dim), features.reshape(-1, N, D), weight.reshape(-1, D, self.hidden_dim))
        return h.reshape(*lead, N, self.hidden_dim)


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
    """The Q heads: ``v_f (..., D_f)[, xyz (..., N, 3), rgb (..., N, 3), v_p (..., N, D_p)[, v_s (..., N, D_s)][, lang (..., L)]]
    → (q_trans (..., 3), q_rot (..., 3, R), q_open (..., 2), q_collision (..., 2)[, vote_logits (..., N)])``
    (``vote_logits`` with ``translation="point_vote"`` only).

    Args:
        translation: ``"mlp"`` (paper, reads v_f only) or ``"point_vote"`` (also reads the
            points and their features: colour, v_p, and v_s when ``semantic_dim > 0``).
        point_dim, semantic_dim: D_p and D_s for ``"point_vote"``.
        vote_offset: largest offset (m) a point may propose.
        film_dim: L of the instruction code that FiLM-modulates the vote (0 = none).
        pooled_heads: the rotation / open / collision MLP also reads the vote-pooled point feature.
    """

    def __init__(self, in_dim: int, hidden_dim: int, rotation_bins: int, bounds: Sequence[Sequence[float]],
                 translation: str = "mlp", point_dim: int = 0, semantic_dim: int = 0, vote_offset: float = 0.1,
                 film_dim: int = 0, pooled_heads: bool = False) -> None:
        super().__init__()
        if translation not in ("mlp", "point_vote"):
            raise ValueError(f"translation must be 'mlp' or 'point_vote', got {translation!r}")
        if translation == "mlp" and (film_dim or pooled_heads):
            raise ValueError("language FiLM and pooled heads need translation='point_vote' (they act on the vote)")
        self.in_dim, self.mode, self.semantic_dim = in_dim, translation, semantic_dim
        self.film_dim, self.pooled_heads = int(film_dim), bool(pooled_heads)
        if translation == "mlp":
            self.translation = TranslationHead(in_dim, hidden_dim, bounds)
        else:
            self.translation = PointVoteTranslationHead(in_dim, 3 + point_dim + semantic_dim, hidden_dim, vote_offset, film_dim)
        self.discrete = DiscreteActionHead(in_dim + (hidden_dim if pooled_heads else 0), hidden_dim, rotation_bins)

    def forward(self, fused: Tensor, xyz: Tensor | None = None, point_rgb: Tensor | None = None,
                point_features: Tensor | None = None, semantic_features: Tensor | None = None,
                lang: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor] | tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        if fused.shape[-1] != self.in_dim:
            raise ValueError(f"expected fused_feature of shape (..., {self.in_dim}), got {tuple(fused.shape)}")
        if self.mode == "mlp":
            return (self.translation(fused), *self.discrete(fused))
        if xyz is None or point_rgb is None or point_features is None:
            raise ValueError("point_vote translation needs the points, their colours and their point features (got None)")
        if point_rgb.shape != xyz.shape:
            raise ValueError(f"expected point_rgb of shape {tuple(xyz.shape)} (like the points), got {tuple(point_rgb.shape)}")
        parts = [point_rgb.to(point_features.dtype), point_features]
        if self.semantic_dim:
            if semantic_features is None:
                raise ValueError(f"point_vote translation built with semantic_dim={self.semantic_dim} needs semantic_features (got None)")
            parts.append(semantic_features.to(point_features.dtype))
        q_trans, pooled, logits = self.translation(fused, xyz, torch.cat(parts, dim=-1), lang)
        q_rot, q_open, q_collision = self.discrete(torch.cat([fused, pooled], dim=-1) if self.pooled_heads else fused)
        return q_trans, q_rot, q_open, q_collision, logits
