"""Noise predictor ε_θ(v_f, a^k_T, k): a FiLM-conditioned 1-D UNet over the action sequence.

Paper (Appendix "Noise Predictor"): a U-Net for 1-D inputs with conditional inputs.
Encoder: conditional residual blocks, each two ``Conv1d → GroupNorm → Mish``, followed by a
``Conv1d`` (stride 2) downsampling; decoder: the same with ``ConvTranspose1d`` upsampling;
final ``Conv1d → GroupNorm → Mish`` and ``Conv1d``. The condition — the fused feature v_f
and the diffusion step ``k`` — modulates every block through FiLM, ``γ·x + β`` with
``(γ, β)`` predicted from the condition (after the block's first convolution, as Diffusion
Policy does). diffusers' ``UNet1DModel`` has no such conditioning input, hence this module;
the noise *schedule* is :func:`ddpm_scheduler`, which the loss and the sampler both build.

Dimensions: ``T`` horizon (action sequence length; must be divisible by
``2**(len(down_dims) - 1)``), ``D_a`` action size (9), ``D_f`` condition size (v_f).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from dnact_rl.config import DiffusionConfig


class SinusoidalStepEmbedding(nn.Module):
    """Diffusion step ``k`` (...,) → (..., dim) sinusoidal embedding (Transformer style)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"expected an even step embedding size, got {dim}")
        self.dim = dim

    def forward(self, k: Tensor) -> Tensor:
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device, dtype=torch.float32) / max(1, half - 1))
        args = k.to(torch.float32).unsqueeze(-1) * freqs
        return torch.cat([args.sin(), args.cos()], dim=-1)


class Conv1dBlock(nn.Module):
    """``Conv1d → GroupNorm → Mish``: (B, C_in, T) → (B, C_out, T)."""

    def __init__(self, in_dim: int, out_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(in_dim, out_dim, kernel_size, padding=kernel_size // 2),
                                   nn.GroupNorm(n_groups, out_dim), nn.Mish())

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two :class:`Conv1dBlock` with FiLM after the first and a residual connection.

    Forward: ``x (B, C_in, T), cond (B, D_c) → (B, C_out, T)``;
    ``FiLM(h) = γ·h + β`` with ``(γ, β) = Linear(Mish(cond))``.
    """

    def __init__(self, in_dim: int, out_dim: int, cond_dim: int, kernel_size: int, n_groups: int) -> None:
        super().__init__()
        self.block1 = Conv1dBlock(in_dim, out_dim, kernel_size, n_groups)
        self.block2 = Conv1dBlock(out_dim, out_dim, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_dim))
        self.residual = nn.Conv1d(in_dim, out_dim, 1) if in_dim != out_dim else nn.Identity()
        self.out_dim = out_dim

    def forward(self, x: Tensor, cond: Tensor | None = None, film: Tensor | None = None) -> Tensor:
        """``film`` (B, 2·C_out): this block's ``Linear(Mish(cond))`` computed by the caller (the UNet computes every
        block's at once); otherwise from ``cond``."""
        h = self.block1(x)
        if film is None:
            if cond is None:
                raise ValueError("ConditionalResidualBlock1D needs cond or film")
            film = self.film(cond)
        gamma, beta = film.unsqueeze(-1).chunk(2, dim=1)
        h = gamma * h + beta
        return self.block2(h) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """ε_θ: FiLM-conditioned 1-D UNet.

    Args:
        action_dim: D_a (9 for the keyframe action).
        cond_dim: D_f, size of the fused feature v_f.
        cfg: :class:`~dnact_rl.config.DiffusionConfig` (``down_dims``, ``kernel_size``,
            ``n_groups``, ``step_embed_dim``).

    Forward:
        ``noisy_actions (..., T, D_a), timesteps (...,) int, cond (..., D_f) → ε̂ (..., T, D_a)``.
    """

    def __init__(self, action_dim: int, cond_dim: int, cfg: DiffusionConfig) -> None:
        super().__init__()
        self.action_dim, self.cond_dim, self.cfg = action_dim, cond_dim, cfg
        d = cfg.step_embed_dim
        self.step_encoder = nn.Sequential(SinusoidalStepEmbedding(d), nn.Linear(d, 4 * d), nn.Mish(), nn.Linear(4 * d, d))
        c = cfg.cond_embed_dim
        # [step embedding, v_f] is projected once; every block's FiLM layer reads this projection
        self.cond_encoder = nn.Sequential(nn.Linear(d + cond_dim, c), nn.Mish(), nn.Linear(c, c))
        k, g = cfg.kernel_size, cfg.n_groups
        dims = [action_dim, *cfg.down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([
                ConditionalResidualBlock1D(a, b, c, k, g),
                ConditionalResidualBlock1D(b, b, c, k, g),
                nn.Conv1d(b, b, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = cfg.down_dims[-1]
        self.mid = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, c, k, g), ConditionalResidualBlock1D(mid, mid, c, k, g)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):  # each decoder level undoes one downsampling
            self.up.append(nn.ModuleList([
                ConditionalResidualBlock1D(2 * b, a, c, k, g),
                ConditionalResidualBlock1D(a, a, c, k, g),
                nn.ConvTranspose1d(a, a, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(Conv1dBlock(cfg.down_dims[0], cfg.down_dims[0], k, g), nn.Conv1d(cfg.down_dims[0], action_dim, 1))
        self.horizon_multiple = 2 ** (len(cfg.down_dims) - 1)

    def films(self, c: Tensor) -> list[Tensor]:
        """Every residual block's FiLM output ``Linear_i(Mish(c))`` (B, 2·C_i), in the forward's order, as one Mish and
        one matmul over the blocks' stacked weights: the same function as each block's own ``film`` (its parameters
        stay per block) in 2 ops instead of 16."""
        blocks = _residual_blocks(self)
        weight = torch.cat([b.film[1].weight for b in blocks])
        bias = torch.cat([b.film[1].bias for b in blocks])
        out = nn.functional.linear(nn.functional.mish(c), weight, bias)
        return list(out.split([b.film[1].out_features for b in blocks], dim=-1))

    def forward(self, noisy_actions: Tensor, timesteps: Tensor, cond: Tensor) -> Tensor:
        if noisy_actions.dim() < 2 or noisy_actions.shape[-1] != self.action_dim:
            raise ValueError(f"expected noisy_actions of shape (..., T, {self.action_dim}), got {tuple(noisy_actions.shape)}")
        lead, T = noisy_actions.shape[:-2], noisy_actions.shape[-2]
        if T % self.horizon_multiple:
            raise ValueError(f"expected an action horizon T divisible by {self.horizon_multiple} "
                             f"(2**(len(diffusion.down_dims)-1)), got T={T}")
        if cond.shape != (*lead, self.cond_dim):
            raise ValueError(f"expected cond of shape {(*lead, self.cond_dim)}, got {tuple(cond.shape)}")
        timesteps = torch.as_tensor(timesteps, device=noisy_actions.device)
        if timesteps.dim() == 0:
            timesteps = timesteps.expand(lead)
        if timesteps.shape != lead:
            raise ValueError(f"expected timesteps of shape {tuple(lead)}, got {tuple(timesteps.shape)}")
        x = noisy_actions.reshape(-1, T, self.action_dim).transpose(1, 2)  # (B, D_a, T)
        embedding, *step_mlp = self.step_encoder  # sinusoids in float32, then the parameters' dtype
        step = embedding(timesteps.reshape(-1)).to(cond.dtype)
        for layer in step_mlp:
            step = layer(step)
        c = self.cond_encoder(torch.cat([step, cond.reshape(-1, self.cond_dim)], dim=-1))
        film = iter(self.films(c))
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, film=next(film)), film=next(film))
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, film=next(film))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, film=next(film)), film=next(film)))
        x = self.final(x)
        return x.transpose(1, 2).reshape(*lead, T, self.action_dim)


def _residual_blocks(unet: "ConditionalUnet1D") -> list[ConditionalResidualBlock1D]:
    """The UNet's residual blocks in the order its forward applies them."""
    blocks = [b for res1, res2, _ in unet.down for b in (res1, res2)] + list(unet.mid)
    return blocks + [b for res1, res2, _ in unet.up for b in (res1, res2)]


def ddpm_scheduler(cfg: DiffusionConfig):
    """The one DDPM noise schedule (diffusers ``DDPMScheduler``) the loss noises with and the sampler denoises with:
    ``num_train_timesteps``, ``beta_schedule``, ε-prediction, samples clipped to [-1, 1] (the normalised action range;
    clipping acts only in ``step``, not in ``add_noise``)."""
    from diffusers import DDPMScheduler

    return DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                         prediction_type="epsilon", clip_sample=True, clip_sample_range=1.0)
