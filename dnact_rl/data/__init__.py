"""Data: keyframes, point sampling, voxelisation, demo collection, ManiSkill imports, replay buffers."""
from __future__ import annotations
