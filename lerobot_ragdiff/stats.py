"""95 % confidence intervals for evaluation figures, the convention the project reports them in.

- A rate of successes (episodes that succeeded, of those run) gets the Wilson score interval, as
  `lerobot-eval` reports its success rate (LeRobot's `wilson_interval`).
- A mean of per-episode values (PushT's goal coverage, per-episode violation rates) and a paired
  difference (the same env seeds or users under two sampler modes) get Student's t interval.

The intervals cover the sampling of the evaluated episodes only, not the variation between trainings.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np
from lerobot.utils.eval_stats import wilson_interval
from scipy import stats as scipy_stats

CONFIDENCE = 0.95

__all__ = ["CONFIDENCE", "mean_summary", "paired_t_interval", "rate_summary", "t_interval", "wilson_interval"]


def t_interval(values: Iterable[float], confidence: float = CONFIDENCE) -> tuple[float, float, int]:
    """(mean, half-width of its `confidence` t interval, n) of `values`: the interval is mean ± half-width,
    with n - 1 degrees of freedom. The half-width is nan below two values, the mean nan for none."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"`confidence` must be in (0, 1), got {confidence}")
    v = np.asarray(list(values), dtype=float)
    if v.size == 0:
        return math.nan, math.nan, 0
    if v.size < 2:
        return float(v[0]), math.nan, 1
    sem = float(v.std(ddof=1) / math.sqrt(v.size))
    return float(v.mean()), float(scipy_stats.t.ppf(0.5 + confidence / 2, v.size - 1) * sem), int(v.size)


def paired_t_interval(ours: Mapping, reference: Mapping,
                      confidence: float = CONFIDENCE) -> tuple[float, float, int] | None:
    """The mean of ours[k] - reference[k] over the keys both have (the same env seed, the same user), the
    half-width of its `confidence` t interval and the number of pairs; None below two pairs."""
    diff = [ours[k] - reference[k] for k in sorted(ours.keys() & reference.keys())]
    if len(diff) < 2:
        return None
    return t_interval(diff, confidence)


def rate_summary(flags: Iterable[bool | float]) -> dict:
    """A rate of successes: {"mean", "std", "n", "ci95": [low, high], "interval": "wilson"}, the Wilson
    score interval of the flags' successes (nan without flags)."""
    v = np.asarray([float(bool(f)) for f in flags], dtype=float)
    low, high = wilson_interval(int(v.sum()), int(v.size))
    return {"mean": float(v.mean()) if v.size else math.nan, "std": float(v.std()) if v.size else math.nan,
            "n": int(v.size), "ci95": [low, high], "interval": "wilson"}


def mean_summary(values: Iterable[float]) -> dict:
    """A mean of per-episode values: {"mean", "std", "n", "ci95": [low, high], "interval": "t"}, the t
    interval of the mean (nan bounds below two values)."""
    v = np.asarray(list(values), dtype=float)
    mean, half, n = t_interval(v)
    return {"mean": mean, "std": float(v.std()) if v.size else math.nan, "n": n,
            "ci95": [mean - half, mean + half], "interval": "t"}
