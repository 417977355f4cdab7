"""Picking on validation: the step size and step count an adaptation is scored at,
chosen on the validation split's curves (never on the test splits), and the 95%
confidence intervals every table reports.

The curves come from the families' adaptation (`envs.spriteworld.methods.adapt_and_score`,
`envs.houses.methods.adapt_irl`); `report` and `evaluate_houses` tabulate them.
"""

from __future__ import annotations

import numpy as np


def pick_step(evd: np.ndarray) -> int:
    """Returns the step count with the lowest mean EVD over tasks, evd [N, steps + 1].

    Step counts at which any task's adaptation diverged (NaN) are never picked.
    """
    means = np.asarray(evd, np.float64).mean(0)
    if not np.isfinite(means).any():
        raise ValueError("the adaptation diverged (non-finite rewards) at every step count; "
                         "lower the adaptation step size.")
    return int(np.nanargmin(means))


def pick_rate_and_step(evds: dict[float, np.ndarray]) -> tuple[float, int]:
    """Returns the (step size, step count) with the lowest mean EVD over tasks, from
    {step size: evd [N, steps + 1]}; ties go to the first step size given (all share
    step 0, the unadapted net). Step sizes that diverged at every count are skipped.
    """
    best = None
    for lr, evd in evds.items():
        means = np.asarray(evd, np.float64).mean(0)
        if not np.isfinite(means).any():
            continue
        step = int(np.nanargmin(means))
        if best is None or means[step] < best[0]:
            best = (means[step], lr, step)
    if best is None:
        raise ValueError(f"the adaptation diverged (non-finite rewards) at every step count "
                         f"and every step size {list(evds)}; lower the step sizes.")
    return best[1], best[2]


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% confidence interval (normal, 1.96 s.e.)."""
    x = np.asarray(x, np.float64)
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return float(x.mean()), float(half)
