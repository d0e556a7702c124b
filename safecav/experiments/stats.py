"""Confidence intervals for the tables: Wilson for rates, Student t for means."""

from __future__ import annotations

import math

import torch

_Z95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, z: float = _Z95) -> tuple[float, float]:
    """95% Wilson score interval of a binomial rate (0, 1 for no trials)."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _t_quantile_975(dof: int) -> float:
    """Two-sided 95% Student t quantile; exact table for small dof, normal beyond."""
    table = {
        1: 12.706,
        2: 4.303,
        3: 3.182,
        4: 2.776,
        5: 2.571,
        6: 2.447,
        7: 2.365,
        8: 2.306,
        9: 2.262,
        10: 2.228,
        15: 2.131,
        20: 2.086,
        30: 2.042,
        60: 2.000,
        120: 1.980,
    }
    if dof in table:
        return table[dof]
    larger = [k for k in table if k > dof]
    return table[min(larger)] if larger else _Z95


def mean_interval(values: torch.Tensor) -> tuple[float, float, float]:
    """Mean and its 95% confidence interval (Student t), of a 1-D tensor."""
    v = values.double().flatten()
    n = v.numel()
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = float(v.mean())
    if n == 1:
        return mean, mean, mean
    half = _t_quantile_975(n - 1) * float(v.std(unbiased=True)) / math.sqrt(n)
    return mean, mean - half, mean + half


def gap_share(value: float, base: float, ceiling: float) -> float:
    """(value - base) / (ceiling - base): a policy's share of the gap from a baseline's mean
    return (IDM-MOBIL's) to the planning ceiling's, 1 at the ceiling and 0 at the baseline;
    NaN where the ceiling leaves no gap."""
    return (value - base) / (ceiling - base) if ceiling != base else math.nan


def rate_text(rate: float, interval: tuple[float, float] | list[float]) -> str:
    """A rate with its interval as the tables print it, "0.990 (0.946-0.998)"."""
    lo, hi = interval
    return f"{rate:.3f} ({lo:.3f}-{hi:.3f})"


def mean_text(mean: float, interval: tuple[float, float] | list[float]) -> str:
    """A mean return with its interval as the tables print it, "1125 (1052-1198)"."""
    lo, hi = interval
    return f"{mean:.0f} ({lo:.0f}-{hi:.0f})"
