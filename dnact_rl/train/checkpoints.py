"""A training run folder: policy checkpoints (save, list, resume, load) and the loss history.

Checkpoints live in ``<out_dir>/checkpoints/step_XXXXXX`` (:mod:`storage.checkpoints`): model,
optimizer, every rank's RNG states (global and the replay buffer's sampling generator), step and
the frozen encoder's weights, so :func:`load_policy` needs nothing else. ``<out_dir>/losses.jsonl``
holds one JSON line per logged step; a resume drops the lines past its step.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dnact_rl.agent import DNActModel, make_actor
from dnact_rl.config import DNActConfig
from dnact_rl.train.distributed import DistInfo

#: Config sections that decide the network's shapes: a checkpoint is only resumed with equal ones
#: (plus ``env.bounds`` and ``demos.action_seq_len``, see :func:`_arch`).
ARCHITECTURE_SECTIONS = ("voxel", "encoder", "pointnext", "fusion", "diffusion", "policy", "variant")
CHECKPOINT_DIR = "checkpoints"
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
    meta = {"kind": "dnact-policy", "step": step, "config": cfg.to_dict(), "language_embed_dim": model.language_embed_dim,
            "semantic_dim": model.semantic_dim, "world_size": len(rng), "metrics": metrics}
    return save_checkpoint(_checkpoint_dir(out_dir) / f"step_{step:06d}", state, meta)


def _list_checkpoints(out_dir: Path) -> list[Path]:
    folder = _checkpoint_dir(out_dir)
    if not folder.is_dir():
        return []
    found = [p for p in folder.iterdir() if p.is_dir() and p.name.startswith("step_") and (p / "meta.json").is_file()
             and (p / "tensors.safetensors").is_file()]
    return sorted(found, key=lambda p: int(p.name[5:]) if p.name[5:].isdigit() else -1)


def _buffer_generator(buffer: Any) -> torch.Generator | None:
    """The private sampling generator of a TorchRL replay buffer (``generator=`` / ``set_rng``), if any."""
    gen = getattr(buffer, "_rng", None)
    return gen if isinstance(gen, torch.Generator) else None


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
    embed_dim = meta["language_embed_dim"] if "language_embed_dim" in meta else meta["language_dim"]  # the old name
    model = DNActModel(cfg, language_embed_dim=embed_dim, semantic_dim=semantic_dim)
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
