"""On-disk stores: demos, feature cache, checkpoints, run paths."""
from __future__ import annotations
