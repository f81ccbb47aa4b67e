"""Policy training: DNAct's BC + diffusion objective on task-balanced keyframe batches.

Library functions, no orchestration (the Prefect flow ``flows/train.py`` wraps them):

* :func:`compute_semantic_features` — the v_s cache: the frozen encoder is run once per
  keyframe sample (voxelise the full point cloud, encode, sample at ``POINTS``) instead of
  at every training step; :class:`dnact_rl.agent.SemanticFeatures` is the one code path
  for both the cache and the online / augmentation recompute.
* :func:`train_policy` — Adam (``cfg.train``), atomic checkpoints (model + optimizer + every
  rank's RNG state + step) every ``checkpoint_every`` steps and at the end, exact resume
  from the latest complete checkpoint, tqdm progress with the losses, DDP under
  ``torchrun`` (``WORLD_SIZE > 1``: gloo on CPU, nccl on GPU; rank ``r`` seeds its sampler
  with ``seed + 1 + r``; rank 0 writes checkpoints).
* :func:`load_policy` — checkpoint → ``(actor, cfg)`` ready for the TorchRL env.
* :func:`parameter_counts` — per-module parameter report (paper: 11.1M total).

Checkpoints live in ``<out_dir>/checkpoints/step_XXXXXX`` (:mod:`storage.checkpoints`);
each holds the frozen encoder's weights too, so :func:`load_policy` needs nothing else.
"""
from __future__ import annotations

import json
import logging
import math
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from dnact_rl import keys as K
from dnact_rl.agent import DNActModel, SemanticFeatures, make_actor, make_network
from dnact_rl.config import DNActConfig
from dnact_rl.evaluation.report import loss_curve_chart
from dnact_rl.modules.pointnext import num_parameters
from dnact_rl.objectives.dnact_loss import DNActLoss
from dnact_rl.tracking import MetricLogger

log = logging.getLogger(__name__)

#: Config sections that decide the network's shapes: a checkpoint is only resumed with equal ones
#: (plus ``env.bounds`` and ``demos.action_seq_len``, see :func:`_arch`).
ARCHITECTURE_SECTIONS = ("voxel", "encoder", "pointnext", "fusion", "diffusion", "policy", "variant")
CHECKPOINT_DIR = "checkpoints"
LOSS_KEYS = ("loss_trans", "loss_rot", "loss_open", "loss_collision", "loss_diffusion")


@dataclass
class TrainResult:
    """What :func:`train_policy` returns."""

    checkpoint: Path  # the last checkpoint written (the final step)
    checkpoints: list[Path]  # every checkpoint in the run folder, oldest first
    metrics: dict[str, float]  # mean losses over the last ``log_every`` steps, step time, parameter counts
    parameter_counts: dict[str, int] = field(default_factory=dict)
    steps: int = 0
    resumed_from: Path | None = None


# ----------------------------------------------------------------------------- parameter report
def parameter_counts(cfg: DNActConfig, model: DNActModel | None = None, encoder: nn.Module | None = None) -> dict[str, int]:
    """Parameters of each module and the total: 3D encoder, PointNeXt, fusion, noise predictor, policy MLP.

    The 3D encoder is counted as in the paper (frozen, but part of the 11.1M); without a
    pretrained encoder (``variant.use_pretrained_encoder=False``) it counts 0.
    """
    model = DNActModel(cfg) if model is None else model
    counts = {}
    if cfg.variant.use_pretrained_encoder:
        if encoder is None:
            from dnact_rl.modules.voxel_unet3d import VoxelUNet3D

            encoder = VoxelUNet3D(cfg.encoder, in_channels=cfg.voxel.in_channels)
        counts["encoder_3d"] = num_parameters(encoder)
    else:
        counts["encoder_3d"] = 0
    counts.update(model.parameter_counts())
    counts["total"] = sum(counts.values())
    counts["trainable"] = num_parameters(model, trainable_only=True)
    return counts


def check_encoder(encoder: nn.Module, cfg: DNActConfig) -> None:
    """The encoder must be the ``VoxelUNet3D`` that ``cfg.encoder`` describes (checkpoints rebuild it from cfg)."""
    from dnact_rl.modules.voxel_unet3d import VoxelUNet3D

    enc = encoder.encoder if isinstance(encoder, SemanticFeatures) else encoder
    ref = VoxelUNet3D(cfg.encoder, in_channels=cfg.voxel.in_channels)
    have = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    want = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
    if have != want:
        bad = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))[:3]
        raise ValueError(f"the 3D encoder does not match cfg.encoder={cfg.encoder.to_dict()} (e.g. {bad}: "
                         f"{[have.get(k) for k in bad]} vs {[want.get(k) for k in bad]}); was it pretrained with another preset?")


# ----------------------------------------------------------------------------- v_s cache
def compute_semantic_features(dataset: TensorDictBase, encoder: nn.Module, cfg: DNActConfig, batch_size: int = 4,
                              progress: bool = False) -> TensorDict:
    """The v_s cache: frozen-encoder features at every keyframe sample's ``POINTS``.

    Args:
        dataset: TensorDict[K] with ``POINT_MAP, POINT_MASK, RGB`` (the full point cloud) and ``POINTS``.
        encoder: the frozen 3D encoder (``dnact_rl.pretrain.load_encoder``).
        cfg: configuration (``env.bounds``, ``voxel.resolution``).
        batch_size: observations voxelised and encoded at once.

    Returns:
        TensorDict[K] with ``SEMANTIC_FEATURES`` (K, N, D_s) float32.
    """
    missing = [k for k in (K.POINT_MAP, K.POINT_MASK, K.RGB, K.POINTS) if k not in dataset.keys()]
    if missing:
        raise KeyError(f"compute_semantic_features: the dataset lacks {missing}")
    module = encoder if isinstance(encoder, SemanticFeatures) else SemanticFeatures(encoder, cfg.env.bounds, cfg.voxel.resolution)
    module.eval()
    device = next(module.encoder.parameters()).device
    n = dataset.shape[0]
    out = []
    rows = range(0, n, batch_size)
    if progress:
        from tqdm.auto import tqdm

        rows = tqdm(rows, desc="v_s cache", unit="batch")
    for s in rows:
        b = dataset[s:s + batch_size].select(K.POINT_MAP, K.POINT_MASK, K.RGB, K.POINTS).to(device)
        out.append(module(b[K.POINT_MAP], b[K.POINT_MASK], b[K.RGB], b[K.POINTS]).float().cpu())
    return TensorDict({K.SEMANTIC_FEATURES: torch.cat(out)}, batch_size=[n])


def learning_rate(cfg: DNActConfig, step: int) -> float:
    """The learning rate of training step ``step`` (1-based): ``train.lr``, or its cosine decay to
    ``lr_min_ratio × lr`` at ``train.iterations``. A function of the step alone, so resumed runs match."""
    t = cfg.train
    if t.lr_schedule == "constant":
        return t.lr
    frac = min(max(step - 1, 0) / max(t.iterations - 1, 1), 1.0)
    return t.lr * (t.lr_min_ratio + (1.0 - t.lr_min_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac)))


# ----------------------------------------------------------------------------- point pool
def training_dataset(store_dir: str | Path, cfg: DNActConfig, language_encoder: Any, **kwargs: Any) -> TensorDict:
    """The keyframe dataset ``train_policy`` expects: ``train.point_pool × pointnext.num_points`` points
    per keyframe (see :func:`subsample_points`) and the store's intermediate samples; ``kwargs`` go to
    ``build_keyframe_dataset``."""
    from dnact_rl.data.replay import build_keyframe_dataset

    pooled = cfg.replace(**{"pointnext.num_points": cfg.pointnext.num_points * cfg.train.point_pool})
    kwargs.setdefault("intermediate", True)  # PerAct's demo augmentation, where the store has it (demos.intermediate_every)
    return build_keyframe_dataset(store_dir, pooled, language_encoder, **kwargs)


def subsample_points(batch: TensorDictBase, num_points: int) -> TensorDictBase:
    """Draw ``num_points`` of each sample's stored point pool (``train.point_pool``), the same indices for
    ``POINTS``, ``POINT_RGB`` and the cached ``SEMANTIC_FEATURES``; uses the (checkpointed) global torch RNG."""
    pool = batch[K.POINTS].shape[-2]
    if pool == num_points:
        return batch
    if pool < num_points:
        raise ValueError(f"batch has {pool} points per sample, fewer than pointnext.num_points={num_points}")
    lead = batch[K.POINTS].shape[:-2]
    idx = torch.rand(*lead, pool).argsort(dim=-1)[..., :num_points]
    out = batch.clone(False)
    for key in (K.POINTS, K.POINT_RGB, K.SEMANTIC_FEATURES):
        if key in batch.keys():
            v = batch[key]
            out.set(key, torch.gather(v, -2, idx.unsqueeze(-1).expand(*idx.shape, v.shape[-1])))
    return out


# ----------------------------------------------------------------------------- augmentation
def augment_batch(batch: TensorDictBase, cfg: DNActConfig, max_tries: int = 10,
                  keep_semantic_features: bool = False) -> TensorDictBase:
    """SE(3) augmentation: a random translation (±``train.augment_translation`` m per axis) and yaw
    (±``train.augment_yaw_deg``) about the vertical axis through the workspace centre.

    Applied consistently to ``POINTS, POINT_MAP`` (the full cloud, for the v_s recompute),
    the TCP pose in ``PROPRIO``, ``TARGET_TRANS``, ``TARGET_ROT`` and ``ACTION_SEQ``.
    Perturbations that would move the target outside the workspace are redrawn (up to
    ``max_tries``; a sample that never fits is left unchanged). Draws from the global RNG,
    so checkpointed RNG states make resumed runs exact. ``SEMANTIC_FEATURES`` are dropped
    (recomputed on the moved scene by the network) unless ``keep_semantic_features``, which
    keeps each point's cached v_s attached to the moved point (``train.augment_recompute=False``).
    """
    from dnact_rl.data.actions import denormalize_action, normalize_action
    from dnact_rl.data.rotation import bins_to_quaternion, quaternion_to_bins
    from dnact_rl.geometry import matrix_to_quaternion, quaternion_to_matrix

    td = batch.clone(False)
    B = td.shape[0]
    bounds = torch.as_tensor(cfg.env.bounds, dtype=torch.float32)
    lo, hi = bounds[0], bounds[1]
    centre = (lo + hi) / 2
    centre = torch.stack([centre[0], centre[1], torch.tensor(0.0)])
    t_max, yaw_max = cfg.train.augment_translation, math.radians(cfg.train.augment_yaw_deg)
    target = td[K.TARGET_TRANS].float()
    shift = torch.zeros(B, 3)
    rot = torch.eye(3).expand(B, 3, 3).clone()
    pending = torch.ones(B, dtype=torch.bool)
    for _ in range(max_tries):
        s = (torch.rand(B, 3) * 2 - 1) * t_max
        a = (torch.rand(B) * 2 - 1) * yaw_max
        c, sn = torch.cos(a), torch.sin(a)
        r = torch.zeros(B, 3, 3)
        r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -sn, sn, c, 1.0
        moved = torch.einsum("bij,bj->bi", r, target - centre) + centre + s
        ok = pending & ((moved >= lo) & (moved <= hi)).all(-1)
        shift[ok], rot[ok] = s[ok], r[ok]
        pending &= ~ok
        if not bool(pending.any()):
            break

    def move(p: torch.Tensor) -> torch.Tensor:  # (B, ..., 3) world points
        flat = p.reshape(B, -1, 3).float()
        out = torch.einsum("bij,bnj->bni", rot, flat - centre) + centre + shift.unsqueeze(1)
        return out.reshape(p.shape).to(p.dtype)

    def turn(q: torch.Tensor) -> torch.Tensor:  # (B, ..., 4) wxyz
        m = quaternion_to_matrix(q.reshape(B, -1, 4).double())
        out = matrix_to_quaternion(rot.double().unsqueeze(1) @ m)
        return out.reshape(q.shape).to(q.dtype)

    td[K.POINTS] = move(td[K.POINTS])
    if K.POINT_MAP in td.keys():
        td[K.POINT_MAP] = move(td[K.POINT_MAP])
    td[K.TARGET_TRANS] = move(td[K.TARGET_TRANS].unsqueeze(1)).squeeze(1)
    q_target = bins_to_quaternion(td[K.TARGET_ROT].reshape(B, 3), cfg.policy.rotation_bins)
    td[K.TARGET_ROT] = quaternion_to_bins(turn(q_target.unsqueeze(1)).squeeze(1), cfg.policy.rotation_bins).reshape(td[K.TARGET_ROT].shape)
    prop = td[K.PROPRIO].clone()
    prop[:, :3] = move(prop[:, :3].unsqueeze(1)).squeeze(1)
    prop[:, 3:7] = turn(prop[:, 3:7].unsqueeze(1)).squeeze(1)
    td[K.PROPRIO] = prop
    if K.ACTION_SEQ in td.keys():
        seq = denormalize_action(td[K.ACTION_SEQ].float(), cfg.env.bounds)
        seq = torch.cat([move(seq[..., :3]), turn(seq[..., 3:7]), seq[..., 7:]], dim=-1)
        td[K.ACTION_SEQ] = normalize_action(seq, cfg.env.bounds).to(td[K.ACTION_SEQ].dtype)
    if not keep_semantic_features:
        td.pop(K.SEMANTIC_FEATURES, None)  # stale after moving the scene: recomputed by the network
    return td


def augmented_copies(dataset: TensorDictBase, cfg: DNActConfig) -> TensorDictBase:
    """``dataset`` followed by ``train.augment_copies`` SE(3)-augmented copies of every row (:func:`augment_batch`).

    The copies move the full point cloud (``POINT_MAP``) with the points and targets, so the v_s
    computed afterwards from the moved scene matches the moved points — augmentation
    consistent with the cached v_s. Drawn from a private RNG stream seeded by ``train.seed``
    (the global RNG is left as it was), so the same config gives the same copies.
    """
    copies = int(cfg.train.augment_copies)
    if copies == 0:
        return dataset
    if K.POINT_MAP not in dataset.keys():
        raise KeyError("train.augment_copies > 0 needs the full point clouds (POINT_MAP) in the dataset "
                       "(build it with include_images=True)")
    if K.SEMANTIC_FEATURES in dataset.keys():
        raise ValueError("train.augment_copies > 0: augment the dataset before its v_s cache is computed, not after")
    base = dataset.to_tensordict() if hasattr(dataset, "to_tensordict") else dataset
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(cfg.train.seed) + 104_729)
        moved = [augment_batch(base, cfg) for _ in range(copies)]
    return torch.cat([base, *moved])


# ----------------------------------------------------------------------------- distributed
@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    initialised_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup_distributed() -> DistInfo:
    """Join the ``torchrun`` process group when ``WORLD_SIZE > 1`` (gloo on CPU, nccl with CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    here = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
        here = True
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
    return DistInfo(dist.get_rank(), dist.get_world_size(), local, here)


def wrap_ddp(loss: DNActLoss, info: DistInfo) -> nn.Module:
    """``DistributedDataParallel`` over the loss module (gradients all-reduced, averaged over ranks)."""
    if not info.enabled:
        return loss
    from torch.nn.parallel import DistributedDataParallel

    device_ids = [info.local_rank] if torch.cuda.is_available() else None
    # no buffer sync per forward: the only buffers are constants and the frozen encoder's BatchNorm statistics
    return DistributedDataParallel(loss, device_ids=device_ids, forward_sync_buffers=False)


# ----------------------------------------------------------------------------- checkpoints
LOSS_HISTORY = "losses.jsonl"


def _append_history(path: Path, step: int, metrics: dict[str, float]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        f.write(json.dumps({"step": int(step), **{k: float(v) for k, v in metrics.items()}}) + "\n")


def read_history(path: str | Path) -> list[dict[str, float]]:
    """The logged training metrics of a run folder's ``losses.jsonl``, one dict per logged step
    (a torn last line from an interrupted run is skipped)."""
    rows = []
    for line in Path(path).read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def _truncate_history(path: Path, start: int) -> None:
    """Keep only the lines up to ``start`` (a resume re-trains and re-logs the steps after its checkpoint)."""
    if path.is_file():
        keep = [r for r in read_history(path) if int(r.get("step", 0)) <= start]
        path.write_text("".join(json.dumps(r) + "\n" for r in keep))


def _checkpoint_dir(out_dir: Path) -> Path:
    return Path(out_dir) / CHECKPOINT_DIR


def _arch(cfg: DNActConfig) -> dict[str, Any]:
    arch = {s: getattr(cfg, s).to_dict() for s in ARCHITECTURE_SECTIONS}
    arch["env.bounds"] = cfg.env.to_dict()["bounds"]
    arch["demos.action_seq_len"] = cfg.demos.action_seq_len
    return arch


def _gather_rng(info: DistInfo, buffer: Any) -> list[dict[str, Any]]:
    """Every rank's RNG states: python / numpy / torch global and the replay buffer's sampling generator."""
    from storage.checkpoints import rng_state

    gen = _buffer_generator(buffer)
    state = {"global": rng_state(), "buffer": gen.get_state() if gen is not None else None}
    if not info.enabled:
        return [state]
    import torch.distributed as dist

    states: list[Any] = [None] * info.world_size
    dist.all_gather_object(states, state)
    return states


def _save(out_dir: Path, step: int, cfg: DNActConfig, model: DNActModel, optimizer: torch.optim.Optimizer,
          encoder: nn.Module | None, rng: list[dict[str, Any]], metrics: dict[str, float]) -> Path:
    from storage.checkpoints import save_checkpoint

    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "rng": rng, "step": step,
             "encoder": encoder.state_dict() if encoder is not None else None}
    meta = {"kind": "dnact-policy", "step": step, "config": cfg.to_dict(), "language_dim": model.language_dim,
            "semantic_dim": model.semantic_dim, "world_size": len(rng), "metrics": metrics}
    return save_checkpoint(_checkpoint_dir(out_dir) / f"step_{step:06d}", state, meta)


def _list_checkpoints(out_dir: Path) -> list[Path]:
    folder = _checkpoint_dir(out_dir)
    if not folder.is_dir():
        return []
    found = [p for p in folder.iterdir() if p.is_dir() and p.name.startswith("step_") and (p / "meta.json").is_file()
             and (p / "tensors.safetensors").is_file()]
    return sorted(found, key=lambda p: int(p.name[5:]) if p.name[5:].isdigit() else -1)


# ----------------------------------------------------------------------------- training
def _make_buffer(dataset: TensorDictBase, cfg: DNActConfig, seed: int):
    from dnact_rl.data.replay import make_replay_buffer

    return make_replay_buffer(dataset, cfg, seed=seed)


def _buffer_generator(buffer: Any) -> torch.Generator | None:
    """The private sampling generator of a TorchRL replay buffer (``generator=`` / ``set_rng``), if any."""
    gen = getattr(buffer, "_rng", None)
    return gen if isinstance(gen, torch.Generator) else None


def _check_dataset(dataset: TensorDictBase, cfg: DNActConfig, need_obs: bool) -> None:
    need = [K.POINTS, K.POINT_RGB, K.PROPRIO, K.LANG_EMB, K.TARGET_TRANS, K.TARGET_ROT, K.TARGET_OPEN, K.TARGET_COLLISION]
    if cfg.variant.use_diffusion:
        need.append(K.ACTION_SEQ)
    if need_obs:
        need += [K.POINT_MAP, K.POINT_MASK, K.RGB]
    missing = [k for k in need if k not in dataset.keys()]
    if missing:
        raise KeyError(f"train_policy: the dataset lacks {missing}; it has {sorted(dataset.keys())}")
    n, want = dataset[K.POINTS].shape[-2], cfg.pointnext.num_points * cfg.train.point_pool
    if n != want:
        raise ValueError(f"dataset POINTS has {n} points per sample, expected train.point_pool × pointnext.num_points = "
                         f"{cfg.train.point_pool} × {cfg.pointnext.num_points} = {want} (build it with training_dataset)")


def train_policy(cfg: DNActConfig, dataset: TensorDictBase, out_dir: str | Path, encoder: nn.Module | None = None,
                 logger: MetricLogger | None = None, resume: bool = True, progress: bool = True,
                 replay_buffer: Any | None = None) -> TrainResult:
    """Train the DNAct policy for ``cfg.train.iterations`` steps (resuming from ``out_dir`` when possible).

    Args:
        cfg: configuration (``train``, ``loss``, ``variant`` and the module sections).
        dataset: keyframe samples, TensorDict[K] (``dnact_rl.data.replay.build_keyframe_dataset``).
            Without ``SEMANTIC_FEATURES`` the v_s cache is computed here with ``encoder``.
        out_dir: run folder; checkpoints go to ``out_dir/checkpoints``.
        encoder: the frozen 3D encoder (needed with ``variant.use_pretrained_encoder``).
        logger: optional :class:`~dnact_rl.tracking.MetricLogger` (losses every ``log_every`` steps).
        resume: continue from the latest complete checkpoint in ``out_dir`` if there is one.
        progress: show a tqdm bar with the losses (rank 0 only).
        replay_buffer: anything with ``.sample() -> TensorDict`` giving task-balanced batches
            of ``cfg.train.batch_size``; default ``make_replay_buffer(dataset, cfg)``.
    """
    out_dir = Path(out_dir)
    info = setup_distributed()
    device = torch.device(f"cuda:{info.local_rank}" if torch.cuda.is_available() else "cpu")
    use_vs = cfg.variant.use_pretrained_encoder
    augment = cfg.train.augment
    recompute = augment and cfg.train.augment_recompute and use_vs  # v_s through the encoder every step
    if use_vs and encoder is None:
        if recompute or K.SEMANTIC_FEATURES not in dataset.keys():
            raise ValueError("train_policy: variant.use_pretrained_encoder=True needs the frozen 3D encoder "
                             "(encoder=None and no cached SEMANTIC_FEATURES / augmentation on)")
    _check_dataset(dataset, cfg, need_obs=recompute)
    if use_vs and encoder is not None:
        check_encoder(encoder, cfg)
    if cfg.train.augment_copies and K.SEMANTIC_FEATURES not in dataset.keys():
        n_rows = dataset.shape[0]
        dataset = augmented_copies(dataset, cfg)
        log.info("%d keyframe samples + %d augmented copies each", n_rows, cfg.train.augment_copies)
    if use_vs and not recompute and K.SEMANTIC_FEATURES not in dataset.keys():
        encoder.to(device)
        t0 = time.perf_counter()
        cache = compute_semantic_features(dataset, encoder, cfg, progress=progress and info.rank == 0)
        dataset = dataset.clone(False)
        dataset[K.SEMANTIC_FEATURES] = cache[K.SEMANTIC_FEATURES]
        log.info("v_s cache for %d keyframe samples in %.1f s", dataset.shape[0], time.perf_counter() - t0)

    torch.manual_seed(cfg.train.seed)  # identical initial weights on every rank
    model = DNActModel(cfg, language_dim=dataset[K.LANG_EMB].shape[-1],
                       semantic_dim=getattr(encoder, "out_channels", None) if encoder is not None else
                       (dataset[K.SEMANTIC_FEATURES].shape[-1] if use_vs else None))
    if model.instruction_whitening is not None:  # statistics of this dataset's instructions (a resume restores the saved ones)
        model.instruction_whitening.fit(dataset[K.LANG_EMB])
    semantic = None
    if use_vs and encoder is not None:
        semantic = encoder if isinstance(encoder, SemanticFeatures) else SemanticFeatures(encoder, cfg.env.bounds, cfg.voxel.resolution)
    network = make_network(cfg, model, semantic if recompute else None)
    loss = DNActLoss(network, model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion).to(device)
    if semantic is not None:
        semantic.to(device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = make_optimizer(cfg, params)
    counts = parameter_counts(cfg, model, semantic.encoder if semantic is not None else None)

    sampler_seed = cfg.train.seed + 1 + info.rank  # each rank its own sampler / noise stream
    torch.manual_seed(sampler_seed)
    np.random.seed(sampler_seed)
    random.seed(sampler_seed)
    if replay_buffer is None:
        keep = dataset if recompute else dataset.exclude(K.POINT_MAP, K.POINT_MASK, K.RGB)
        replay_buffer = _make_buffer(keep, cfg, sampler_seed)
    buffer = replay_buffer
    start, resumed_from = 0, None
    checkpoints = _list_checkpoints(out_dir) if resume else []
    latest = checkpoints[-1] if checkpoints else None
    if info.enabled:  # rank 0 decides, before any rank can write: every rank resumes from the same step
        import torch.distributed as dist

        choice = [latest]
        dist.broadcast_object_list(choice, src=0)
        latest = choice[0]
    if latest is not None:
        start = _resume(latest, cfg, model, optimizer, info, buffer)
        resumed_from = latest
        log.info("resumed from %s (step %d)", latest, start)
    train_module = wrap_ddp(loss, info)
    loss.train()

    if logger is not None and info.rank == 0:
        logger.log_params({f"params/{k}": v for k, v in counts.items()} | {"world_size": info.world_size})
    log.info("parameters: %s", ", ".join(f"{k}={v:,}" for k, v in counts.items()))

    iterations = cfg.train.iterations
    history = out_dir / LOSS_HISTORY  # one JSON line per logged step; a resume drops lines past its step
    if info.rank == 0:
        _truncate_history(history, start)
    bar = None
    if progress and info.rank == 0:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=start, desc="train", unit="step", dynamic_ncols=True)
    window: dict[str, list[float]] = {}
    last_metrics: dict[str, float] = {}
    step_times: list[float] = []
    saved_any = resumed_from is not None
    for step in range(start + 1, iterations + 1):
        t0 = time.perf_counter()
        batch = subsample_points(buffer.sample(), cfg.pointnext.num_points)
        if augment:
            batch = augment_batch(batch, cfg, keep_semantic_features=not recompute)
        batch = batch.to(device)
        lr = learning_rate(cfg, step)
        for group in optimizer.param_groups:
            group["lr"] = lr
        losses = train_step(train_module, optimizer, batch) | {"lr": lr}
        step_times.append(time.perf_counter() - t0)
        for k, v in losses.items():
            window.setdefault(k, []).append(v)
        if step % cfg.train.log_every == 0 or step == iterations:
            last_metrics = {k: sum(v) / len(v) for k, v in window.items()}
            last_metrics["step_seconds"] = sum(step_times) / len(step_times)
            window, step_times = {}, []
            if info.rank == 0:
                _append_history(history, step, last_metrics)
                if logger is not None:
                    logger.log_metrics(last_metrics, step=step)
        if bar is not None:
            bar.update(1)
            bar.set_postfix({k[5:]: f"{v:.3g}" for k, v in losses.items() if k.startswith("loss_")}, refresh=False)
        if step % cfg.train.checkpoint_every == 0 or step == iterations:
            rng = _gather_rng(info, buffer)
            saved_any = True
            if info.rank == 0:
                _save(out_dir, step, cfg, model, optimizer, semantic.encoder if semantic is not None else None,
                                  rng, last_metrics)
            if info.enabled:
                import torch.distributed as dist

                dist.barrier()
    if bar is not None:
        bar.close()
    if not saved_any:  # nothing left to train and no checkpoint: write the initial state
        rng = _gather_rng(info, buffer)
        if info.rank == 0:
            _save(out_dir, start, cfg, model, optimizer, semantic.encoder if semantic is not None else None, rng, last_metrics)
    last_ckpt = _checkpoint_dir(out_dir) / f"step_{max(start, iterations):06d}"  # the same path on every rank
    if info.initialised_here:
        import torch.distributed as dist

        dist.destroy_process_group()
    if info.rank == 0 and history.is_file():
        png = loss_curve_chart(read_history(history), out_dir / "loss_curves.png",
                               title=f"training losses ({cfg.preset}, seed {cfg.train.seed})")
        if logger is not None and hasattr(logger, "log_artifact"):
            logger.log_artifact(png, "train")
    metrics = dict(last_metrics) | {f"params/{k}": float(v) for k, v in counts.items()}
    return TrainResult(checkpoint=last_ckpt, checkpoints=_list_checkpoints(out_dir), metrics=metrics,
                       parameter_counts=counts, steps=iterations, resumed_from=resumed_from)


def make_optimizer(cfg: DNActConfig, params) -> torch.optim.Adam:
    """Adam over ``params`` with ``cfg.train``'s lr and weight decay, as torch's fused kernel: the same update up to
    rounding (~1e-16 apart in float64) in one pass per tensor instead of ~5 ops each (tiny step: 19.6 -> 3.6 ms on CPU)."""
    return torch.optim.Adam(params, lr=cfg.train.lr, weight_decay=cfg.train.weight_decay, fused=True)


def train_step(train_module: nn.Module, optimizer: torch.optim.Optimizer, batch: TensorDictBase) -> dict[str, float]:
    """One optimisation step: sum of the ``loss_*`` terms, backward, Adam step. Returns the loss values."""
    out = train_module(batch)
    total = sum(out[k] for k in out.keys() if k.startswith("loss_"))
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()
    values = {k: float(out[k].detach()) for k in out.keys() if k.startswith("loss_")}
    values["loss"] = float(total.detach())
    return values


def _resume(path: Path, cfg: DNActConfig, model: DNActModel, optimizer: torch.optim.Optimizer, info: DistInfo,
            buffer: Any) -> int:
    from storage.checkpoints import load_checkpoint, set_rng_state

    state, meta = load_checkpoint(path)
    saved = DNActConfig.from_dict(meta["config"])
    a, b = _arch(saved), _arch(cfg)
    if a != b:
        diff = [s for s in a if a[s] != b[s]]
        raise ValueError(f"cannot resume from {path}: its config differs in section(s) {diff}; use another out_dir or resume=False")
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    rng = state["rng"]
    if len(rng) != info.world_size:
        raise ValueError(f"cannot resume {path} written by {len(rng)} process(es) with {info.world_size}")
    set_rng_state(rng[info.rank]["global"])
    gen = _buffer_generator(buffer)
    saved_gen = rng[info.rank]["buffer"]
    if (gen is None) != (saved_gen is None):
        raise ValueError(f"cannot resume {path}: the replay buffer {'has' if gen is not None else 'has no'} sampling generator, "
                         f"the checkpoint {'has none' if saved_gen is None else 'has one'}")
    if gen is not None:
        gen.set_state(saved_gen)
    return int(state["step"])


# ----------------------------------------------------------------------------- loading
def load_model(checkpoint: str | Path) -> tuple[DNActModel, nn.Module | None, DNActConfig]:
    """Checkpoint → ``(model, frozen encoder or None, cfg)`` (eval mode, CPU)."""
    from storage.checkpoints import CheckpointError, load_checkpoint

    state, meta = load_checkpoint(checkpoint)
    if meta.get("kind") != "dnact-policy":
        raise CheckpointError(f"{checkpoint} is not a DNAct policy checkpoint (kind={meta.get('kind')!r})")
    cfg = DNActConfig.from_dict(meta["config"])
    semantic_dim = meta.get("semantic_dim") or None
    model = DNActModel(cfg, language_dim=meta["language_dim"], semantic_dim=semantic_dim)
    model.load_state_dict(state["model"])
    model.eval()
    encoder = None
    if cfg.variant.use_pretrained_encoder:
        if state.get("encoder") is None:
            raise CheckpointError(f"{checkpoint} uses a pretrained encoder but holds no encoder weights")
        from dnact_rl.modules.voxel_unet3d import VoxelUNet3D

        encoder = VoxelUNet3D(cfg.encoder, in_channels=cfg.voxel.in_channels)
        encoder.load_state_dict(state["encoder"])
        encoder.eval()
    return model, encoder, cfg


def load_policy(checkpoint: str | Path) -> tuple[Any, DNActConfig]:
    """Checkpoint → ``(actor, cfg)``: the TensorDictSequential of :func:`dnact_rl.agent.make_actor`, eval mode."""
    model, encoder, cfg = load_model(checkpoint)
    actor = make_actor(cfg, encoder=encoder, model=model)
    actor.eval()
    return actor, cfg
