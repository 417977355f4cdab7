"""Confidence intervals for scores over tasks, and over seeds and tasks."""

from __future__ import annotations

import numpy as np


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% confidence interval (normal, 1.96 s.e.)."""
    x = np.asarray(x, np.float64)
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return float(x.mean()), float(half)


BOOT_REPS = 10_000  # bootstrap resamples; its generator is seeded, so CIs are reproducible


def interval(x, *, reps: int = BOOT_REPS) -> tuple[float, float, float]:
    """Mean and 95% CI (low, high) of scores x [N] (over tasks: normal, 1.96 s.e.) or
    x [S, N] (seeds x tasks: a two-level bootstrap, resampling seeds and tasks, so the
    interval carries both sources of spread). NaN anywhere gives NaN."""
    x = np.asarray(x, np.float64)
    if x.ndim == 1 or x.shape[0] == 1:
        mean, half = mean_ci(x.reshape(-1))
        return mean, mean - half, mean + half
    if x.ndim != 2 or not x.size:
        raise ValueError(f"interval takes scores [N] or [seeds, N], got shape {x.shape}.")
    if not np.isfinite(x).all():
        return float("nan"), float("nan"), float("nan")
    s, n = x.shape
    rng = np.random.default_rng(0)
    seeds = rng.integers(0, s, (reps, s))
    tasks = rng.integers(0, n, (reps, n))
    rows = x[:, tasks].mean(-1).T  # [reps, S]: each seed's mean over the drawn tasks
    stats = np.take_along_axis(rows, seeds, axis=1).mean(1)
    low, high = np.percentile(stats, [2.5, 97.5])
    return float(x.mean()), float(low), float(high)


def bootstrap_interval(x, *, reps: int = BOOT_REPS) -> tuple[float, float]:
    """The 95% percentile-bootstrap interval (low, high) of the mean of scores x [N]
    (tasks resampled; the generator seeded at 0): for bounded scores such as success
    rates, where the normal interval can leave [0, 1]."""
    x = np.asarray(x, np.float64)
    if x.ndim != 1 or not x.size:
        raise ValueError(f"bootstrap_interval takes scores [N], got shape {x.shape}.")
    means = np.random.default_rng(0).choice(x, (reps, len(x))).mean(1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


__all__ = ["BOOT_REPS", "mean_ci", "interval", "bootstrap_interval"]
