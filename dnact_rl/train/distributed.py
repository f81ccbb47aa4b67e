"""DDP under ``torchrun``: the process group (gloo on CPU, nccl with CUDA) and the wrapped loss."""
from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from torch import nn

from dnact_rl.objectives.dnact_loss import DNActLoss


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
