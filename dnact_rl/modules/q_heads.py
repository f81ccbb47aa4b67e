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
* ``rotation_attention`` — and :class:`VoteCrossAttention`'s read of every point from the voted location
  (relative positions ``x_i − t``, as Act3D's ghost points and 3D Diffuser Actor attend to the scene): where the
  other objects lie relative to the chosen place, which local point features and a max-pooled v_f do not say.
"""
from __future__ import annotations

import math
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


class VoteCrossAttention(nn.Module):
    """One cross-attention read of the scene from the voted location:
    ``query (..., D_q), xyz (..., N, 3), point_features (..., N, D_p), location (..., 3) → (..., H)``.

    One query token per sample, ``q = W_q query`` (the vote-pooled feature, and the instruction code where FiLM
    reads one). Per point i, with ``u_i = (x_i − t) / scale`` (t = ``location``, the voted translation) and the
    Fourier features ``φ(u) = [sin(π f u), cos(π f u)]`` for f in ``frequencies`` (6·F values):
    ``k_i = W_k f_i + P_k φ(u_i)``, ``v_i = W_v f_i + P_v φ(u_i) + b_v`` (f_i the point's colour, v_p, v_s: the
    vote's input). ``num_heads``-head attention, each head's softmax over the N points, then ``W_o``.

    Keys and values are linear in the point's inputs, so each head's scores are ``f_i · W_kᵀq_h + φ_i · P_kᵀq_h``
    and its read is ``W_v Σ_i a_i f_i + P_v Σ_i a_i φ_i + b_v``: the (..., N, H) keys and values are never formed
    (a key bias would shift every score of a head equally; the softmax drops it, so there is none).
    The output depends on the points only through ``x_i − t`` (moving every point and t together leaves it
    unchanged) and not on their order. ``x_i − t``, φ, the position part of the scores, the softmax and the
    position part of the read are float32 (or the model's precision) even under autocast; the feature
    projections may run in bfloat16. The caller detaches t where the rotation loss must not move the translation.
    """

    def __init__(self, query_dim: int, point_dim: int, hidden_dim: int, num_heads: int = 4,
                 frequencies: Sequence[float] = (1.0, 2.0, 4.0, 8.0), scale: float = 0.3) -> None:
        super().__init__()
        if hidden_dim % num_heads:
            raise ValueError(f"hidden_dim must be divisible by num_heads={num_heads}, got {hidden_dim}")
        if scale <= 0:
            raise ValueError(f"scale must be > 0 (metres), got {scale}")
        if len(frequencies) == 0:
            raise ValueError("expected at least one Fourier frequency, got none")
        self.query_dim, self.point_dim, self.hidden_dim, self.num_heads = int(query_dim), int(point_dim), int(hidden_dim), int(num_heads)
        self.scale = float(scale)
        self.register_buffer("angular", math.pi * torch.as_tensor(frequencies, dtype=torch.float32), persistent=False)
        head_of_channel = torch.arange(hidden_dim).div(hidden_dim // num_heads, rounding_mode="floor")
        self.register_buffer("head_blocks", (head_of_channel.unsqueeze(-1) == torch.arange(num_heads)).float(), persistent=False)  # (H, heads)
        position_dim = 6 * len(frequencies)
        self.query = nn.Linear(self.query_dim, hidden_dim)  # W_q
        self.key_features = nn.Linear(self.point_dim, hidden_dim, bias=False)  # W_k
        self.key_position = nn.Linear(position_dim, hidden_dim, bias=False)  # P_k
        self.value_features = nn.Linear(self.point_dim, hidden_dim)  # W_v, b_v
        self.value_position = nn.Linear(position_dim, hidden_dim, bias=False)  # P_v
        self.out = nn.Linear(hidden_dim, hidden_dim)  # W_o

    def relative_position_features(self, xyz: Tensor, location: Tensor) -> Tensor:
        """φ((x_i − t) / scale): xyz (..., N, 3), location (..., 3) → (..., N, 6·F), at float32 or above."""
        dtype = torch.promote_types(torch.promote_types(xyz.dtype, location.dtype), torch.float32)
        with torch.autocast(xyz.device.type, enabled=False):
            u = (xyz.to(dtype) - location.to(dtype).unsqueeze(-2)) / self.scale
            angles = (u.unsqueeze(-1) * self.angular.to(dtype)).flatten(-2)  # (..., N, 3·F)
            return torch.cat([angles.sin(), angles.cos()], dim=-1)

    def forward(self, query: Tensor, xyz: Tensor, point_features: Tensor, location: Tensor) -> Tensor:
        lead = query.shape[:-1]
        if query.shape[-1] != self.query_dim:
            raise ValueError(f"expected a query of shape (..., {self.query_dim}), got {tuple(query.shape)}")
        if xyz.shape[:-2] != lead or xyz.shape[-1] != 3:
            raise ValueError(f"expected points of shape {(*lead, 'N', 3)}, got {tuple(xyz.shape)}")
        if point_features.shape != (*xyz.shape[:-1], self.point_dim):
            raise ValueError(f"expected point features of shape {(*xyz.shape[:-1], self.point_dim)}, got {tuple(point_features.shape)}")
        if location.shape != (*lead, 3):
            raise ValueError(f"expected a location of shape {(*lead, 3)}, got {tuple(location.shape)}")
        N, H, heads = xyz.shape[-2], self.hidden_dim, self.num_heads
        dtype = self.key_position.weight.dtype  # the model's precision, for the geometric path
        phi = self.relative_position_features(xyz, location).reshape(-1, N, self.key_position.in_features).to(dtype)
        features = point_features.reshape(-1, N, self.point_dim).to(self.key_features.weight.dtype)
        q = self.query(query).reshape(-1, H, 1) * self.head_blocks.to(dtype)  # (B*, H, heads): q_h in head h's block
        scores = torch.bmm(features, torch.matmul(self.key_features.weight.t(), q))  # (B*, N, heads): f_i · W_kᵀ q_h
        with torch.autocast(xyz.device.type, enabled=False):
            scores = scores.to(dtype) + torch.bmm(phi, torch.matmul(self.key_position.weight.t(), q.to(dtype)))  # + φ_i · P_kᵀ q_h
            attention = torch.softmax(scores * (H // heads) ** -0.5, dim=-2).transpose(1, 2)  # (B*, heads, N)
            read_position = self.value_position(torch.bmm(attention, phi))  # (B*, heads, H): P_v Σ_i a_i φ_i
        read = self.value_features(torch.bmm(attention.to(features.dtype), features)) + read_position  # (B*, heads, H)
        attended = (read * self.head_blocks.t().to(read.dtype)).sum(-2)  # (B*, H): head h keeps its own block
        return self.out(attended.reshape(*lead, H))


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
        rotation_attention: and the :class:`VoteCrossAttention` read from the voted translation (detached: the
            rotation / open / collision losses do not move it) with the query ``[pooled ; lang]`` (``lang`` where
            ``film_dim > 0``); needs ``pooled_heads``. The shared MLP's input grows by ``hidden_dim``.
    """

    def __init__(self, in_dim: int, hidden_dim: int, rotation_bins: int, bounds: Sequence[Sequence[float]],
                 translation: str = "mlp", point_dim: int = 0, semantic_dim: int = 0, vote_offset: float = 0.1,
                 film_dim: int = 0, pooled_heads: bool = False, rotation_attention: bool = False) -> None:
        super().__init__()
        if translation not in ("mlp", "point_vote"):
            raise ValueError(f"translation must be 'mlp' or 'point_vote', got {translation!r}")
        if translation == "mlp" and (film_dim or pooled_heads):
            raise ValueError("language FiLM and pooled heads need translation='point_vote' (they act on the vote)")
        if rotation_attention and not pooled_heads:
            raise ValueError("rotation attention needs translation='point_vote' and pooled_heads=True (its query is the vote-pooled feature)")
        self.in_dim, self.mode, self.semantic_dim = in_dim, translation, semantic_dim
        self.film_dim, self.pooled_heads = int(film_dim), bool(pooled_heads)
        if translation == "mlp":
            self.translation = TranslationHead(in_dim, hidden_dim, bounds)
        else:
            self.translation = PointVoteTranslationHead(in_dim, 3 + point_dim + semantic_dim, hidden_dim, vote_offset, film_dim)
        extra = (hidden_dim if pooled_heads else 0) + (hidden_dim if rotation_attention else 0)
        self.discrete = DiscreteActionHead(in_dim + extra, hidden_dim, rotation_bins)
        self.vote_attention = None
        if rotation_attention:
            self.vote_attention = VoteCrossAttention(hidden_dim + self.film_dim, 3 + point_dim + semantic_dim, hidden_dim)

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
        features = torch.cat(parts, dim=-1)
        q_trans, pooled, logits = self.translation(fused, xyz, features, lang)
        if self.vote_attention is not None:
            query = torch.cat([pooled, lang.to(pooled.dtype)], dim=-1) if self.film_dim else pooled
            read = self.vote_attention(query, xyz, features, q_trans.detach())
            q_rot, q_open, q_collision = self.discrete(torch.cat([fused, pooled, read], dim=-1))
        else:
            q_rot, q_open, q_collision = self.discrete(torch.cat([fused, pooled], dim=-1) if self.pooled_heads else fused)
        return q_trans, q_rot, q_open, q_collision, logits
