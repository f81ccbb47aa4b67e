"""Success statistics: per-seed rates, mean ± std over seeds, Student-t and Wilson intervals.

Success rate per seed = successes / episodes; ``mean`` and ``std`` (sample std, ddof=1, as the
paper's ``mean ± std``) over seeds; a 95% Student-t interval over the per-seed rates
(``mean ± t_{0.975,n-1}·std/√n``, clipped to [0, 1]; undefined for one seed) — the run-to-run
uncertainty — and a 95% Wilson score interval over all pooled episodes — the binomial
uncertainty of the episodes actually played, defined for any count.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class SuccessStats:
    """Success rate of one task (or variation, or the average) over seeds and episodes.

    Rates are fractions in [0, 1]. ``per_seed`` maps the evaluation seed to its rate.
    ``t_low/t_high``: Student-t interval over seeds (NaN with one seed);
    ``wilson_low/wilson_high``: Wilson score interval over all ``episodes``.
    """

    mean: float
    std: float
    n_seeds: int
    successes: int
    episodes: int
    t_low: float
    t_high: float
    wilson_low: float
    wilson_high: float
    per_seed: dict[int, float] = field(default_factory=dict)
    confidence: float = 0.95

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["per_seed"] = {str(k): v for k, v in self.per_seed.items()}
        return d


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion ``successes / n``."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, n={n}], got {successes}")
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends (rounding gives 1e-17)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def t_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """Student-t interval of the mean of ``values`` (clipped to [0, 1]); NaN for fewer than 2."""
    n = len(values)
    if n < 2:
        return (math.nan, math.nan)
    from scipy.stats import t

    arr = np.asarray(values, dtype=np.float64)
    half = float(t.ppf(0.5 + confidence / 2, n - 1)) * float(arr.std(ddof=1)) / math.sqrt(n)
    m = float(arr.mean())
    return (max(0.0, m - half), min(1.0, m + half))


def success_stats(per_seed: Mapping[int, tuple[int, int]], confidence: float = 0.95) -> SuccessStats:
    """Statistics from ``{seed: (successes, episodes)}``."""
    if not per_seed:
        raise ValueError("success_stats needs at least one seed")
    rates: dict[int, float] = {}
    for s, (k, n) in sorted(per_seed.items()):
        if n <= 0:
            raise ValueError(f"seed {s} has {n} episodes; expected at least one")
        rates[s] = k / n
    k_all = sum(k for k, _ in per_seed.values())
    n_all = sum(n for _, n in per_seed.values())
    return stats_from_rates(rates, k_all, n_all, confidence)


def stats_from_rates(rates: dict[int, float], k_all: int, n_all: int, confidence: float) -> SuccessStats:
    """Statistics from per-seed rates and the pooled counts (``EvalResult.overall`` passes per-seed means over tasks)."""
    vals = list(rates.values())
    arr = np.asarray(vals, dtype=np.float64)
    std = float(arr.std(ddof=1)) if len(vals) > 1 else math.nan
    t_lo, t_hi = t_interval(vals, confidence)
    w_lo, w_hi = wilson_interval(k_all, n_all, confidence)
    return SuccessStats(mean=float(arr.mean()), std=std, n_seeds=len(vals), successes=k_all, episodes=n_all,
                        t_low=t_lo, t_high=t_hi, wilson_low=w_lo, wilson_high=w_hi, per_seed=rates, confidence=confidence)
