"""dnact-rl: DNAct (diffusion-guided multi-task 3D policy learning) as a TorchRL modular agent."""
from __future__ import annotations

__version__ = "0.1.0"

from dnact_rl.runtime import configure_process_env as _configure_process_env

_configure_process_env()
