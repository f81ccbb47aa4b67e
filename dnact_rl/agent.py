"""The DNAct agent as TorchRL modules: pure ``nn.Module`` parts wired by explicit keys.

Two compositions of the same parts (:class:`DNActModel` holds the trainable ones):

* the **training network** (:func:`make_network`) reads replay-buffer batches —
  ``POINTS, POINT_RGB, SEMANTIC_FEATURES`` (cached v_s), ``LANG_EMB, PROPRIO`` — and writes
  ``POINT_FEATURES`` (v_p), ``FUSED_FEATURE`` (v_f) and the Q outputs;
* the **actor** (:func:`make_actor`) maps an environment observation (``POINT_MAP,
  POINT_MASK, RGB, PROPRIO, LANG_EMB``) to a keyframe ``ACTION``: it samples the points
  (``POINTS, POINT_RGB``), recomputes v_s through the frozen 3D encoder
  (:class:`SemanticFeatures`), runs the training network, and decodes the Q outputs
  (:class:`ActionDecoder`: translation as predicted, argmax rotation bins → wxyz quaternion,
  argmax open / collision) — or, with ``variant.actions_from_diffusion``, samples an action
  sequence with DDPM conditioned on v_f and executes its first action
  (:class:`DiffusionActionSampler`).

Parameter counts (``dnact params``), paper preset: 3D encoder 4,720,464 (frozen), PointNeXt
222,144, fusion decoder 1,068,448, noise predictor 4,583,433, policy MLP 715,743 — total
11,310,232 (paper: 11.1M). Tiny preset: 406,832 / 57,056 / 65,040 / 216,041 / 215,008 (the
policy MLP with the instruction FiLM and the vote-pooled heads).
"""
from __future__ import annotations

import logging
from typing import Mapping, Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import Tensor, nn

from dnact_rl import keys as K
from dnact_rl.config import DNActConfig
from dnact_rl.modules.fusion import FusionDecoder
from dnact_rl.modules.noise_predictor import ConditionalUnet1D, ddpm_scheduler
from dnact_rl.modules.pointnext import PointNeXt, num_parameters
from dnact_rl.modules.q_heads import InstructionWhitening, PolicyMLP

#: P, size of ``keys.PROPRIO``.
PROPRIO_DIM = 18
#: D_a, size of a keyframe action (and of one step of ``keys.ACTION_SEQ``).
ACTION_DIM = 9

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- observation → points / v_s
class PointSampler(nn.Module):
    """Sample the policy's points from a keyframe observation (``dnact_rl.data.points.sample_points``).

    Forward: ``point_map (..., C, H, W, 3), point_mask (..., C, H, W), rgb (..., C, H, W, 3)
    → points (..., N, 3), point_rgb (..., N, 3)`` in [0, 1]. A private generator seeded with
    ``seed`` makes the sampling reproducible and independent of the global RNG; ``above_fraction`` /
    ``above_height`` as in ``sample_points`` (``pointnext.above_table_fraction``: the same rule as
    training's).
    """

    def __init__(self, num_points: int, seed: int = 0, above_fraction: float = 0.0, above_height: float = 0.01) -> None:
        super().__init__()
        self.num_points = num_points
        self.above_fraction, self.above_height = float(above_fraction), float(above_height)
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, point_map: Tensor, point_mask: Tensor, rgb: Tensor) -> tuple[Tensor, Tensor]:
        from dnact_rl.data.points import sample_points

        if point_map.dim() < 4 or point_map.shape[-1] != 3:
            raise ValueError(f"expected point_map of shape (..., C, H, W, 3), got {tuple(point_map.shape)}")
        lead = point_map.shape[:-4]
        pm = point_map.reshape(-1, *point_map.shape[-4:])
        mk = point_mask.reshape(-1, *point_mask.shape[-3:])
        cl = rgb.reshape(-1, *rgb.shape[-4:])
        pts, cols = [], []
        for i in range(pm.shape[0]):
            p, c = sample_points(pm[i], mk[i], cl[i], self.num_points, self.generator, self.above_fraction, self.above_height)
            pts.append(torch.as_tensor(p, dtype=torch.float32))
            cols.append(torch.as_tensor(c, dtype=torch.float32))
        points = torch.stack(pts).reshape(*lead, self.num_points, 3).to(point_map.device)
        point_rgb = torch.stack(cols).reshape(*lead, self.num_points, 3).to(point_map.device)
        return points, point_rgb


class SemanticFeatures(nn.Module):
    """v_s: the frozen pre-trained 3D encoder, sampled trilinearly at the policy's points.

    Voxelises the full observed point cloud (all valid pixels of all cameras), runs the
    encoder, and samples the volume feature at ``points``; ``chunk`` observations go
    through the encoder at once (a 100³ × 64 volume is 256 MB). The encoder stays in eval
    mode (BatchNorm statistics frozen) whatever ``train()`` is called with, its parameters
    never require grad, and the forward runs under ``torch.no_grad``. This is both the
    online path and the recompute path used with augmentation; :func:`dnact_rl.train.compute_semantic_features`
    runs the very same module once per keyframe sample to build the cache. On the CPU the encoder runs in its folded
    inference form (:class:`dnact_rl.modules.voxel_unet3d.FoldedUNet3D`: BatchNorm folded in, fused oneDNN blocks,
    channels-last voxels), the same function up to float32 rounding; ``fold=False`` keeps the module itself;
    ``dtype=torch.bfloat16`` runs that folded form in bfloat16 (v_s still float32; :func:`semantic_features` builds
    this module with the config's ``train.encoder_precision``).

    Forward: ``point_map (..., C, H, W, 3), point_mask (..., C, H, W), rgb (..., C, H, W, 3),
    points (..., N, 3) → v_s (..., N, D_s)``.
    """

    def __init__(self, encoder: nn.Module, bounds: Sequence[Sequence[float]], resolution: int, chunk: int = 4,
                 fold: bool = True, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"SemanticFeatures runs its encoder in float32 or bfloat16, got {dtype}")
        self.encoder = encoder
        self.fold = bool(fold)  # False: always the encoder module itself (the reference the folded form is tested on)
        self.dtype = dtype  # the folded form's arithmetic (train.encoder_precision); the module itself runs float32
        for p in self.encoder.parameters():
            p.requires_grad_(False)
        self.encoder.eval()
        self.bounds = tuple(tuple(float(v) for v in b) for b in bounds)
        self.resolution, self.chunk = int(resolution), int(chunk)
        self.out_dim = int(getattr(encoder, "out_channels"))
        # the encoder's inference form (voxel_unet3d.FoldedUNet3D) and the weights it was folded from: built on first
        # use, rebuilt when any weight changes (load_state_dict, .to); a plain attribute, outside the state dict
        self._folded: tuple[tuple, nn.Module] | None = None
        self._encoder_modules = tuple(encoder.modules())  # walked once: the key below runs on every forward

    def _weights_key(self) -> tuple:
        """(storage, version) of every encoder weight and buffer: changes with any in-place write, ``.to`` or load."""
        return tuple((t.data_ptr(), t._version) for m in self._encoder_modules for d in (m._parameters, m._buffers)
                     for t in d.values() if t is not None)

    def _inference_encoder(self, grid_device: torch.device) -> nn.Module | None:
        """The folded encoder where it runs (a float32 VoxelUNet3D on the CPU, oneDNN's fused ops), else ``None``."""
        from dnact_rl.modules.voxel_unet3d import ONEDNN_POINTWISE_AVAILABLE, FoldedUNet3D, VoxelUNet3D

        if not (self.fold and ONEDNN_POINTWISE_AVAILABLE and isinstance(self.encoder, VoxelUNet3D) and grid_device.type == "cpu"
                and torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled):
            return None
        key = self._weights_key()
        if self._folded is not None and self._folded[0] == key:
            return self._folded[1]
        tensors = [*self.encoder.parameters(), *self.encoder.buffers()]
        if any(t.device.type != "cpu" or (t.is_floating_point() and t.dtype != torch.float32) for t in tensors):
            return None
        self._folded = (key, FoldedUNet3D(self.encoder, self.dtype))
        return self._folded[1]

    def train(self, mode: bool = True) -> "SemanticFeatures":
        super().train(mode)
        self.encoder.eval()
        return self

    @torch.no_grad()
    def forward(self, point_map: Tensor, point_mask: Tensor, rgb: Tensor, points: Tensor) -> Tensor:
        from dnact_rl.data.voxelize import voxelize_observation
        from dnact_rl.modules.nerf import sample_volume

        if points.dim() < 2 or points.shape[-1] != 3:
            raise ValueError(f"expected points of shape (..., N, 3), got {tuple(points.shape)}")
        lead, N = points.shape[:-2], points.shape[-2]
        if point_map.shape[:-4] != lead:
            raise ValueError(f"point_map leading shape {tuple(point_map.shape[:-4])} does not match points {tuple(lead)}")
        pm = point_map.reshape(-1, *point_map.shape[-4:])
        mk = point_mask.reshape(-1, *point_mask.shape[-3:])
        cl = rgb.reshape(-1, *rgb.shape[-4:])
        pts = points.reshape(-1, N, 3)
        folded = self._inference_encoder(pm.device)
        encoder = self.encoder if folded is None else folded
        out = []
        for s in range(0, pts.shape[0], self.chunk):
            grid = voxelize_observation(pm[s:s + self.chunk], mk[s:s + self.chunk], cl[s:s + self.chunk], self.bounds,
                                        self.resolution, channels_last=folded is not None)
            volume = encoder(grid)
            out.append(sample_volume(volume, pts[s:s + self.chunk].to(volume.dtype), self.bounds))
        return torch.cat(out).reshape(*lead, N, -1)


# ----------------------------------------------------------------------------- trainable parts
class PointEncoder(nn.Module):
    """v_p = PointNeXt(points; [RGB, xyz normalised to the workspace cube [-1, 1]³]).

    Forward: ``points (..., N, 3), point_rgb (..., N, 3) → v_p (..., N, D_p)``.
    """

    def __init__(self, pointnext: PointNeXt, bounds: Sequence[Sequence[float]]) -> None:
        super().__init__()
        self.pointnext = pointnext
        b = torch.as_tensor(bounds, dtype=torch.float32)
        self.register_buffer("centre", (b[0] + b[1]) / 2, persistent=False)
        self.register_buffer("half_extent", (b[1] - b[0]) / 2, persistent=False)

    def forward(self, points: Tensor, point_rgb: Tensor, plan: Mapping[str, Tensor] | None = None) -> Tensor:
        """``plan``: the points' neighbour indices computed beforehand (``keys.POINT_PLAN``), else searched here."""
        if point_rgb.shape != points.shape:
            raise ValueError(f"expected point_rgb of shape {tuple(points.shape)} (like points), got {tuple(point_rgb.shape)}")
        feats = torch.cat([point_rgb.to(points.dtype), (points - self.centre) / self.half_extent], dim=-1)
        return self.pointnext(points, feats, plan)


class DNActModel(nn.Module):
    """Every trainable part of DNAct (the frozen 3D encoder is not one of them).

    Attributes: ``point_encoder`` (PointNeXt, v_p), ``fusion`` (fusion decoder, v_f),
    ``heads`` (policy MLP, Q outputs), ``noise_predictor`` (ε_θ; ``None`` without the
    diffusion objective), ``instruction_whitening`` (``None`` unless
    ``policy.instruction_whitening``; fitted on the training instructions by ``train_policy``).
    """

    def __init__(self, cfg: DNActConfig, language_embed_dim: int | None = None, semantic_dim: int | None = None) -> None:
        super().__init__()
        use_vs = cfg.variant.use_pretrained_encoder
        semantic_dim = (cfg.encoder.out_channels if semantic_dim is None else semantic_dim) if use_vs else 0
        self.language_embed_dim = cfg.features.language_embed_dim if language_embed_dim is None else language_embed_dim
        self.semantic_dim = semantic_dim
        self.point_encoder = PointEncoder(PointNeXt(cfg.pointnext, in_dim=6), cfg.env.bounds)
        self.fusion = FusionDecoder(cfg.fusion, semantic_dim, cfg.pointnext.width, self.language_embed_dim, PROPRIO_DIM)
        self.instruction_whitening = InstructionWhitening(self.language_embed_dim) if cfg.policy.instruction_whitening else None
        self.heads = PolicyMLP(cfg.fusion.fused_dim, cfg.policy.hidden_dim, cfg.policy.rotation_bins, cfg.env.bounds,
                               translation=cfg.policy.translation, point_dim=cfg.pointnext.width,
                               semantic_dim=semantic_dim, vote_offset=cfg.policy.vote_offset,
                               film_dim=self.language_embed_dim if cfg.policy.language_film else 0,
                               pooled_heads=cfg.policy.pooled_heads)
        self.noise_predictor = ConditionalUnet1D(ACTION_DIM, cfg.fusion.fused_dim, cfg.diffusion) if cfg.variant.use_diffusion else None
        horizon = cfg.demos.action_seq_len
        if self.noise_predictor is not None and horizon % self.noise_predictor.horizon_multiple:
            raise ValueError(f"demos.action_seq_len={horizon} must be divisible by 2**(len(diffusion.down_dims)-1)="
                             f"{self.noise_predictor.horizon_multiple}")

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per part (``noise_predictor`` 0 when absent)."""
        return {"pointnext": num_parameters(self.point_encoder), "fusion": num_parameters(self.fusion),
                "noise_predictor": num_parameters(self.noise_predictor) if self.noise_predictor is not None else 0,
                "policy_mlp": num_parameters(self.heads)}


# ----------------------------------------------------------------------------- decoding actions
class ActionDecoder(nn.Module):
    """Q outputs → keyframe action (x, y, z, qw, qx, qy, qz, open, ignore_collisions).

    Translation as predicted; rotation = argmax bin per Euler axis →
    :func:`dnact_rl.rotation.bins_to_quaternion`; open and collision = argmax.

    Forward: ``q_trans (..., 3), q_rot (..., 3, R), q_open (..., 2), q_collision (..., 2) → action (..., 9)``.
    """

    def __init__(self, rotation_bins: int) -> None:
        super().__init__()
        self.rotation_bins = rotation_bins

    def forward(self, q_trans: Tensor, q_rot: Tensor, q_open: Tensor, q_collision: Tensor) -> Tensor:
        from dnact_rl.rotation import bins_to_quaternion

        quat = bins_to_quaternion(q_rot.argmax(-1), self.rotation_bins).to(q_trans)
        return torch.cat([q_trans, quat, q_open.argmax(-1, keepdim=True).to(q_trans),
                          q_collision.argmax(-1, keepdim=True).to(q_trans)], dim=-1)


class DiffusionActionSampler(nn.Module):
    """Actions from the diffusion model: DDPM-sample ``a^0_T`` conditioned on v_f, execute its first action.

    Starts from ``a^K_T ~ N(0, I)`` (private generator) and runs
    ``num_inference_steps`` DDPM steps with the noise predictor; the first action of the
    denoised (normalised) sequence is mapped back by ``dnact_rl.actions.denormalize_action``
    (``binarize=True``: canonical unit quaternion, open / collision thresholded at 0).

    Forward: ``fused_feature (..., D_f) → action (..., 9)``.
    """

    def __init__(self, noise_predictor: ConditionalUnet1D, cfg: DNActConfig, seed: int = 0) -> None:
        super().__init__()
        self.noise_predictor = noise_predictor
        self.horizon = cfg.demos.action_seq_len
        self.num_inference_steps = cfg.diffusion.num_inference_steps
        self.bounds = cfg.env.bounds
        self.scheduler = ddpm_scheduler(cfg.diffusion)
        self.generator = torch.Generator().manual_seed(seed)

    @torch.no_grad()
    def sample_sequence(self, fused: Tensor) -> Tensor:
        """v_f (..., D_f) → normalised action sequence a^0_T (..., T, 9)."""
        lead = fused.shape[:-1]
        cond = fused.reshape(-1, fused.shape[-1])
        x = torch.randn(cond.shape[0], self.horizon, ACTION_DIM, generator=self.generator).to(fused)
        self.scheduler.set_timesteps(self.num_inference_steps)
        for t in self.scheduler.timesteps:
            eps = self.noise_predictor(x, t.expand(cond.shape[0]).to(fused.device), cond)
            x = self.scheduler.step(eps, t, x, generator=self.generator).prev_sample
        return x.reshape(*lead, self.horizon, ACTION_DIM)

    def forward(self, fused: Tensor) -> Tensor:
        from dnact_rl.actions import denormalize_action

        first = self.sample_sequence(fused)[..., 0, :]
        return denormalize_action(first, self.bounds, binarize=True).to(fused)


# ----------------------------------------------------------------------------- TensorDict wiring
def make_network(cfg: DNActConfig, model: DNActModel, encoder: nn.Module | None = None,
                 planned: bool = False) -> TensorDictSequential:
    """The training network: ``POINTS, POINT_RGB, [SEMANTIC_FEATURES], LANG_EMB, PROPRIO`` → v_p, v_f, Q outputs.

    With ``encoder`` given (recompute path, e.g. with augmentation) it starts with
    :class:`SemanticFeatures` reading ``POINT_MAP, POINT_MASK, RGB, POINTS``; otherwise it
    reads cached ``SEMANTIC_FEATURES`` (unless the variant learns from scratch). ``planned``: PointNeXt and
    the fusion decoder also read the points' neighbour indices (``POINT_PLAN``, ``train.point_views``)
    instead of searching them.
    """
    parts: list[TensorDictModule] = []
    if encoder is not None and cfg.variant.use_pretrained_encoder:
        parts.append(semantic_module(cfg, encoder))
    if model.instruction_whitening is not None:
        parts.append(TensorDictModule(model.instruction_whitening, in_keys=[K.LANG_EMB], out_keys=[K.INSTRUCTION_CODE]))
    plan = {K.POINT_PLAN: "plan"} if planned else {}
    parts.append(TensorDictModule(model.point_encoder, in_keys={K.POINTS: "points", K.POINT_RGB: "point_rgb"} | plan,
                                  out_to_in_map=False, out_keys=[K.POINT_FEATURES]))
    fusion_in = {K.POINTS: "xyz", K.POINT_FEATURES: "point_features", instruction_key(cfg): "lang_emb", K.PROPRIO: "proprio"}
    if cfg.variant.use_pretrained_encoder:
        fusion_in[K.SEMANTIC_FEATURES] = "semantic_features"
    parts.append(TensorDictModule(model.fusion, in_keys=fusion_in | plan, out_to_in_map=False, out_keys=[K.FUSED_FEATURE]))
    q_keys = [K.Q_TRANS, K.Q_ROT, K.Q_OPEN, K.Q_COLLISION] + ([K.VOTE_LOGITS] if cfg.policy.translation == "point_vote" else [])
    parts.append(TensorDictModule(model.heads, in_keys=head_in_keys(cfg), out_to_in_map=False,  # {td key: forward argument}
                                  out_keys=q_keys))
    return TensorDictSequential(*parts)


def instruction_key(cfg: DNActConfig) -> str:
    """The key the network reads the instruction from: the whitened code or the raw embedding."""
    return K.INSTRUCTION_CODE if cfg.policy.instruction_whitening else K.LANG_EMB


def head_in_keys(cfg: DNActConfig) -> dict[str, str]:
    """Keys the policy MLP reads, mapped to its ``forward`` arguments: v_f, plus for
    ``policy.translation="point_vote"`` the points and their features (and the instruction for FiLM)."""
    keys = {K.FUSED_FEATURE: "fused"}
    if cfg.policy.translation == "mlp":
        return keys
    keys |= {K.POINTS: "xyz", K.POINT_RGB: "point_rgb", K.POINT_FEATURES: "point_features"}
    if cfg.variant.use_pretrained_encoder:
        keys[K.SEMANTIC_FEATURES] = "semantic_features"
    if cfg.policy.language_film:
        keys[instruction_key(cfg)] = "lang"
    return keys


def encoder_arithmetic(cfg: DNActConfig) -> tuple[torch.dtype | None, str]:
    """``train.encoder_precision`` resolved for the CPU (where the folded form runs): ``(torch.bfloat16 or None, why)``."""
    from dnact_rl.runtime import autocast_dtype

    return autocast_dtype(cfg.train.encoder_precision, "cpu", "train.encoder_precision", label="bf16")


def semantic_features(cfg: DNActConfig, encoder: nn.Module) -> SemanticFeatures:
    """``encoder`` itself when it already is a :class:`SemanticFeatures`, else one around it with the config's
    bounds, resolution and ``train.encoder_precision`` (resolved for the CPU, where the folded form runs; logged)."""
    if isinstance(encoder, SemanticFeatures):
        return encoder
    dtype, why = encoder_arithmetic(cfg)
    log.info("frozen encoder arithmetic: %s", why)
    return SemanticFeatures(encoder, cfg.env.bounds, cfg.voxel.resolution, dtype=dtype or torch.float32)


def semantic_module(cfg: DNActConfig, encoder: nn.Module) -> TensorDictModule:
    """:class:`SemanticFeatures` as a TensorDictModule: ``POINT_MAP, POINT_MASK, RGB, POINTS → SEMANTIC_FEATURES``."""
    module = semantic_features(cfg, encoder)
    return TensorDictModule(module, in_keys=[K.POINT_MAP, K.POINT_MASK, K.RGB, K.POINTS], out_keys=[K.SEMANTIC_FEATURES])


def make_actor(cfg: DNActConfig, encoder: nn.Module | None = None, model: DNActModel | None = None,
               seed: int = 0) -> TensorDictSequential:
    """Observation TensorDict (``POINT_MAP, POINT_MASK, RGB, PROPRIO, LANG_EMB``) → ``ACTION`` and the Q outputs.

    Args:
        cfg: configuration (``variant`` decides whether v_s is used and how actions are made).
        encoder: the frozen 3D encoder (``dnact_rl.pretrain.load_encoder``); required unless
            ``cfg.variant.use_pretrained_encoder`` is False.
        model: trained parts; a freshly initialised :class:`DNActModel` when ``None``.
        seed: seed of the point sampler's (and the DDPM sampler's) private generator.
    """
    if cfg.variant.use_pretrained_encoder and encoder is None:
        raise ValueError("make_actor: cfg.variant.use_pretrained_encoder=True needs the frozen 3D encoder (encoder=None given)")
    model = DNActModel(cfg) if model is None else model
    sampler = TensorDictModule(PointSampler(cfg.pointnext.num_points, seed, cfg.pointnext.above_table_fraction, cfg.pointnext.above_height),
                               in_keys=[K.POINT_MAP, K.POINT_MASK, K.RGB],
                               out_keys=[K.POINTS, K.POINT_RGB])
    network = make_network(cfg, model, encoder)
    if cfg.variant.actions_from_diffusion:
        if model.noise_predictor is None:
            raise ValueError("variant.actions_from_diffusion needs a model with a noise predictor (variant.use_diffusion=True)")
        act = TensorDictModule(DiffusionActionSampler(model.noise_predictor, cfg, seed), in_keys=[K.FUSED_FEATURE], out_keys=[K.ACTION])
    else:
        act = TensorDictModule(ActionDecoder(cfg.policy.rotation_bins), in_keys=[K.Q_TRANS, K.Q_ROT, K.Q_OPEN, K.Q_COLLISION],
                               out_keys=[K.ACTION])
    return TensorDictSequential(sampler, *network.module, act)
