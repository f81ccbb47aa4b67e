"""The training loop: :func:`train_policy`, the optimiser and one step, the learning-rate schedule,
and the per-module parameter report (see :mod:`dnact_rl.train`)."""
from __future__ import annotations

import logging
import math
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from dnact_rl import keys as K
from dnact_rl.agent import DNActModel, SemanticFeatures, encoder_arithmetic, make_network, semantic_features
from dnact_rl.config import DNActConfig
from dnact_rl.modules.pointnext import num_parameters
from dnact_rl.objectives.dnact_loss import DNActLoss
from dnact_rl.plots import loss_curve_chart
from dnact_rl.runtime import autocast_dtype
from dnact_rl.tracking import MetricLogger
from dnact_rl.train.checkpoints import (
    LOSS_HISTORY,
    _append_history,
    _checkpoint_dir,
    _gather_rng,
    _list_checkpoints,
    _resume,
    _save,
    _truncate_history,
    read_history,
)
from dnact_rl.train.dataset import (augment_batch, augmented_copies, compute_semantic_features, draw_views, subsample_points,
                                    with_point_views)
from dnact_rl.train.distributed import setup_distributed, wrap_ddp

log = logging.getLogger(__name__)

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


def learning_rate(cfg: DNActConfig, step: int) -> float:
    """The learning rate of training step ``step`` (1-based): ``train.lr``, or its cosine decay to
    ``train.lr_min_ratio × train.lr`` at the last iteration. A function of the step alone, so resumed runs match."""
    t = cfg.train
    if t.lr_schedule == "constant":
        return t.lr
    frac = min(max(step - 1, 0) / max(t.iterations - 1, 1), 1.0)
    return t.lr * (t.lr_min_ratio + (1.0 - t.lr_min_ratio) * 0.5 * (1.0 + math.cos(math.pi * frac)))


# ----------------------------------------------------------------------------- training
def _make_buffer(dataset: TensorDictBase, cfg: DNActConfig, seed: int):
    from dnact_rl.data.replay import make_replay_buffer

    return make_replay_buffer(dataset, cfg, seed=seed)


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
    threads = torch.get_num_threads()
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    try:
        return _train_policy(cfg, dataset, out_dir, encoder, logger, resume, progress, replay_buffer)
    finally:
        torch.set_num_threads(threads)


def _train_policy(cfg: DNActConfig, dataset: TensorDictBase, out_dir: str | Path, encoder: nn.Module | None,
                  logger: MetricLogger | None, resume: bool, progress: bool, replay_buffer: Any | None) -> TrainResult:
    out_dir = Path(out_dir)
    info = setup_distributed()
    device = torch.device(f"cuda:{info.local_rank}" if torch.cuda.is_available() else "cpu")
    use_vs = cfg.variant.use_pretrained_encoder
    augment = cfg.train.augment
    recompute = augment and use_vs  # v_s through the encoder on every augmented batch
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
    model = DNActModel(cfg, language_embed_dim=dataset[K.LANG_EMB].shape[-1],
                       semantic_dim=getattr(encoder, "out_channels", None) if encoder is not None else
                       (dataset[K.SEMANTIC_FEATURES].shape[-1] if use_vs else None))
    if model.instruction_whitening is not None:  # statistics of this dataset's instructions (a resume restores the saved ones)
        model.instruction_whitening.fit(dataset[K.LANG_EMB])
    semantic = None
    if use_vs and encoder is not None:
        semantic = semantic_features(cfg, encoder)
    views = cfg.train.point_views
    if views:
        t0 = time.perf_counter()
        dataset = with_point_views(dataset, cfg, model)
        log.info("%d fixed point views per keyframe sample and their neighbours in %.1f s", views, time.perf_counter() - t0)
    network = make_network(cfg, model, semantic if recompute else None, planned=bool(views))
    precision, precision_why = autocast_dtype(cfg.train.precision, device.type)
    log.info("training arithmetic: %s", precision_why)
    loss = DNActLoss(network, model.noise_predictor, weights=cfg.loss, diffusion=cfg.diffusion, autocast=precision).to(device)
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
        encoder_why = encoder_arithmetic(cfg)[1] if semantic is not None else "no frozen encoder in training"
        logger.log_params({f"params/{k}": v for k, v in counts.items()} | {"world_size": info.world_size,
                                                                          "torch_threads": torch.get_num_threads(),
                                                                          "train_arithmetic": precision_why,
                                                                          "encoder_arithmetic": encoder_why})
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
        batch = draw_views(buffer.sample()) if views else subsample_points(buffer.sample(), cfg.pointnext.num_points)
        if augment:
            batch = augment_batch(batch, cfg)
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
