"""DNAct training objective: ``L = L_bc + λ_diff · L_diff`` (paper, "Diffusion Models as Representation Learning").

``L_bc = λ_trans |Q_trans − Y_trans|₁ + λ_rot CE(Q_rot, Y_rot) + λ_open CE(Q_open, Y_open)
+ λ_collision CE(Q_collision, Y_collision)`` and ``L_diff = E ‖ε − ε_θ(v_f, a^k_T, k)‖²``
with ``a^k_T`` the normalised action sequence noised to a random DDPM step ``k``
(diffusers ``DDPMScheduler.add_noise``). Both heads read the same fused feature v_f, so the
diffusion gradient reaches the noise predictor, the fusion decoder and PointNeXt — never
the frozen 3D encoder (its features are cached or computed under ``no_grad``).

Reductions: translation L1 is the mean over batch and xyz; rotation CE is the sum over
the three Euler axes of the batch-mean CE (PerAct); open / collision CE are batch means;
the diffusion MSE is the mean over batch, horizon and action dims. Each ``loss_*`` is
already multiplied by its weight (``cfg.loss``: 300 / 1 / 1 / 1 / 5), so the training
loss is their sum.

``loss.rot_smoothing = σ > 0`` (a departure, off at the paper preset) replaces each rotation
bin's one-hot target by a circular Gaussian over the bins (σ in bins): a prediction one bin
(5°) off then costs little more than an exact one, instead of as much as one 180° off.

``loss.vote_heatmap > 0`` (a departure, point-vote head only) adds ``loss_vote``: the cross-entropy
between the vote's softmax over the points (``VOTE_LOGITS``) and ``softmax_i(−|x_i − y|² / 2σ²)`` over the
same points (σ = ``loss.vote_sigma``): the points nearest the target should win the vote, as in
PolarNet's / Act3D's point heatmaps. Without it the L1 loss can be met by every point voting a large
offset, which the few object points never out-vote.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives.common import LossModule

from dnact_rl import keys as K
from dnact_rl.config import DiffusionConfig, LossConfig


def rotation_targets(bins: torch.Tensor, num_bins: int, sigma: float) -> torch.Tensor:
    """Cross-entropy targets of rotation bins ``(n,)``: the bins themselves (``sigma = 0``) or
    ``(n, num_bins)`` circular Gaussians of width ``sigma`` bins centred on them (rows sum to 1)."""
    if sigma <= 0:
        return bins
    d = (torch.arange(num_bins, device=bins.device).unsqueeze(0) - bins.unsqueeze(1)).abs()
    d = torch.minimum(d, num_bins - d).to(torch.float32)
    p = torch.exp(-0.5 * (d / sigma) ** 2)
    return p / p.sum(-1, keepdim=True)


def vote_heatmap_loss(logits: torch.Tensor, points: torch.Tensor, target: torch.Tensor, sigma: float) -> torch.Tensor:
    """Batch-mean cross-entropy between ``softmax(logits (B, N))`` and ``softmax(−|points (B, N, 3) − target (B, 3)|² / 2σ²)``."""
    if logits.shape != points.shape[:-1] or target.shape != (*points.shape[:-2], 3):
        raise ValueError(f"expected vote logits (B, N), points (B, N, 3) and target (B, 3), got {tuple(logits.shape)}, "
                         f"{tuple(points.shape)}, {tuple(target.shape)}")
    d2 = (points.to(logits.dtype) - target.unsqueeze(-2)).pow(2).sum(-1)
    labels = torch.softmax(-d2 / (2 * sigma ** 2), dim=-1)
    return -(labels * torch.log_softmax(logits, dim=-1)).sum(-1).mean()


def _full(x: torch.Tensor) -> torch.Tensor:
    """An output of an autocast region in float32 (half-precision tensors cast up, others as they are)."""
    return x.float() if x.dtype in (torch.bfloat16, torch.float16) else x


class DNActLoss(LossModule):
    """BC loss on the Q heads plus the diffusion ε-prediction loss on the shared v_f.

    Args:
        network: TensorDict module reading the observation keys and writing
            ``fused_feature`` and the Q outputs (:func:`dnact_rl.agent.make_network`).
        noise_predictor: ε_θ (:class:`~dnact_rl.modules.noise_predictor.ConditionalUnet1D`);
            ``None`` disables ``loss_diffusion`` (variant "w/o diffusion").

    Keyword Args:
        weights: :class:`~dnact_rl.config.LossConfig` (default: the paper's weights).
        diffusion: :class:`~dnact_rl.config.DiffusionConfig` for the noise schedule.
        autocast: ``torch.bfloat16`` runs the network and the noise predictor under autocast (``train.precision``,
            resolved by :func:`dnact_rl.runtime.autocast_dtype`); the loss terms are computed from their outputs
            cast back to float32. ``None`` (default): float32 throughout.

    Input keys (configurable with :meth:`set_keys`): the network's in_keys, ``target_trans``
    (..., 3), ``target_rot`` (..., 3) int, ``target_open`` (...) int, ``target_collision``
    (...) int, ``action_seq`` (..., T, 9) normalised. Optional ``diffusion_noise`` (..., T, 9)
    and ``diffusion_timestep`` (...) int fix ε and k (otherwise drawn from the global RNG).
    Any batch shape is accepted.

    Returns a TensorDict with scalars ``loss_trans, loss_rot, loss_open, loss_collision``
    and (with a noise predictor) ``loss_diffusion``.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (defaults from :mod:`dnact_rl.keys`)."""

        q_trans: NestedKey = K.Q_TRANS
        q_rot: NestedKey = K.Q_ROT
        q_open: NestedKey = K.Q_OPEN
        q_collision: NestedKey = K.Q_COLLISION
        fused_feature: NestedKey = K.FUSED_FEATURE
        target_trans: NestedKey = K.TARGET_TRANS
        target_rot: NestedKey = K.TARGET_ROT
        target_open: NestedKey = K.TARGET_OPEN
        target_collision: NestedKey = K.TARGET_COLLISION
        action_seq: NestedKey = K.ACTION_SEQ
        vote_logits: NestedKey = K.VOTE_LOGITS
        points: NestedKey = K.POINTS
        diffusion_noise: NestedKey = "diffusion_noise"
        diffusion_timestep: NestedKey = "diffusion_timestep"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(self, network: TensorDictModuleBase, noise_predictor: nn.Module | None = None, *,
                 weights: LossConfig | None = None, diffusion: DiffusionConfig | None = None,
                 autocast: torch.dtype | None = None) -> None:
        super().__init__()
        if autocast not in (None, torch.bfloat16, torch.float16):
            raise ValueError(f"autocast must be None, torch.bfloat16 or torch.float16, got {autocast!r}")
        self.autocast = autocast
        self._in_keys = None
        self.network = network
        self.noise_predictor = noise_predictor
        self.weights = weights if weights is not None else LossConfig()
        self.diffusion_cfg = diffusion if diffusion is not None else DiffusionConfig()
        self._scheduler = None
        if noise_predictor is not None:
            from dnact_rl.modules.noise_predictor import ddpm_scheduler

            self._scheduler = ddpm_scheduler(self.diffusion_cfg)

    @property
    def functional(self) -> bool:
        # the networks are held as ordinary sub-modules (no functional parameter copies)
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    @property
    def in_keys(self):
        if self._in_keys is None:
            tk = self.tensor_keys
            keys = list(self.network.in_keys) + [tk.target_trans, tk.target_rot, tk.target_open, tk.target_collision]
            if self.noise_predictor is not None:
                keys.append(tk.action_seq)
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, value):
        self._in_keys = value

    @property
    def out_keys(self):
        out = ["loss_trans", "loss_rot", "loss_open", "loss_collision"]
        out += ["loss_vote"] if self.weights.vote_heatmap > 0 else []
        return out + (["loss_diffusion"] if self.noise_predictor is not None else [])

    @out_keys.setter
    def out_keys(self, value):  # fixed by construction
        pass

    def add_noise(self, actions: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """DDPM forward process ``sqrt(ᾱ_k) a + sqrt(1 − ᾱ_k) ε`` (diffusers ``add_noise``)."""
        return self._scheduler.add_noise(actions, noise, timesteps)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        tk = self.tensor_keys
        td = tensordict.reshape(-1) if tensordict.batch_dims != 1 else tensordict
        missing = [k for k in self.in_keys if k not in td.keys(include_nested=True)]
        if missing:
            raise KeyError(f"DNActLoss: the input tensordict lacks {missing}; it has {sorted(map(str, td.keys()))}")
        with self._autocast(td):
            td = self.network(td.copy())
        q_trans, q_rot, q_open, q_collision = (_full(td.get(k)) for k in (tk.q_trans, tk.q_rot, tk.q_open, tk.q_collision))
        y_trans = td.get(tk.target_trans).to(q_trans.dtype)
        y_rot = td.get(tk.target_rot).long()
        if q_rot.shape[:-1] != y_rot.shape:
            raise ValueError(f"expected target_rot of shape {tuple(q_rot.shape[:-1])}, got {tuple(y_rot.shape)}")
        w = self.weights
        out = {
            "loss_trans": w.trans * F.l1_loss(q_trans, y_trans),
            "loss_rot": w.rot * F.cross_entropy(q_rot.reshape(-1, q_rot.shape[-1]),
                                                rotation_targets(y_rot.reshape(-1), q_rot.shape[-1], w.rot_smoothing)) * q_rot.shape[-2],
            "loss_open": w.open * F.cross_entropy(q_open, td.get(tk.target_open).long().reshape(-1)),
            "loss_collision": w.collision * F.cross_entropy(q_collision, td.get(tk.target_collision).long().reshape(-1)),
        }
        if w.vote_heatmap > 0:
            logits = td.get(tk.vote_logits, None)
            if logits is None:
                raise KeyError(f"DNActLoss: loss.vote_heatmap > 0 needs the point vote's {tk.vote_logits!r} (policy.translation='point_vote')")
            out["loss_vote"] = w.vote_heatmap * vote_heatmap_loss(_full(logits), td.get(tk.points), y_trans, w.vote_sigma)
        if self.noise_predictor is not None:
            out["loss_diffusion"] = w.diffusion * self._diffusion_loss(td)
        return TensorDict(out, batch_size=[])

    def _diffusion_loss(self, td: TensorDictBase) -> torch.Tensor:
        tk = self.tensor_keys
        fused = td.get(tk.fused_feature)
        actions = td.get(tk.action_seq).to(torch.promote_types(fused.dtype, torch.float32))  # float32 under bf16 autocast
        B = actions.shape[0]
        noise = td.get(tk.diffusion_noise, None)
        if noise is None:
            noise = torch.randn(actions.shape, device=actions.device, dtype=actions.dtype)
        timesteps = td.get(tk.diffusion_timestep, None)
        if timesteps is None:
            timesteps = torch.randint(0, self.diffusion_cfg.num_train_timesteps, (B,), device=actions.device)
        timesteps = timesteps.long().reshape(B)
        noisy = self.add_noise(actions, noise, timesteps)
        with self._autocast(td):
            pred = self.noise_predictor(noisy, timesteps, fused)
        return F.mse_loss(_full(pred), noise)

    def _autocast(self, td: TensorDictBase) -> torch.autocast:
        """The autocast region of the forward passes (disabled without ``autocast``)."""
        device = td.device.type if td.device is not None else "cpu"
        return torch.autocast(device, dtype=self.autocast or torch.bfloat16, enabled=self.autocast is not None)
