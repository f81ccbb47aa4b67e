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

The package, by concern:

* :mod:`~dnact_rl.train.dataset` — what the loop trains on: the keyframe dataset with its point
  pool, the v_s cache, SE(3) augmentation (per batch and as augmented copies);
* :mod:`~dnact_rl.train.distributed` — the ``torchrun`` process group and DDP;
* :mod:`~dnact_rl.train.checkpoints` — a run folder: policy checkpoints (save, list, resume, load)
  and the loss history ``losses.jsonl``;
* :mod:`~dnact_rl.train.loop` — :func:`train_policy`, the optimiser and one step, the learning-rate
  schedule, the parameter report.
"""
from __future__ import annotations

from dnact_rl.train.checkpoints import (
    ARCHITECTURE_SECTIONS,
    CHECKPOINT_DIR,
    LOSS_HISTORY,
    load_model,
    load_policy,
    read_history,
)
from dnact_rl.train.dataset import (
    augment_batch,
    augmented_copies,
    compute_semantic_features,
    draw_views,
    subsample_points,
    training_dataset,
    with_point_views,
)
from dnact_rl.train.distributed import DistInfo, setup_distributed, wrap_ddp
from dnact_rl.train.loop import (
    LOSS_KEYS,
    TrainResult,
    check_encoder,
    learning_rate,
    make_optimizer,
    parameter_counts,
    train_policy,
    train_step,
)

__all__ = [
    "ARCHITECTURE_SECTIONS",
    "CHECKPOINT_DIR",
    "DistInfo",
    "LOSS_HISTORY",
    "LOSS_KEYS",
    "TrainResult",
    "augment_batch",
    "augmented_copies",
    "check_encoder",
    "compute_semantic_features",
    "learning_rate",
    "load_model",
    "load_policy",
    "make_optimizer",
    "parameter_counts",
    "read_history",
    "setup_distributed",
    "subsample_points",
    "with_point_views",
    "draw_views",
    "train_policy",
    "train_step",
    "training_dataset",
    "wrap_ddp",
]
