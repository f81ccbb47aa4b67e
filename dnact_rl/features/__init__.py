"""2D foundation-model feature extractors and language encoders behind one interface."""
from __future__ import annotations
