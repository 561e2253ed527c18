"""The 95 % intervals the benchmark reports, against known values."""

import math

import numpy as np
import pytest
from scipy import stats as scipy_stats

from lerobot_ragdiff.stats import mean_summary, paired_t_interval, rate_summary, t_interval, wilson_interval


def test_wilson_interval_of_8_successes_in_10():
    # By hand: z = 1.959964, p = 0.8; centre (p + z^2/20) / (1 + z^2/10), half-width
    # z sqrt(p(1-p)/10 + z^2/400) / (1 + z^2/10).
    z = 1.959963984540054
    centre = (0.8 + z**2 / 20) / (1 + z**2 / 10)
    half = z * math.sqrt(0.8 * 0.2 / 10 + z**2 / 400) / (1 + z**2 / 10)
    low, high = wilson_interval(8, 10)
    assert (low, high) == pytest.approx((centre - half, centre + half))
    assert (round(low, 4), round(high, 4)) == (0.4902, 0.9433)
    s = rate_summary([True] * 8 + [False] * 2)
    assert s["mean"] == 0.8 and s["n"] == 10 and s["ci95"] == pytest.approx([low, high]) and s["interval"] == "wilson"
    assert rate_summary([1, 1, 1])["ci95"][1] == 1.0  # inside [0, 1] even at a rate of 1
    assert math.isnan(rate_summary([])["mean"]) and all(math.isnan(b) for b in rate_summary([])["ci95"])


def test_t_interval_of_a_small_sample():
    values = [0.2, 0.5, 0.4, 0.9]
    mean, half, n = t_interval(values)
    # By hand: mean 0.5, sample std sqrt(0.26 / 3), t_{0.975, 3} = 3.182446
    assert n == 4 and mean == pytest.approx(0.5)
    assert half == pytest.approx(3.182446305 * math.sqrt(0.26 / 3) / 2)
    low, high = scipy_stats.t.interval(0.95, 3, loc=np.mean(values), scale=scipy_stats.sem(values))
    assert (mean - half, mean + half) == pytest.approx((low, high))
    assert mean_summary(values)["ci95"] == pytest.approx([low, high]) and mean_summary(values)["interval"] == "t"
    assert t_interval([0.3])[:2] == (0.3, pytest.approx(math.nan, nan_ok=True))  # one value: no interval
    with pytest.raises(ValueError, match="confidence"):
        t_interval(values, confidence=95)


def test_paired_t_interval_pairs_by_key():
    ours = {1000: 0.1, 1001: 0.2, 1002: 0.1, 1003: 0.0, 1004: 0.9}  # 1004: not run by the reference
    reference = {1003: 0.4, 1002: 0.3, 1001: 0.2, 1000: 0.5}
    diff = [0.1 - 0.5, 0.2 - 0.2, 0.1 - 0.3, 0.0 - 0.4]
    assert paired_t_interval(ours, reference) == pytest.approx(t_interval(diff))
    assert paired_t_interval({1: 0.0}, {1: 1.0}) is None  # one pair: no interval
