"""Configuration: one dataclass per component, composed by :class:`DNActConfig`.

Every dataclass validates itself in ``__post_init__``; errors name the field and the bad
value (``ConfigError: train.batch_size must be > 0, got -1``). Configs round-trip through
JSON (:meth:`DNActConfig.to_json` / :meth:`DNActConfig.from_json`) and hash stably
(:meth:`DNActConfig.section_hash`), which is what the flows use to cache stages.

Presets (:func:`make_config`):

* ``paper`` — the paper's ten tasks (:data:`PAPER_TASKS`) at the paper's sizes: 100³ voxels × 10 channels, 3D UNet to 64 channels, 4096
  points, 32-d point features, 64-d language, 32-d proprio, 1024-d fused feature, 512-d
  distilled feature, 72 rotation bins, 100 DDPM steps, batch 32, Adam 5e-4 / wd 1e-6,
  50K iterations, loss weights 300/1/1/1/5, feature weight 0.01, 512 rays.
* ``paper-tasks`` — the paper's ten tasks and its generalization variants, one policy, sized so
  the whole pipeline runs on 2 CPU cores in about an hour (the tiny preset's departures).
* ``tiny`` — the same architecture scaled down so the whole pipeline runs on 2 CPU cores
  in minutes, on three tasks.
* ``smoke`` — smaller than tiny, for tests (learns nothing).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from dnact_rl.errors import DNActError

PRESETS = ("tiny", "paper-tasks", "paper", "smoke")
#: The paper's ten RLBench tasks (Table 1, in its column order), as this suite's env ids.
PAPER_TASKS = (
    "DNAct-TurnTap-v0", "DNAct-DragStick-v0", "DNAct-OpenFridge-v0", "DNAct-PutInDrawer-v0", "DNAct-SweepToDustpan-v0",
    "DNAct-MeatOffGrill-v0", "DNAct-PhoneOnBase-v0", "DNAct-PlaceWine-v0", "DNAct-SlideBlock-v0", "DNAct-PutInSafe-v0",
)
#: The feature extractors a config may name (the choices of features.extractor), the first the offline default;
#: :mod:`dnact_rl.features.registry` binds each to its class and default model.
FEATURE_EXTRACTORS = ("efficientnet", "stable-diffusion", "clip", "dinov2")
LANGUAGE_ENCODERS = ("minilm", "clip")


class ConfigError(DNActError, ValueError):
    """A configuration value is invalid; the message names the field and the value."""


def _check(cond: bool, name: str, msg: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{name} {msg}, got {value!r}")


def _positive(obj: Any, *fields: str) -> None:
    for f in fields:
        v = getattr(obj, f)
        _check(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0, f"{obj._section}.{f}", "must be > 0", v)


def _non_negative(obj: Any, *fields: str) -> None:
    for f in fields:
        v = getattr(obj, f)
        _check(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0, f"{obj._section}.{f}", "must be >= 0", v)


class _Section:
    """Mixin: JSON-friendly dict conversion for one config section."""

    _section = "config"
    #: fields measured, not kept and removed from the code, with the value that meant "off": a saved config (a
    #: checkpoint's, a stage's) that has one at that value still loads; any other value is an error naming it
    _retired: dict[str, Any] = {}
    #: fields renamed, old name → new name: a saved config that has the old name loads it into the new one
    _renamed: dict[str, str] = {}
    #: fields added after stages were first stored, with the value that does what the code did before them: at that
    #: value a field is left out of :meth:`hash`, so stored stages keep their keys (and are reused, not redone)
    _added: dict[str, Any] = {}

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        hints = get_type_hints(cls)
        known = {f.name for f in dataclasses.fields(cls)}
        data = dict(data)
        for old, new in cls._renamed.items():
            if old in data and old not in known:
                if new in data:
                    raise ConfigError(f"{cls._section}.{old} was renamed {cls._section}.{new}; got both")
                data[new] = data.pop(old)
        for name, off in cls._retired.items():
            if name in data and name not in known:
                value = data.pop(name)
                if value != off:
                    raise ConfigError(f"{cls._section}.{name} was removed (measured and not kept: docs/experiments.md); "
                                      f"only its off value {off!r} loads, got {value!r}")
        unknown = set(data) - known
        if unknown:
            raise ConfigError(f"{cls._section}: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
        kwargs = {}
        for k, v in data.items():
            t = hints[k]
            if isinstance(t, type) and issubclass(t, _Section):
                kwargs[k] = t.from_dict(v)
            elif isinstance(v, list):
                kwargs[k] = _to_tuple(v)
            else:
                kwargs[k] = v
        return cls(**kwargs)

    def hashed_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` without the fields of :attr:`_added` that hold their old-behaviour value: what cache keys hash."""
        out = {}
        for k, v in self.to_dict().items():
            value = getattr(self, k)
            if isinstance(value, _Section):
                out[k] = value.hashed_dict()
            elif not (k in self._added and v == self._added[k]):
                out[k] = v
        return out

    def hash(self) -> str:
        """Stable 16-hex-digit hash of this section's values (:meth:`hashed_dict`)."""
        blob = json.dumps(self.hashed_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _to_tuple(v: Any) -> Any:
    if isinstance(v, list):
        return tuple(_to_tuple(x) for x in v)
    return v


# ----------------------------------------------------------------------------- components
@dataclass
class EnvConfig(_Section):
    """Simulation, cameras and keyframe execution."""

    _section = "env"
    # cameras
    camera_names: tuple[str, ...] = ("front", "left_shoulder", "right_shoulder", "wrist")
    image_size: int = 128
    # workspace bounds (world frame, metres): ((x_min, y_min, z_min), (x_max, y_max, z_max))
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-0.45, -0.5, -0.05), (0.55, 0.5, 0.95))
    # keyframe execution
    max_keyframes: int = 20  # step budget per episode (keyframe actions)
    planner_time_limit: float = 1.0  # seconds per RRT-Connect query
    max_control_steps_per_keyframe: int = 400
    sim_backend: str = "cpu"

    def __post_init__(self) -> None:
        _check(len(self.camera_names) > 0, "env.camera_names", "must name at least one camera", self.camera_names)
        _positive(self, "image_size", "max_keyframes", "planner_time_limit", "max_control_steps_per_keyframe")
        lo, hi = self.bounds
        _check(len(lo) == 3 and len(hi) == 3 and all(a < b for a, b in zip(lo, hi)), "env.bounds", "must be ((x0,y0,z0),(x1,y1,z1)) with lower < upper", self.bounds)
        _check(self.sim_backend in ("cpu", "gpu"), "env.sim_backend", "must be 'cpu' or 'gpu'", self.sim_backend)


#: Held-out demo seeds stay below this: evaluation env seeds start at ``eval.seed_base >= 10_000``.
HOLDOUT_SEED_LIMIT = 10_000


@dataclass
class DemoConfig(_Section):
    """Expert demonstrations and keyframe extraction."""

    _section = "demos"
    _retired = {"intermediate_every": 0, "perturb_trans": 0.0, "perturb_rot": 0.0}
    tasks: tuple[str, ...] = ()  # empty = every task of the suite
    demos_per_task: int = 50
    seed_offset: int = 0  # demo seeds are seed_offset + i; evaluation seeds start at 10_000
    velocity_threshold: float = 0.1  # |qvel| below this counts as stopped (rad/s)
    stopped_buffer: int = 4  # frames after a stop before another stop can count (PerAct)
    action_seq_len: int = 8  # T: horizon of the diffusion target (next T keyframe actions, padded)
    max_attempts_factor: int = 3  # give up after demos_per_task * factor failed attempts
    # keyframe target pose: "commanded" = the pose the expert's executed keyframe action asked for
    # (exact where contact holds the hand back, e.g. a door handle); "measured" = the TCP pose at
    # the keyframe frame (PerAct / the paper on RLBench; used for imports, which have no commands)
    target_pose: str = "commanded"
    # held-out demos (``<collect stage>/holdout``, never read by training) for the offline diagnostic
    # ``dnact diagnose``: seeds holdout_seed_offset + i, above every training attempt's seed and below
    # the evaluation seeds (eval.seed_base >= 10_000); 0 = collect none
    holdout_per_task: int = 10
    holdout_seed_offset: int = 5_000

    def __post_init__(self) -> None:
        _positive(self, "demos_per_task", "velocity_threshold", "action_seq_len", "max_attempts_factor")
        _check(self.target_pose in ("commanded", "measured"), "demos.target_pose", "must be 'commanded' or 'measured'", self.target_pose)
        _non_negative(self, "seed_offset", "stopped_buffer", "holdout_per_task")
        attempts = 1 + self.max_attempts_factor  # a task makes at most demos × (1 + factor) attempts, one seed each
        _check(self.holdout_per_task == 0 or self.holdout_seed_offset >= self.seed_offset + self.demos_per_task * attempts,
               "demos.holdout_seed_offset",
               f"must be >= demos.seed_offset + demos_per_task × (1 + max_attempts_factor) = "
               f"{self.seed_offset + self.demos_per_task * attempts} so held-out seeds never overlap training seeds",
               self.holdout_seed_offset)
        _check(self.holdout_per_task == 0 or self.holdout_seed_offset + self.holdout_per_task * attempts <= HOLDOUT_SEED_LIMIT,
               "demos.holdout_seed_offset",
               f"+ holdout_per_task × (1 + max_attempts_factor) must be <= {HOLDOUT_SEED_LIMIT} (evaluation seeds start there)",
               self.holdout_seed_offset)


@dataclass
class FeatureConfig(_Section):
    """2D foundation-model features distilled by neural rendering, and the language encoder."""

    _section = "features"
    _renamed = {"language_dim": "language_embed_dim"}
    extractor: str = "efficientnet"
    model_path: str | None = None  # local directory or hub id; None = the extractor's default
    feature_dim: int = 512
    language_encoder: str = "minilm"
    language_model_path: str | None = None
    language_embed_dim: int = 384  # L: size of the language encoder's sentence embedding (LANG_EMB)
    batch_size: int = 16
    # internal layers tapped and concatenated (efficientnet: block indices, stable-diffusion:
    # UNet up-block indices, clip/dinov2: hidden-state indices; negative = from the end);
    # empty = the extractor's default
    layers: tuple[int, ...] = ()
    # short side the images are resized to before the backbone; 0 = the extractor's default
    # (efficientnet 224, stable-diffusion 512, clip 224, dinov2 224)
    input_size: int = 0
    # seed of the fixed random orthogonal projection to feature_dim (dnact_rl.features.base)
    projection_seed: int = 0

    def __post_init__(self) -> None:
        _check(self.extractor in FEATURE_EXTRACTORS, "features.extractor", f"must be one of {FEATURE_EXTRACTORS}", self.extractor)
        _check(self.language_encoder in LANGUAGE_ENCODERS, "features.language_encoder", f"must be one of {LANGUAGE_ENCODERS}", self.language_encoder)
        _positive(self, "feature_dim", "language_embed_dim", "batch_size")
        _check(all(isinstance(i, int) and not isinstance(i, bool) for i in self.layers), "features.layers", "must be a tuple of ints", self.layers)
        _check(isinstance(self.input_size, int) and self.input_size >= 0, "features.input_size", "must be an int >= 0 (0 = extractor default)", self.input_size)
        _check(isinstance(self.projection_seed, int) and self.projection_seed >= 0, "features.projection_seed", "must be an int >= 0", self.projection_seed)


@dataclass
class VoxelConfig(_Section):
    """Point cloud → voxel grid (bounds are ``env.bounds``)."""

    _section = "voxel"
    resolution: int = 100
    in_channels: int = 10  # mean xyz (3), mean rgb (3), occupancy (1), normalised voxel index (3)

    def __post_init__(self) -> None:
        _positive(self, "resolution")
        _check(self.in_channels == 10, "voxel.in_channels", "must be 10 (xyz, rgb, occupancy, voxel index)", self.in_channels)


@dataclass
class EncoderConfig(_Section):
    """The Appendix's 3D UNet voxel encoder."""

    _section = "encoder"
    widths: tuple[int, ...] = (8, 16, 32, 64, 128, 256)
    out_channels: int = 64
    negative_slope: float = 0.01

    def __post_init__(self) -> None:
        _check(len(self.widths) == 6 and all(isinstance(w, int) and w > 0 for w in self.widths), "encoder.widths", "must be 6 positive ints", self.widths)
        _positive(self, "out_channels")


@dataclass
class RenderConfig(_Section):
    """Neural feature field and volume rendering used for pretraining."""

    _section = "render"
    _retired = {"extra_views": 0}
    hidden_dim: int = 256
    num_layers: int = 4
    pos_freqs: int = 6
    dir_freqs: int = 4
    ray_batch: int = 512
    num_samples: int = 64  # stratified coarse samples per ray
    num_importance: int = 32  # importance (fine) samples per ray; 0 disables
    near: float = 0.05
    far: float = 2.0
    feature_weight: float = 0.01  # lambda_feat
    # the density head's initial bias b (not given by the paper): empty space starts with optical depth
    # softplus(b) per voxel length (docs/paper-vs-code.md: -3 starts foggy, -6 transparent)
    density_bias_init: float = -3.0
    # departure (off at the paper preset): standardise the 2D feature targets per channel (statistics saved with
    # the encoder); the paper's lambda_feat = 0.01 was set for Stable Diffusion features' scale
    normalize_features: bool = False
    # departure (0 at the paper preset): weight of an L1 term on the rendered depth against the observed depth
    # of each ray (metres), DS-NeRF-style depth supervision
    depth_weight: float = 0.0

    def __post_init__(self) -> None:
        _positive(self, "hidden_dim", "num_layers", "ray_batch", "num_samples", "near", "far")
        _non_negative(self, "pos_freqs", "dir_freqs", "num_importance", "feature_weight", "depth_weight")
        _check(self.far > self.near, "render.far", f"must be > render.near={self.near}", self.far)
        _check(isinstance(self.density_bias_init, (int, float)) and not isinstance(self.density_bias_init, bool)
               and -20.0 <= self.density_bias_init <= 20.0, "render.density_bias_init", "must be a number in [-20, 20]", self.density_bias_init)
        _check(isinstance(self.normalize_features, bool), "render.normalize_features", "must be a bool", self.normalize_features)


@dataclass
class PretrainConfig(_Section):
    """3D encoder pretraining by neural rendering."""

    _section = "pretrain"
    _retired = {"lr_schedule": "constant", "lr_min_ratio": 0.05}  # a constant lr, as GNFactor / DNAct
    _added = {"demos_per_task": 0}
    tasks: tuple[str, ...] = ()  # demos to pretrain on; empty = the training tasks (task-agnostic ablation: others)
    # demos collected per pretraining-only task (``tasks`` outside demos.tasks); 0 = demos.demos_per_task
    demos_per_task: int = 0
    iterations: int = 20000
    lr: float = 5e-4
    log_every: int = 100
    eval_every: int = 1000
    checkpoint_every: int = 5000
    holdout_fraction: float = 0.1
    seed: int = 0
    eval_keyframes: int = 8  # held-out keyframes measured at every evaluation (PSNR before/after)
    eval_rays: int = 1024  # fixed rays per evaluated keyframe
    feature_stats_keyframes: int = 64  # training keyframes (evenly spaced) whose features give render.normalize_features' statistics

    def __post_init__(self) -> None:
        _positive(self, "iterations", "lr", "log_every", "eval_every", "checkpoint_every", "eval_keyframes", "eval_rays",
                  "feature_stats_keyframes")
        _non_negative(self, "demos_per_task")
        _check(isinstance(self.demos_per_task, int) and not isinstance(self.demos_per_task, bool), "pretrain.demos_per_task",
               "must be an int (0 = demos.demos_per_task)", self.demos_per_task)
        _check(0 <= self.holdout_fraction < 1, "pretrain.holdout_fraction", "must be in [0, 1)", self.holdout_fraction)


#: where a ball's last LayerNorm → ReLU runs: on every neighbour before the max pool (PointNeXt) or after it
POOL_NORMS = ("before", "after")


@dataclass
class PointNeXtConfig(_Section):
    """PointNeXt point encoder trained from scratch (v_p)."""

    _section = "pointnext"
    num_points: int = 4096
    width: int = 32  # D_p, output per-point feature size
    num_stages: int = 2
    stride: int = 4
    radius: float = 0.05
    num_neighbors: int = 16
    blocks_per_stage: int = 1
    # departure (0 at the paper preset): this fraction of the sampled points comes from points above
    # above_height (world z, m; table top z = 0), so the objects are not outnumbered by the table
    above_table_fraction: float = 0.0
    above_height: float = 0.01
    # departure at tiny (issue 22; "before" at paper-tasks and paper): where each ball's last LayerNorm → ReLU run —
    # "before" the max over its k neighbours (PointNeXt's order: on B·M·k rows) or "after" it (on B·M rows)
    pool_norm: str = "before"
    _retired = {"salient_colour": 0.0, "absolute_xy": True}
    _added = {"pool_norm": "before"}

    def __post_init__(self) -> None:
        _positive(self, "num_points", "width", "num_stages", "stride", "radius", "num_neighbors", "blocks_per_stage")
        _check(self.pool_norm in POOL_NORMS, "pointnext.pool_norm", f"must be one of {POOL_NORMS}", self.pool_norm)
        _check(isinstance(self.above_table_fraction, (int, float)) and 0.0 <= self.above_table_fraction <= 1.0,
               "pointnext.above_table_fraction", "must be in [0, 1]", self.above_table_fraction)


@dataclass
class FusionConfig(_Section):
    """Fusion decoder of set-abstraction layers → v_f."""

    _section = "fusion"
    _renamed = {"language_dim": "language_proj_dim"}
    language_proj_dim: int = 64  # LANG_EMB projected to this size before fusion
    proprio_dim: int = 32
    fused_dim: int = 1024
    sa_points: tuple[int, ...] = (512, 128)  # centroids of each set-abstraction layer
    sa_widths: tuple[int, ...] = (256, 512)
    sa_radius: tuple[float, ...] = (0.1, 0.2)
    num_neighbors: int = 32
    pool_norm: str = "before"  # as pointnext.pool_norm, for the set abstractions' last layer
    _added = {"pool_norm": "before"}

    def __post_init__(self) -> None:
        _positive(self, "language_proj_dim", "proprio_dim", "fused_dim", "num_neighbors")
        _check(self.pool_norm in POOL_NORMS, "fusion.pool_norm", f"must be one of {POOL_NORMS}", self.pool_norm)
        _check(len(self.sa_points) == len(self.sa_widths) == len(self.sa_radius) and len(self.sa_points) > 0,
               "fusion.sa_points", "must have the same non-zero length as sa_widths and sa_radius", self.sa_points)


@dataclass
class DiffusionConfig(_Section):
    """FiLM-conditioned 1-D UNet noise predictor and DDPM schedule."""

    _section = "diffusion"
    num_train_timesteps: int = 100
    num_inference_steps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    # widths that bring the paper preset to the paper's 11.1M parameters with its 4.72M 3D encoder
    down_dims: tuple[int, ...] = (64, 128, 256)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 128
    cond_embed_dim: int = 128  # [step embedding, v_f] projected once to this size; FiLM layers read it
    _retired = {"precision": "auto"}  # the noise predictor in float32 under a bf16 step: docs/experiments.md

    def __post_init__(self) -> None:
        _positive(self, "num_train_timesteps", "num_inference_steps", "kernel_size", "n_groups", "step_embed_dim", "cond_embed_dim")
        _check(self.step_embed_dim % 2 == 0, "diffusion.step_embed_dim", "must be even (sinusoidal embedding)", self.step_embed_dim)
        _check(self.num_inference_steps <= self.num_train_timesteps, "diffusion.num_inference_steps",
               f"must be <= num_train_timesteps={self.num_train_timesteps}", self.num_inference_steps)
        _check(len(self.down_dims) > 0 and all(d % self.n_groups == 0 for d in self.down_dims), "diffusion.down_dims",
               f"must be non-empty and divisible by n_groups={self.n_groups}", self.down_dims)


@dataclass
class PolicyConfig(_Section):
    """Q-heads: translation MLP and the shared rotation/open/collision MLP."""

    _section = "policy"
    hidden_dim: int = 256
    rotation_bins: int = 72  # 360 / 5
    # "mlp": translation regressed from v_f (paper); "point_vote": softmax-weighted point + offset votes
    # from per-point features joined with v_f (see dnact_rl.modules.q_heads)
    translation: str = "mlp"
    vote_offset: float = 0.25  # metres, largest offset a point may vote for (pre-grasp poses sit ~10 cm above objects)
    # language that selects (departures from the paper, off at the paper preset; dnact_rl.modules.q_heads):
    instruction_whitening: bool = False  # LANG_EMB whitened over the distinct training instructions, for every consumer
    language_film: bool = False  # the instruction FiLM-modulates every point's feature in the point vote
    pooled_heads: bool = False  # rotation / open / collision also read the vote-pooled point feature
    _retired = {"relational_vote": False, "scene_tokens": 0, "rotation_harmonics": 0, "rotation_patch": 0}

    def __post_init__(self) -> None:
        _positive(self, "hidden_dim", "rotation_bins", "vote_offset")
        _check(self.translation in ("mlp", "point_vote"), "policy.translation", "must be 'mlp' or 'point_vote'", self.translation)
        for f in ("instruction_whitening", "language_film", "pooled_heads"):
            _check(isinstance(getattr(self, f), bool), f"policy.{f}", "must be a bool", getattr(self, f))
        for f in ("language_film", "pooled_heads"):
            _check(not getattr(self, f) or self.translation == "point_vote", f"policy.{f}",
                   f"needs policy.translation='point_vote' (it acts on the point vote; with 'mlp' set policy.{f}=false)",
                   getattr(self, f))
        _check(360 % self.rotation_bins == 0, "policy.rotation_bins", "must divide 360", self.rotation_bins)


@dataclass
class LossConfig(_Section):
    """Loss weights (paper Table: 300 / 1 / 1 / 1 / 5)."""

    _section = "loss"
    trans: float = 300.0
    rot: float = 1.0
    open: float = 1.0
    collision: float = 1.0
    diffusion: float = 5.0
    # departure (0 at the paper preset): width in bins of a circular Gaussian replacing the one-hot rotation target
    rot_smoothing: float = 0.0
    # departure (0 at the paper preset; point-vote head only): weight of a cross-entropy between the vote's
    # softmax over the points and softmax(-|x_i - target|^2 / (2 vote_sigma^2)) — which points should win
    vote_heatmap: float = 0.0
    vote_sigma: float = 0.03  # metres

    def __post_init__(self) -> None:
        _non_negative(self, "trans", "rot", "open", "collision", "diffusion", "rot_smoothing", "vote_heatmap")
        _positive(self, "vote_sigma")


@dataclass
class VariantConfig(_Section):
    """The paper's ablations as flags."""

    _section = "variant"
    use_pretrained_encoder: bool = True  # False = learning from scratch (LfS): PointNeXt only
    use_diffusion: bool = True  # False = w/o diffusion objective
    actions_from_diffusion: bool = False  # act with DDPM samples instead of the policy MLP

    def __post_init__(self) -> None:
        for f in ("use_pretrained_encoder", "use_diffusion", "actions_from_diffusion"):
            _check(isinstance(getattr(self, f), bool), f"variant.{f}", "must be a bool", getattr(self, f))
        _check(not (self.actions_from_diffusion and not self.use_diffusion), "variant.actions_from_diffusion",
               "requires variant.use_diffusion=True", self.actions_from_diffusion)


@dataclass
class TrainConfig(_Section):
    """Policy training."""

    _section = "train"
    _retired = {"augment_recompute": True}  # augmentation recomputes v_s on the moved scene
    _added = {"precision": "fp32", "point_views": 0, "encoder_precision": "fp32"}
    batch_size: int = 32
    lr: float = 5e-4
    lr_schedule: str = "constant"  # paper: no scheduler; "cosine" decays lr to lr_min_ratio × lr at the last step
    lr_min_ratio: float = 0.05
    weight_decay: float = 1e-6
    iterations: int = 50000
    checkpoint_every: int = 5000
    log_every: int = 100
    seed: int = 0
    augment: bool = True  # SE(3) augmentation
    augment_translation: float = 0.125
    augment_yaw_deg: float = 45.0
    # departure (0 = off, at every preset): this many SE(3)-augmented copies of every keyframe sample, made once
    # before the v_s cache, their v_s computed on the moved scene — augmentation without the encoder per step
    augment_copies: int = 0
    # Each keyframe stores point_pool × pointnext.num_points sampled points (with their cached v_s);
    # every step draws a fresh pointnext.num_points of them, so the policy never sees one fixed sample.
    point_pool: int = 1
    # departure (0 = a fresh draw from the pool every step): this many fixed draws of pointnext.num_points points per
    # keyframe, made once with the dataset together with their PointNeXt / fusion neighbour indices, so a step only
    # picks one of them instead of searching neighbours (issue 22)
    point_views: int = 0
    buffer_storage: str = "memmap"  # "memmap" (LazyMemmapStorage) or "memory" (LazyTensorStorage)
    # torch intra-op threads while training (0 = torch's default, one per core); small models on few cores train faster on one
    threads: int = 0
    # arithmetic of the trainable modules' forward: "fp32"; "bf16" (autocast: matmuls and convolutions in bfloat16,
    # parameters, optimizer, losses, point coordinates and neighbour distances in float32); "auto" = bf16 where the
    # device multiplies bfloat16 natively (CPU: avx512_bf16 or AMX; CUDA: compute capability >= 8), else fp32 —
    # decided when training starts and logged (dnact_rl.runtime.autocast_dtype)
    precision: str = "fp32"
    # arithmetic of the frozen encoder wherever it runs for this policy (the v_s cache, the augmented copies' v_s, the
    # actor; not pretraining): "fp32"; "bf16" (its folded oneDNN form, voxel_unet3d.FoldedUNet3D, in bfloat16 on the
    # CPU, v_s returned in float32; float32 where that form does not run); "auto" = bf16 where the CPU multiplies
    # bfloat16 natively — decided when the module is built and logged
    encoder_precision: str = "fp32"

    def __post_init__(self) -> None:
        _positive(self, "batch_size", "lr", "iterations", "checkpoint_every", "log_every")
        _check(self.precision in ("fp32", "bf16", "auto"), "train.precision", "must be 'fp32', 'bf16' or 'auto'", self.precision)
        _check(self.encoder_precision in ("fp32", "bf16", "auto"), "train.encoder_precision",
               "must be 'fp32', 'bf16' or 'auto'", self.encoder_precision)
        _check(isinstance(self.threads, int) and not isinstance(self.threads, bool) and self.threads >= 0,
               "train.threads", "must be an int >= 0 (0 = torch's default)", self.threads)
        _non_negative(self, "weight_decay", "augment_translation", "augment_yaw_deg", "lr_min_ratio")
        _check(self.lr_schedule in ("constant", "cosine"), "train.lr_schedule", "must be 'constant' or 'cosine'", self.lr_schedule)
        _check(self.lr_min_ratio <= 1.0, "train.lr_min_ratio", "must be <= 1", self.lr_min_ratio)
        _check(isinstance(self.augment, bool), "train.augment", "must be a bool", self.augment)
        _check(isinstance(self.point_pool, int) and self.point_pool >= 1, "train.point_pool", "must be an int >= 1", self.point_pool)
        _check(isinstance(self.point_views, int) and not isinstance(self.point_views, bool) and self.point_views >= 0,
               "train.point_views", "must be an int >= 0 (0 = a fresh draw every step)", self.point_views)
        _check(isinstance(self.augment_copies, int) and not isinstance(self.augment_copies, bool) and self.augment_copies >= 0,
               "train.augment_copies", "must be an int >= 0", self.augment_copies)
        _check(self.buffer_storage in ("memmap", "memory"), "train.buffer_storage", "must be 'memmap' or 'memory'", self.buffer_storage)


@dataclass
class EvalConfig(_Section):
    """Evaluation protocol (paper: 25 episodes × 3 seeds, final and best checkpoints)."""

    _section = "eval"
    episodes_per_task: int = 25
    seeds: tuple[int, ...] = (0, 1, 2)
    validation_episodes: int = 5
    seed_base: int = 10_000  # evaluation env seeds = seed_base + 1000 * seed + episode (never demo seeds)
    validation_seed_base: int = 50_000
    generalization: bool = True
    # paper protocol: each evaluation seed is a separately trained policy (train.seed = seed);
    # False = one policy evaluated on every seed's episodes
    train_per_seed: bool = True
    confidence: float = 0.95  # level of the reported intervals (t over seeds, Wilson over episodes)
    # processes the evaluate stage fans its units (checkpoint × task) over; 0 = one per CPU core, at most 4.
    # Units are deterministic, so the results do not depend on it.
    workers: int = 0
    # episodes of one task in one unit (0 = all of them): smaller units share the workers evenly when tasks take
    # unequal time; each unit reloads the policy and the env
    unit_episodes: int = 0

    def __post_init__(self) -> None:
        _positive(self, "episodes_per_task", "validation_episodes")
        _check(self.episodes_per_task <= 1000 and self.validation_episodes <= 1000, "eval.episodes_per_task",
               "and eval.validation_episodes must be <= 1000 (1000 env seeds per evaluation seed)",
               (self.episodes_per_task, self.validation_episodes))
        _check(all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in self.seeds), "eval.seeds",
               "must be non-negative ints", self.seeds)
        _check(len(set(self.seeds)) == len(self.seeds), "eval.seeds", "must not repeat a seed", self.seeds)
        _check(isinstance(self.train_per_seed, bool), "eval.train_per_seed", "must be a bool", self.train_per_seed)
        _check(0 < self.confidence < 1, "eval.confidence", "must be in (0, 1)", self.confidence)
        _check(isinstance(self.workers, int) and not isinstance(self.workers, bool) and self.workers >= 0,
               "eval.workers", "must be an int >= 0 (0 = one per CPU core)", self.workers)
        _check(isinstance(self.unit_episodes, int) and not isinstance(self.unit_episodes, bool) and self.unit_episodes >= 0,
               "eval.unit_episodes", "must be an int >= 0 (0 = a task's episodes in one unit)", self.unit_episodes)
        _check(len(self.seeds) > 0, "eval.seeds", "must list at least one seed", self.seeds)
        _check(self.seed_base >= 10_000, "eval.seed_base", "must be >= 10000 so evaluation never reuses demo seeds", self.seed_base)
        _check(self.validation_seed_base >= self.seed_base + 1000 * (max(self.seeds) + 1), "eval.validation_seed_base",
               "must lie above every test seed", self.validation_seed_base)


@dataclass
class TrackingConfig(_Section):
    """MLflow tracking."""

    _section = "tracking"
    tracking_uri: str | None = None  # None = sqlite:///<workdir>/mlflow.db
    experiment: str = "dnact"
    register_model: bool = True
    model_name: str = "dnact-policy"


# ----------------------------------------------------------------------------- top level
@dataclass
class DNActConfig(_Section):
    """Top-level configuration composing every component."""

    _section = "config"
    preset: str = "paper"
    env: EnvConfig = field(default_factory=EnvConfig)
    demos: DemoConfig = field(default_factory=DemoConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    voxel: VoxelConfig = field(default_factory=VoxelConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    pointnext: PointNeXtConfig = field(default_factory=PointNeXtConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    variant: VariantConfig = field(default_factory=VariantConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)

    def __post_init__(self) -> None:
        _check(self.preset in PRESETS, "config.preset", f"must be one of {PRESETS}", self.preset)
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            hint = get_type_hints(type(self))[f.name]
            if isinstance(hint, type) and issubclass(hint, _Section):
                _check(isinstance(v, hint), f"config.{f.name}", f"must be a {hint.__name__}", type(v).__name__)

    # -- serialisation
    def to_json(self, path: str | Path | None = None) -> str:
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_json(cls, text_or_path: str | Path) -> "DNActConfig":
        p = Path(text_or_path) if not str(text_or_path).lstrip().startswith("{") else None
        text = p.read_text() if p is not None else str(text_or_path)
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ConfigError(f"config JSON {p or '<string>'} is not valid JSON: {e}") from e
        return cls.from_dict(data)

    def section_hash(self, *sections: str) -> str:
        """Hash of the named sections (e.g. ``("demos", "env")``): the cache key of a pipeline stage."""
        blob = json.dumps({s: getattr(self, s).hashed_dict() if s != "preset" else self.preset for s in sections}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def replace(self, **overrides: Any) -> "DNActConfig":
        """Return a copy with dotted overrides applied: ``cfg.replace(**{"train.batch_size": 8})``."""
        data = self.to_dict()
        for key, value in overrides.items():
            node = data
            parts = key.split(".")
            for p in parts[:-1]:
                if p not in node or not isinstance(node[p], dict):
                    raise ConfigError(f"unknown config section {p!r} in override {key!r}")
                node = node[p]
            if parts[-1] not in node:
                section: Any = DNActConfig
                for p in parts[:-1]:
                    section = get_type_hints(section)[p]
                new = section._renamed.get(parts[-1])
                raise ConfigError(f"unknown config field {key!r}" + (f" (renamed {'.'.join([*parts[:-1], new])})" if new else ""))
            node[parts[-1]] = list(value) if isinstance(value, tuple) else value
        return DNActConfig.from_dict(data)


def paper_config() -> DNActConfig:
    """The paper's ten tasks at the paper's sizes (the dataclass defaults)."""
    # the paper's models: Stable Diffusion features, CLIP language (512-d); a pipeline without their weights at hand
    # stops before collecting (dnact_rl.features.require_feature_models)
    return DNActConfig(preset="paper", demos=DemoConfig(tasks=PAPER_TASKS),
                       features=FeatureConfig(extractor="stable-diffusion", language_encoder="clip", language_embed_dim=512))


def tiny_config() -> DNActConfig:
    """Same architecture, scaled so the full pipeline runs on 2 CPU cores in minutes (each value's evidence:
    docs/experiments.md)."""
    return DNActConfig(
        preset="tiny",
        env=EnvConfig(image_size=64, max_keyframes=12),
        # three language-conditioned tasks, two of the paper's; MeatOffGrill, not SlideBlock, whose push start no
        # lever moved (docs/tiny-preset.md "The tiny preset's task set")
        demos=DemoConfig(demos_per_task=25, action_seq_len=4,
                         tasks=("DNAct-TurnTap-v0", "DNAct-LiftCylinder-v0", "DNAct-MeatOffGrill-v0")),
        features=FeatureConfig(feature_dim=64, batch_size=8, input_size=128),
        voxel=VoxelConfig(resolution=32),
        # pretraining that reconstructs the scene: docs/tiny-preset.md "Pretraining at the tiny preset"
        encoder=EncoderConfig(widths=(16, 16, 16, 32, 32, 64), out_channels=16),
        render=RenderConfig(hidden_dim=64, num_layers=2, ray_batch=256, num_samples=24, num_importance=8, pos_freqs=8, dir_freqs=2,
                            density_bias_init=-6.0, normalize_features=True, depth_weight=0.1),
        pretrain=PretrainConfig(iterations=600, lr=2e-3, log_every=20, eval_every=100, checkpoint_every=200, eval_keyframes=4),
        # half of the points above the table, where the objects are; each ball's last LayerNorm after its max pool:
        # cached step 1.16-1.34x, validation 74.2 vs 76.4 % over three seeds (docs/tiny-preset.md "Each ball's last norm ...")
        pointnext=PointNeXtConfig(num_points=512, width=16, num_stages=2, stride=4, radius=0.08, num_neighbors=8,
                                  above_table_fraction=0.5, pool_norm="after"),
        fusion=FusionConfig(language_proj_dim=32, proprio_dim=16, fused_dim=128, sa_points=(64, 16), sa_widths=(64, 128), sa_radius=(0.15, 0.3), num_neighbors=8,
                            pool_norm="after"),
        diffusion=DiffusionConfig(down_dims=(32, 64), kernel_size=3, step_embed_dim=32, cond_embed_dim=64, num_inference_steps=100),
        # point-vote translation and language that selects (docs/paper-vs-code.md "Departures")
        policy=PolicyConfig(hidden_dim=128, translation="point_vote", instruction_whitening=True, language_film=True, pooled_heads=True),
        # the vote is told which points should win; 5° rotation bins smoothed over ±1 bin
        loss=LossConfig(vote_heatmap=1.0, rot_smoothing=1.0),
        # bf16 matmuls where the CPU has them, one torch thread: 6.7 -> 8.7 steps/s in the main job, success within the
        # intervals (docs/tiny-preset.md "Throughput, issue 22")
        # 4 fixed point views per keyframe with their neighbours computed once: cached step 82 -> 66 ms, success within the
        # intervals (docs/tiny-preset.md "Throughput, issue 22")
        # the frozen encoder in bf16 where the CPU has it (v_s cache and actor): actor 18.1 -> 14.3 ms, success within
        # the intervals (docs/tiny-preset.md "The frozen encoder in bfloat16")
        train=TrainConfig(batch_size=16, lr=1e-3, lr_schedule="cosine", iterations=3000, checkpoint_every=1000, log_every=25, augment=False,
                          point_pool=4, point_views=4, buffer_storage="memory", threads=1, precision="auto",
                          encoder_precision="auto"),
        # one trained policy, the paper's 25 test episodes per task; units of 5 episodes keep both workers busy
        eval=EvalConfig(episodes_per_task=25, seeds=(0,), validation_episodes=2, train_per_seed=False, unit_episodes=5),
    )


def paper_tasks_config() -> DNActConfig:
    """The paper's ten tasks, one policy, at the tiny preset's sizes and departures, sized for ~1 h on 2 CPU cores."""
    return tiny_config().replace(**{
        "preset": "paper-tasks",
        "demos.tasks": PAPER_TASKS,
        # PutInDrawer's expert takes 11 keyframes (the paper's episodes: up to 25)
        "env.max_keyframes": 16,
        # ~1,500 keyframe samples from 250 demos (tiny: ~300 from 75): more pretraining and policy steps
        "pretrain.iterations": 1000,
        "pretrain.checkpoint_every": 500,
        "pretrain.eval_every": 250,
        # held-out selection rose from 8000 to 16000 steps (docs/paper-tasks.md "Levers tried on this task set")
        "train.iterations": 16000,
        # two checkpoints chosen between on validation (the best one is tested too)
        "train.checkpoint_every": 8000,
        "train.log_every": 50,
        # fresh point draws every step and the frozen encoder in float32, as the issue-26 units trained (docs/paper-tasks.md
        # "Throughput (issue 22)": the views measured here, success held; a changed train config retrains their DNAct)
        "train.point_views": 0,
        "train.encoder_precision": "fp32",
        "pointnext.pool_norm": "before",
        "fusion.pool_norm": "before",
    })


def smoke_config() -> DNActConfig:
    """Smaller than tiny: for tests of the whole pipeline (seconds per stage, learns nothing)."""
    cfg = tiny_config()
    return cfg.replace(**{
        "preset": "smoke",
        "env.image_size": 32,
        "env.camera_names": ("front", "wrist"),
        "env.max_keyframes": 4,
        "demos.demos_per_task": 1,
        "demos.holdout_per_task": 1,
        "demos.tasks": (),  # every task (tests pass the ones they use)
        "voxel.resolution": 20,  # > 16: the UNet's 1/16 level must keep > 1 voxel for BatchNorm
        "pretrain.iterations": 4,
        "pretrain.log_every": 2,
        "pretrain.eval_every": 2,
        "pretrain.checkpoint_every": 2,
        "render.ray_batch": 64,
        "render.num_samples": 8,
        "render.num_importance": 0,
        "pointnext.num_points": 128,
        "fusion.sa_points": (32, 8),
        "train.iterations": 4,
        "train.checkpoint_every": 2,
        "train.log_every": 2,
        "train.batch_size": 4,
        "eval.episodes_per_task": 1,
        "eval.seeds": (0,),
        "eval.validation_episodes": 1,
        "eval.generalization": False,
        "eval.workers": 1,  # spawning workers costs more than the smoke rollouts
    })


def make_config(preset: str = "tiny", **overrides: Any) -> DNActConfig:
    """Build a preset, then apply dotted overrides (``make_config("tiny", **{"train.lr": 1e-3})``)."""
    makers = {"tiny": tiny_config, "paper-tasks": paper_tasks_config, "paper": paper_config, "smoke": smoke_config}
    if preset not in makers:
        raise ConfigError(f"unknown preset {preset!r}; available presets: {sorted(makers)}")
    cfg = makers[preset]()
    return cfg.replace(**overrides) if overrides else cfg
