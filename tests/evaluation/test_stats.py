"""Success statistics: Wilson and Student-t intervals, mean ± std over seeds."""
from __future__ import annotations

import math

import pytest

from dnact_rl.evaluation.stats import success_stats, t_interval, wilson_interval


def test_wilson_interval_matches_reference_values():
    lo, hi = wilson_interval(0, 25)
    assert lo == 0.0 and hi == pytest.approx(0.1332, abs=1e-4)
    lo, hi = wilson_interval(10, 20)
    assert (lo, hi) == (pytest.approx(0.2993, abs=1e-4), pytest.approx(0.7007, abs=1e-4))
    lo, hi = wilson_interval(25, 25)
    assert lo == pytest.approx(0.8668, abs=1e-4) and hi == 1.0
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)


def test_std_over_seeds_reproduces_a_paper_cell():
    # paper, turn tap, DNAct: 73.3 ± 4.6 over 3 seeds of 25 episodes = 19, 19, 17 successes
    st = success_stats({0: (19, 25), 1: (19, 25), 2: (17, 25)})
    assert round(100 * st.mean, 1) == 73.3 and round(100 * st.std, 1) == 4.6
    assert st.successes == 55 and st.episodes == 75 and st.n_seeds == 3
    lo, hi = t_interval([0.76, 0.76, 0.68])
    half = 4.302653 * st.std / math.sqrt(3)  # t_{0.975, 2}
    assert (st.t_low, st.t_high) == (pytest.approx(lo), pytest.approx(hi)) == (pytest.approx(st.mean - half, abs=1e-6),
                                                                              pytest.approx(st.mean + half, abs=1e-6))
    assert st.wilson_low < st.mean < st.wilson_high


def test_single_seed_has_no_t_interval_but_a_wilson_interval():
    st = success_stats({0: (3, 5)})
    assert math.isnan(st.std) and math.isnan(st.t_low)
    assert 0 < st.wilson_low < 0.6 < st.wilson_high < 1
