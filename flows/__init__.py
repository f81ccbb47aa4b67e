"""Prefect flows: one per pipeline stage, and the full pipeline."""
from __future__ import annotations
