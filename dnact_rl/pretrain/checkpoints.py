"""The pretrained encoder's checkpoint (weights + the config that built it) and the feature statistics
saved with it (``render.normalize_features``)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import Tensor

from dnact_rl.config import DNActConfig, EncoderConfig
from dnact_rl.modules.voxel_unet3d import VoxelUNet3D
from storage.checkpoints import CheckpointError, load_checkpoint, save_checkpoint

ENCODER_CHECKPOINT_KIND = "dnact-voxel-encoder"


def _stats_state(feature_stats: tuple[Tensor, Tensor] | None) -> dict[str, Tensor]:
    return {} if feature_stats is None else {"feature_mean": feature_stats[0].cpu(), "feature_std": feature_stats[1].cpu()}


def save_encoder(path: str | Path, encoder: VoxelUNet3D, cfg: DNActConfig, meta: dict[str, Any] | None = None,
                 feature_stats: tuple[Tensor, Tensor] | None = None) -> Path:
    """Write the encoder weights with the config that built it (and the voxel settings it expects).

    ``feature_stats`` (``render.normalize_features``): the per-channel mean / std of the
    feature targets, read back by :func:`load_feature_stats`.
    """
    doc = {"kind": ENCODER_CHECKPOINT_KIND, "config": cfg.to_dict(), "in_channels": encoder.in_channels,
           "voxel_resolution": cfg.voxel.resolution, "bounds": [list(b) for b in cfg.env.bounds], **(meta or {})}
    return save_checkpoint(path, {"encoder": encoder.state_dict(), **_stats_state(feature_stats)}, doc)


def load_feature_stats(checkpoint: str | Path) -> tuple[Tensor, Tensor]:
    """``(mean, std)`` (D,) of the feature targets a checkpoint (encoder or ``step_*`` state) was pretrained against.

    Only runs with ``render.normalize_features`` save them; a checkpoint without them (made
    with normalisation off, or before the statistics were saved) raises
    :class:`CheckpointError` (its features were used un-normalised).
    """
    state, meta = load_checkpoint(checkpoint)
    if "feature_mean" not in state or "feature_std" not in state:
        on = meta.get("config", {}).get("render", {}).get("normalize_features")
        raise CheckpointError(f"checkpoint {checkpoint} holds no feature statistics (render.normalize_features was {on!r}; "
                              "without normalisation the targets were the raw 2D features)")
    return state["feature_mean"], state["feature_std"]


def load_encoder(checkpoint: str | Path) -> VoxelUNet3D:
    """The pretrained encoder of a checkpoint folder (``<out_dir>/encoder`` or a ``step_*`` state), frozen, eval mode."""
    state, meta = load_checkpoint(checkpoint)
    if "encoder" not in state or "config" not in meta or "encoder" not in meta["config"]:
        raise CheckpointError(f"checkpoint {checkpoint} holds no encoder (keys {sorted(state)}, meta kind {meta.get('kind')!r})")
    enc_cfg = EncoderConfig.from_dict(meta["config"]["encoder"])
    in_channels = int(meta.get("in_channels", meta["config"].get("voxel", {}).get("in_channels", 10)))
    encoder = VoxelUNet3D(enc_cfg, in_channels=in_channels)
    try:
        encoder.load_state_dict(state["encoder"])
    except RuntimeError as e:
        raise CheckpointError(f"checkpoint {checkpoint}: encoder weights do not match its config: {e}") from e
    encoder.eval()
    encoder.requires_grad_(False)
    return encoder
