"""Pretrain the 3D encoder by neural rendering, then hand it to the policy frozen.

Library entry points:

* :func:`pretrain_encoder` — from a demo store (keyframe observations) and a 2D feature
  cache: the public stage used by the CLI and the flows.
* :func:`pretrain_on_scenes` — the same loop on in-memory :class:`SceneViews` (tensors);
  :func:`synthetic_box_scenes` makes analytic scenes of coloured boxes for tests and
  benchmarks that need no simulator.
* :func:`load_encoder` — the pretrained :class:`VoxelUNet3D`, frozen, in eval mode.

One training step (paper: Adam, 512 rays): pick one training keyframe, voxelise the fused
point cloud of all its cameras (``cfg.voxel.resolution``³ over ``cfg.env.bounds``), encode
it, and render ``cfg.render.ray_batch`` rays drawn uniformly among the valid pixels
(``POINT_MASK``) of that keyframe's observation cameras; the rays are supervised with the
pixel colour and the cached 2D feature (:class:`RenderingLoss`). Pixels outside the
workspace (mask False) are not supervised: the voxel grid knows nothing about them.
GNFactor's extra rendered views (21 orbiting cameras) would need re-simulating every keyframe
and are not implemented.

Held-out evaluation: whole episodes (or, with one episode, whole keyframes) are held out
(``cfg.pretrain.holdout_fraction``); their PSNR is measured before training and every
``eval_every`` steps on a fixed set of rays, deterministic sample positions, encoder in
eval mode (as the policy will use it). The **volume swap** check renders each evaluated
keyframe's rays with the volume of the next evaluated keyframe (a cyclic shift of the
list, so every ray is rendered once with its own and once with another scene's volume);
``volume_swap_cost`` = normal PSNR − swapped PSNR (dB) says how much the render depends on
the encoded scene (≈ 0: the field ignores ``v``).

With ``cfg.render.normalize_features`` the feature targets are standardised per channel
with statistics of the training features (:func:`feature_statistics` over
``cfg.pretrain.feature_stats_keyframes`` keyframes); they are saved with every
checkpoint and read back by :func:`load_feature_stats`.

Outputs under ``out_dir``: ``checkpoints/step_XXXXXX`` (full state, for resuming),
``encoder`` (final encoder + config; what :func:`load_encoder` reads), ``metrics.json``,
``curves.png`` (loss and PSNR) and ``views.png`` (held-out views: ground-truth and rendered
RGB, PCA of ground-truth and rendered features, ground-truth and rendered depth).

The package, by concern:

* :mod:`~dnact_rl.pretrain.scenes` — :class:`SceneViews` (one keyframe: voxel input and supervision
  views), its rays and voxels, keyframes of a demo store with their cached 2D features, the
  held-out split and the feature statistics;
* :mod:`~dnact_rl.pretrain.synthetic` — :func:`synthetic_box_scenes`;
* :mod:`~dnact_rl.pretrain.rendering` — held-out rendering metrics (PSNR, volume swap), full
  rendered views and ``views.png``;
* :mod:`~dnact_rl.pretrain.checkpoints` — the encoder checkpoint and its feature statistics;
* :mod:`~dnact_rl.pretrain.loop` — :func:`pretrain_on_scenes` and :func:`pretrain_encoder`.
"""
from __future__ import annotations

from dnact_rl.pretrain.checkpoints import ENCODER_CHECKPOINT_KIND, load_encoder, load_feature_stats, save_encoder
from dnact_rl.pretrain.loop import (
    PretrainResult,
    build_models,
    open_feature_cache,
    pretrain_encoder,
    pretrain_on_scenes,
    pretrain_tasks,
)
from dnact_rl.pretrain.rendering import evaluate_rendering, render_scene_views, save_views_png
from dnact_rl.pretrain.scenes import (
    SceneViews,
    feature_statistics,
    ray_batch,
    scene_rays,
    scene_voxels,
    split_holdout,
    split_scenes,
)
from dnact_rl.pretrain.synthetic import synthetic_box_scenes

__all__ = [
    "ENCODER_CHECKPOINT_KIND",
    "PretrainResult",
    "SceneViews",
    "build_models",
    "evaluate_rendering",
    "feature_statistics",
    "load_encoder",
    "load_feature_stats",
    "open_feature_cache",
    "pretrain_encoder",
    "pretrain_on_scenes",
    "pretrain_tasks",
    "ray_batch",
    "render_scene_views",
    "save_encoder",
    "save_views_png",
    "scene_rays",
    "scene_voxels",
    "split_holdout",
    "split_scenes",
    "synthetic_box_scenes",
]
