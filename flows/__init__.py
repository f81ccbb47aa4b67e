"""Prefect flows: one per pipeline stage, and the full pipeline."""
from __future__ import annotations

import dnact_rl  # noqa: F401  (process environment, set before Prefect reads its settings)
