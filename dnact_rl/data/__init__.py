"""Data: keyframes, rotation bins, actions, point sampling, voxelisation, demo collection, replay buffers."""
from __future__ import annotations
