"""TorchRL LossModules."""
from __future__ import annotations
