"""Pure-tensor network modules (shapes in docstrings)."""
from __future__ import annotations
