"""Matplotlib helpers every picture shares: a headless backend, atomic PNG writes, and
one colour per method whatever else a plot shows."""

from __future__ import annotations

import os

from jmandril.io import atomic_path

# A method keeps its colour in every plot (tab10 order), whichever methods it shows.
METHOD_COLOURS = {
    "mandril": "#1f77b4", "pretrain": "#ff7f0e", "scratch": "#2ca02c", "democond": "#d62728",
    "lstm": "#9467bd", "bc": "#8c564b", "dagger": "#e377c2", "expert": "#7f7f7f",
    "zero_reward": "#bcbd22",
}


def pyplot():
    """matplotlib.pyplot on the Agg backend (no screen needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def colour(method: str) -> str:
    """The method's colour; a name "method:RUN" takes its method's."""
    return METHOD_COLOURS.get(method.split(":")[0], "#17becf")


def save_png(fig, out: str | os.PathLike, dpi: int = 110) -> None:
    """Writes the figure to `out` atomically and closes it."""
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")
    pyplot().close(fig)
