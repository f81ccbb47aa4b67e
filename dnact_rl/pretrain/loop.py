"""The pretraining loop: :func:`pretrain_on_scenes` on in-memory scenes and :func:`pretrain_encoder`
on a demo store with its feature cache (see :mod:`dnact_rl.pretrain`)."""
from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from torch import Tensor

from dnact_rl.config import DNActConfig, ConfigError
from dnact_rl.features.cache import open_feature_cache
from dnact_rl.modules.nerf import NeuralFeatureField
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D, count_parameters
from dnact_rl.objectives.rendering_loss import RenderingLoss, total_loss
from dnact_rl.plots import pretrain_curves_chart
from dnact_rl.pretrain.checkpoints import _stats_state, load_feature_stats, save_encoder
from dnact_rl.pretrain.rendering import evaluate_rendering, save_views_png
from dnact_rl.pretrain.scenes import SceneViews, _StoreScenes, feature_statistics, ray_batch, split_holdout
from dnact_rl.tracking import MetricLogger
from storage.atomic import atomic_write_text
from storage.checkpoints import CheckpointError, latest_checkpoint, load_checkpoint, rng_state, save_checkpoint, set_rng_state

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- results
@dataclass
class PretrainResult:
    """What :func:`pretrain_encoder` produced."""

    checkpoint: Path  # final encoder checkpoint folder (read by load_encoder)
    metrics: dict[str, Any]  # holdout_psnr_before/after, final losses, timings, sizes
    history: list[dict[str, float]] = field(default_factory=list)  # logged training/eval rows
    artifacts: dict[str, Path] = field(default_factory=dict)  # curves.png, views.png, metrics.json


# ----------------------------------------------------------------------------- training
def build_models(cfg: DNActConfig, feature_dim: int, feature_stats: tuple[Tensor, Tensor] | None = None) -> RenderingLoss:
    """Fresh encoder + feature field wrapped in the rendering loss (``feature_stats`` for ``render.normalize_features``)."""
    encoder = VoxelUNet3D(cfg.encoder, in_channels=cfg.voxel.in_channels)
    nff = NeuralFeatureField(cfg.render, cfg.encoder.out_channels, feature_dim, cfg.env.bounds, cfg.voxel.resolution)
    return RenderingLoss(encoder, nff, cfg.render, cfg.env.bounds, feature_stats=feature_stats)


def pretrain_on_scenes(cfg: DNActConfig, train_scenes: Sequence[SceneViews], holdout_scenes: Sequence[SceneViews], out_dir: str | Path,
                       logger: MetricLogger | None = None, progress: bool = True, resume: bool = True,
                       source: dict[str, Any] | None = None, device: str | torch.device | None = None) -> PretrainResult:
    """The pretraining loop on in-memory (or lazily loaded) scenes; see :mod:`dnact_rl.pretrain`.

    ``holdout_scenes`` may be empty: the before/after PSNR is then measured on (fixed rays
    of) the training scenes and ``metrics["eval_split"] == "train"``. Evaluation uses
    ``cfg.pretrain.eval_keyframes`` keyframes spread over the pool, ``cfg.pretrain.eval_rays``
    fixed rays each. ``device`` (default: CUDA when available, else CPU) runs encoder and
    field; scenes stay on the CPU and each step's voxels and rays are moved over. Resuming is
    bit-exact on CPU (the CUDA RNG is not checkpointed).
    """
    if len(train_scenes) == 0:
        raise ValueError("pretraining needs at least one training scene, got none")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    p = cfg.pretrain
    feature_dim = train_scenes[0].feature_dim
    if feature_dim != cfg.features.feature_dim:
        raise ConfigError(f"features.feature_dim is {cfg.features.feature_dim} but the 2D features have {feature_dim} channels")
    torch.manual_seed(p.seed)
    gen = torch.Generator().manual_seed(p.seed)
    device = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    ckpt_dir = out_dir / "checkpoints"
    latest = latest_checkpoint(ckpt_dir) if resume else None
    feature_stats: tuple[Tensor, Tensor] | None = None
    if cfg.render.normalize_features:
        if latest is not None:  # the resumed run keeps the statistics it started with
            feature_stats = load_feature_stats(latest)
        else:
            feature_stats = feature_statistics(train_scenes, p.feature_stats_keyframes)
    loss_fn = build_models(cfg, feature_dim, feature_stats).to(device)
    optimizer = torch.optim.Adam(loss_fn.parameters(), lr=p.lr)
    eval_split = "holdout" if len(holdout_scenes) else "train"
    pool = holdout_scenes if len(holdout_scenes) else train_scenes
    n_eval = min(len(pool), p.eval_keyframes)
    eval_scenes = [pool[int(i)] for i in np.linspace(0, len(pool) - 1, n_eval).round().astype(int)]  # loaded once
    eval_rays = p.eval_rays
    history: list[dict[str, float]] = []
    start = 0
    before: dict[str, float] | None = None
    train_seconds = 0.0
    if latest is not None:
        state, meta = load_checkpoint(latest)
        if meta.get("config", {}).get("encoder") != cfg.encoder.to_dict() or meta.get("feature_dim") != feature_dim:
            raise CheckpointError(f"checkpoint {latest} was made with another encoder config or feature size; use another out_dir or resume=False")
        loss_fn.encoder.load_state_dict(state["encoder"])
        loss_fn.field.load_state_dict(state["field"])
        optimizer.load_state_dict(state["optimizer"])
        for group in optimizer.param_groups:
            group["lr"] = p.lr  # the config's (constant) learning rate, not the saved one
        set_rng_state(state["rng"])
        gen.set_state(state["generator"])
        start, history, before = int(meta["step"]), list(meta["history"]), dict(meta["before"])
        train_seconds = float(meta.get("train_seconds", 0.0))
        log.info("resuming pretraining from %s (step %d)", latest, start)
    if logger is not None and start == 0:
        logger.log_params({f"pretrain.{k}": v for k, v in p.to_dict().items()} | {
            "pretrain.train_scenes": len(train_scenes), "pretrain.holdout_scenes": len(holdout_scenes),
            "pretrain.encoder_parameters": count_parameters(loss_fn.encoder), "pretrain.voxel_resolution": cfg.voxel.resolution})
    if before is None:
        before = evaluate_rendering(loss_fn, eval_scenes, cfg, eval_rays, seed=10_000)
        row = {"step": 0.0, **{f"eval/{k}": v for k, v in before.items()}}
        history.append(row)
        if logger is not None:
            logger.log_metrics({k: v for k, v in row.items() if k != "step"}, step=0)

    def save_full(step: int) -> Path:
        state = {"encoder": loss_fn.encoder.state_dict(), "field": loss_fn.field.state_dict(), "optimizer": optimizer.state_dict(),
                 "rng": rng_state(), "generator": gen.get_state(), **_stats_state(feature_stats)}
        meta = {"kind": "dnact-pretrain-state", "step": step, "history": history, "before": before, "feature_dim": feature_dim,
                "config": cfg.to_dict(), "train_seconds": train_seconds}
        return save_checkpoint(ckpt_dir / f"step_{step:06d}", state, meta)

    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=p.iterations, initial=start, desc="pretrain", unit="it")
    loss_fn.train()
    window: list[dict[str, float]] = []
    for step in range(start + 1, p.iterations + 1):
        t0 = time.perf_counter()
        scene = train_scenes[int(torch.randint(len(train_scenes), (1,), generator=gen))]
        td = ray_batch(scene, cfg, cfg.render.ray_batch, gen).to(device)
        out = loss_fn(td)
        loss = total_loss(out)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        train_seconds += time.perf_counter() - t0
        window.append({"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in out.items() if k.startswith("loss_")},
                       "psnr": float(out["psnr"]), "depth_abs_error": float(out["depth_abs_error"])})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{window[-1]['loss']:.4f}", psnr=f"{window[-1]['psnr']:.1f}", refresh=False)
        if step % p.log_every == 0 or step == p.iterations:
            row = {"step": float(step), **{f"train/{k}": float(np.mean([w[k] for w in window])) for k in window[0]},
                   "train/rays_per_s": cfg.render.ray_batch * step / max(train_seconds, 1e-9)}  # cumulative, across resumes
            window = []
            history.append(row)
            if logger is not None:
                logger.log_metrics({k: v for k, v in row.items() if k != "step"}, step=step)
        if step % p.eval_every == 0 or step == p.iterations:
            ev = evaluate_rendering(loss_fn, eval_scenes, cfg, eval_rays, seed=10_000)
            row = {"step": float(step), **{f"eval/{k}": v for k, v in ev.items()}}
            history.append(row)
            if logger is not None:
                logger.log_metrics({k: v for k, v in row.items() if k != "step"}, step=step)
        if step % p.checkpoint_every == 0 or step == p.iterations:
            save_full(step)
    if bar is not None:
        bar.close()

    after = evaluate_rendering(loss_fn, eval_scenes, cfg, eval_rays, seed=10_000)
    final = save_encoder(out_dir / "encoder", loss_fn.encoder, cfg, meta={"step": p.iterations, "source": source or {}},
                         feature_stats=feature_stats)
    train_rows = [h for h in history if "train/loss" in h]
    metrics: dict[str, Any] = {
        "eval_split": eval_split,
        f"{eval_split}_psnr_before": before["psnr"], f"{eval_split}_psnr_after": after["psnr"],
        "psnr_gain": after["psnr"] - before["psnr"],
        f"{eval_split}_mse_feature_before": before["mse_feature"], f"{eval_split}_mse_feature_after": after["mse_feature"],
        f"{eval_split}_depth_abs_error_before": before["depth_abs_error"], f"{eval_split}_depth_abs_error_after": after["depth_abs_error"],
        **{f"{eval_split}_volume_swap_cost_{when}": ev["volume_swap_cost"] for when, ev in (("before", before), ("after", after))
           if "volume_swap_cost" in ev},
        "train_loss_first": train_rows[0]["train/loss"] if train_rows else float("nan"),
        "train_loss_last": train_rows[-1]["train/loss"] if train_rows else float("nan"),
        "iterations": p.iterations, "train_seconds": train_seconds,
        "rays_per_s": cfg.render.ray_batch * p.iterations / max(train_seconds, 1e-9),  # training steps only, all runs
        "train_scenes": len(train_scenes), "holdout_scenes": len(holdout_scenes),
        "encoder_parameters": count_parameters(loss_fn.encoder), "voxel_resolution": cfg.voxel.resolution,
        "feature_dim": feature_dim, "samples_per_ray": cfg.render.num_samples, "importance_samples_per_ray": cfg.render.num_importance,
    }
    artifacts = {
        "curves": pretrain_curves_chart(history, out_dir / "curves.png"),
        "views": save_views_png(out_dir / "views.png", loss_fn, eval_scenes, cfg),
    }
    metrics_path = out_dir / "metrics.json"
    atomic_write_text(metrics_path, json.dumps(metrics, indent=2, sort_keys=True))
    artifacts["metrics"] = metrics_path
    if logger is not None:
        logger.log_metrics({k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and math.isfinite(float(v))}, step=p.iterations)
        for path in artifacts.values():
            logger.log_artifact(path, "pretrain")
    return PretrainResult(checkpoint=final, metrics=metrics, history=history, artifacts=artifacts)


def pretrain_tasks(cfg: DNActConfig) -> tuple[str, ...]:
    """Tasks whose demos pretrain the encoder: ``cfg.pretrain.tasks``, else ``cfg.demos.tasks`` (empty = all)."""
    return tuple(cfg.pretrain.tasks) or tuple(cfg.demos.tasks)


def pretrain_encoder(cfg: DNActConfig, demo_dir: str | Path | Sequence[str | Path], feature_dir: str | Path,
                     out_dir: str | Path, logger: MetricLogger | None = None, progress: bool = True, resume: bool = True,
                     device: str | torch.device | None = None) -> PretrainResult:
    """Pretrain the 3D encoder on the keyframes of ``demo_dir`` (a demo store, or several read as one:
    :class:`storage.demo_store.DemoStores`) supervised by the 2D features in ``feature_dir``.

    Uses the episodes of :func:`pretrain_tasks` (``cfg.pretrain.tasks``; empty = the
    training tasks ``cfg.demos.tasks``; both empty = every episode in the stores); holds out
    ``cfg.pretrain.holdout_fraction`` of the episodes. See :mod:`dnact_rl.pretrain` for the
    outputs under ``out_dir``.
    """
    from dnact_rl import keys
    from storage.demo_store import open_demo_stores

    store = open_demo_stores(demo_dir)
    cache = open_feature_cache(feature_dir, cfg)
    tasks = set(pretrain_tasks(cfg))
    items: list[tuple[str, int]] = []
    for episode_id in store.episode_ids():
        meta = store.read_header(episode_id)["meta"]
        if tasks and meta.get("task") not in tasks and meta.get("env_id") not in tasks:
            continue
        _, tensors = store.load_raw(episode_id, verify=False)  # only to count keyframes; verified when loaded
        items.extend((episode_id, k) for k in range(int(tensors[f"keyframes.{keys.ACTION}"].shape[0])))
    if not items:
        raise ValueError(f"no keyframes in demo store(s) {demo_dir} for tasks {sorted(tasks) or 'all'}")
    tr, ho = split_holdout([it[0] for it in items], cfg.pretrain.holdout_fraction, cfg.pretrain.seed)
    train_items, held_items = [items[i] for i in tr], [items[i] for i in ho]
    train = _StoreScenes(store, cache, train_items)
    holdout = _StoreScenes(store, cache, held_items)
    demo_dirs = [str(demo_dir)] if isinstance(demo_dir, (str, Path)) else [str(d) for d in demo_dir]
    source = {"demo_dir": demo_dirs[0] if len(demo_dirs) == 1 else demo_dirs, "feature_dir": str(feature_dir), "tasks": sorted(tasks),
              "train_keyframes": len(train_items), "holdout_keyframes": len(held_items),
              "holdout_episodes": sorted({it[0] for it in held_items})}
    return pretrain_on_scenes(cfg, train, holdout, out_dir, logger=logger, progress=progress, resume=resume, source=source,
                              device=device)
