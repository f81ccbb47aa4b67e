"""Language-conditioned ManiSkill3 task suite, cameras, planner-executed keyframes, TorchRL env."""
from __future__ import annotations

import dnact_rl  # noqa: F401  (process environment: OMP, telemetry, Vulkan ICD)
