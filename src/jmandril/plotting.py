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
    """matplotlib.pyplot on the Agg backend (no screen needed); matplotlib comes with
    `pip install 'jmandril[plots]'`."""
    from jmandril.io import require

    require("matplotlib", "plots").use("Agg")
    import matplotlib.pyplot as plt

    return plt


def colour(method: str) -> str:
    """The method's colour; a name "method:RUN" takes its method's."""
    return METHOD_COLOURS.get(method.split(":")[0], "#17becf")


def measured_footer(seeds, measured: list[dict]) -> str:
    """One line for a figure's foot: its seeds, and the dates and machines they were
    measured on (`measured` dicts with "date", "machine", "cpu", one per seed or one)."""
    def unique(key):
        return list(dict.fromkeys(m[key] for m in measured if m.get(key)))

    where = "; ".join(unique("machine")) or "(machine not recorded)"
    if unique("cpu"):
        where += f", CPU {'; '.join(unique('cpu'))}"
    seeds = [str(s) for s in seeds if s is not None]  # None: not recorded
    which = (f"training seed{'s' if len(seeds) > 1 else ''} {', '.join(seeds)}; " if seeds
             else "")
    return (f"jmandril; {which}measured {', '.join(unique('date')) or '(date not recorded)'}"
            f" on {where}")


def save_png(fig, out: str | os.PathLike, dpi: int = 110, footer: str | None = None) -> None:
    """Writes the figure to `out` atomically and closes it; `footer` (e.g.
    `measured_footer`) is printed in small type under the panels."""
    if footer:
        # Below the axes in figure coordinates; bbox_inches="tight" keeps it in the file.
        fig.text(0.0, 0.0, footer, fontsize=7, color="0.35", ha="left", va="top")
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")
    pyplot().close(fig)
