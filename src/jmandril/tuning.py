"""Hyper-parameter tuning by successive halving (protocol v2, docs/protocol.md rule 3).

Every candidate of a run is trained for a short first rung; where the best of them sits
at an edge of a rate axis, the candidate at the next half-decade point beyond is added
(`next_rate`; at most `EDGE_LIMIT` times per side and axis); the best third go on to the
full budget (rung 2, the config's own `meta_steps` and `patience`), and the best of those
is the pick. The pick's rung-2 run is the first seed's run.

Each finished candidate's record (its config, best validation score and step, time) is
written, atomically, to KEEP/NAME/rN-CANDIDATE.json as soon as it is trained, and reused
by a later call here or on another machine, so that tuning completes in parts. A kept
record made with another config is refused, not reused.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from collections.abc import Callable
from pathlib import Path

from jmandril import config as config_lib
from jmandril.config import Config
from jmandril.io import write_json

EDGE_FACTOR = 3.0  # the next half-decade point beyond a grid's edge
EDGE_LIMIT = 2  # at most this many extensions per side and axis
KEEP_FRACTION = 1 / 3  # the share of rung 1 that goes on to rung 2 (rounded up)
RATE_AXES = ("inner_lr", "outer_lr")  # the axes whose edges extend
RULE = ("successive halving: every candidate trained for the rung-1 steps, edges of the "
        "rate axes extended to the next half-decade point (at most 2 per side and axis) "
        "while rung 1's best lies on one, the best third (rounded up) trained to the full "
        "budget; the lowest best validation score wins; ties go to the candidate listed "
        "first")


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One point of a grid: {config key: value} over the grid's axes, in axis order."""

    values: tuple[tuple[str, float], ...]

    @property
    def name(self) -> str:
        return "-".join(f"{k}{v:g}" for k, v in self.values)

    def as_dict(self) -> dict:
        return dict(self.values)

    def moved(self, axis: str, value: float) -> Candidate:
        return Candidate(tuple((k, value if k == axis else v) for k, v in self.values))


def next_rate(rate: float, side: str) -> float:
    """The next point beyond `rate` ("low": below, "high": above) on the half-decade
    grid ... 1e-4, 3e-4, 1e-3, 3e-3 ...; a rate off that grid moves by EDGE_FACTOR."""
    exp = math.floor(math.log10(rate) + 1e-9)
    mantissa = round(rate / 10.0 ** exp, 6)
    if mantissa not in (1.0, 3.0):
        nxt = rate / EDGE_FACTOR if side == "low" else rate * EDGE_FACTOR
    elif side == "low":
        nxt = 3.0 * 10.0 ** (exp - 1) if mantissa == 1.0 else 10.0 ** exp
    else:
        nxt = 3.0 * 10.0 ** exp if mantissa == 1.0 else 10.0 ** (exp + 1)
    return float(f"{nxt:.6g}")


def grid_candidates(grid: dict[str, tuple]) -> list[Candidate]:
    """The grid's candidates, {axis: values}, nested in the order given."""
    axes = [k for k, v in grid.items() if v]
    return [Candidate(tuple(zip(axes, point, strict=True)))
            for point in itertools.product(*(grid[k] for k in axes))]


def _best(scores: dict[Candidate, float], order: list[Candidate]) -> Candidate:
    return min(scores, key=lambda c: (_finite(scores[c]), order.index(c)))


def _finite(x: float) -> float:
    return x if math.isfinite(x) else math.inf  # NaN (nothing validated) ranks last


def extend_edges(scores: dict[Candidate, float], order: list[Candidate],
                 widened: dict[tuple[str, str], int]) -> Candidate | None:
    """The next candidate to try beyond a rate axis's edge, or None: where the best
    candidate's value on a rate axis is the smallest (largest) tried on that axis and
    that side has been widened fewer than EDGE_LIMIT times, the candidate at the next
    rate below (above) it (`next_rate`). `widened` {(axis, side): times} is updated."""
    best = _best(scores, order)
    for axis, value in best.values:
        if axis not in RATE_AXES:
            continue
        tried = {dict(c.values)[axis] for c in order}
        if len(tried) < 2:
            continue  # a single value is a fixed setting, not a grid
        for side, edge in (("low", min(tried)), ("high", max(tried))):
            if value == edge and widened.get((axis, side), 0) < EDGE_LIMIT:
                widened[axis, side] = widened.get((axis, side), 0) + 1
                return best.moved(axis, next_rate(value, side))
    return None


def _record(keep: Path, run_name: str, rung: int, cand: Candidate, cfg: Config,
            train_fn: Callable[..., dict], run_dir: Path, val_key: str,
            code_version: str, start_from: Path | None = None) -> dict:
    """A candidate's record at a rung: kept, or trained now and kept."""
    from jmandril.train import training_differences

    path = keep / run_name / f"r{rung}-{cand.name}.json"
    want = json.loads(json.dumps(cfg.to_json()))
    if path.is_file():
        try:
            kept = json.loads(path.read_text())
            differ = training_differences(kept["config"], want)
        except (OSError, ValueError, KeyError, TypeError):
            raise ValueError(f"{path} is not a tuning record; remove it to train that "
                             "candidate again.") from None
        if differ:
            raise ValueError(f"{path} was made with another config ({'; '.join(differ)}); "
                             "remove it (or the directory) to tune again.")
        return kept
    summary = train_fn(cfg, str(run_dir)) if start_from is None else train_fn(
        cfg, str(run_dir), start_from=str(start_from))
    record = {"candidate": cand.as_dict(), "rung": rung, "config": want,
              "val_key": val_key, "best_val": float(summary[f"best_{val_key}"]),
              "best_step": summary.get("best_step"),
              "steps": summary.get("finished_step"), "seconds": summary.get("seconds"),
              "diverged_at": summary.get("diverged_at"),
              "run": str(run_dir), "code_version": code_version}
    write_json(path, record)
    return record


def successive_halving(
    base: Config, run_name: str, grid: dict[str, tuple], *, keep: str, out: str,
    train_fn: Callable[[Config, str], dict], val_key: str, code_version: str = "",
    progress: bool = True,
) -> dict:
    """Tunes one run's `grid` ({config key: values}) at `base.seed` (rule 3).

    Args:
      base: the run's config at the full budget (its meta_steps and patience are rung 2's;
        rung 1 trains `base.tune_rung_steps` steps with no early stop).
      keep: where the candidates' records are kept (KEEP/RUN_NAME/rN-CANDIDATE.json).
      out: where the candidates are trained (OUT/RUN_NAME/rN-CANDIDATE).
      train_fn: (cfg, run_dir[, start_from=]) -> the training summary (`train.train`'s);
        rung 2 passes `start_from`, the candidate's rung-1 run, which it may continue.
      code_version: recorded with each record (the code that trained it).

    Returns:
      {"picked": {key: value}, "run": the pick's rung-2 run directory, "at_limit": whether
      the pick sits on a rate axis's edge after EDGE_LIMIT extensions, "rungs": {rung:
      {candidate: best validation score}}, "rule": RULE}.
    """
    keep_dir, out_dir = Path(keep), Path(out) / run_name
    order = grid_candidates(grid)
    if not order:
        raise ValueError(f"{run_name}: an empty tuning grid {grid}.")
    rung1 = base.replace(meta_steps=min(base.tune_rung_steps, base.meta_steps), patience=0)
    records: dict[Candidate, dict] = {}

    def rung(n: int, cand: Candidate, cfg: Config) -> dict:
        cfg = config_lib.from_dict({**cfg.to_json(), **cand.as_dict()},
                                   source=f"{run_name} {cand.name}")
        if progress:
            print(f"tuning {run_name}: rung {n}, {cand.name}", flush=True)
        # Rung 2 may continue rung 1's run of the candidate (the same first steps).
        return _record(keep_dir, run_name, n, cand, cfg, train_fn,
                       out_dir / f"r{n}-{cand.name}", val_key, code_version,
                       out_dir / f"r1-{cand.name}" if n == 2 else None)

    scores1 = {}
    for cand in order:
        records[cand] = rung(1, cand, rung1)
        scores1[cand] = records[cand]["best_val"]
    widened: dict[tuple[str, str], int] = {}
    while (nxt := extend_edges(scores1, order, widened)) is not None:
        if nxt not in scores1:
            order.append(nxt)
            scores1[nxt] = rung(1, nxt, rung1)["best_val"]
    ranked = sorted(scores1, key=lambda c: (_finite(scores1[c]), order.index(c)))
    finalists = ranked[:max(1, math.ceil(len(order) * KEEP_FRACTION))]
    scores2, runs = {}, {}
    for cand in finalists:
        rec = rung(2, cand, base)
        scores2[cand], runs[cand] = rec["best_val"], rec["run"]
    pick = _best(scores2, order)
    at_limit = False
    for axis, value in pick.values:
        tried = {dict(c.values)[axis] for c in order}
        if axis in RATE_AXES and len(tried) > 1:
            for side, edge in (("low", min(tried)), ("high", max(tried))):
                at_limit |= value == edge and widened.get((axis, side), 0) >= EDGE_LIMIT
    return {"picked": pick.as_dict(), "run": runs[pick], "at_limit": bool(at_limit),
            "rungs": {"1": {c.name: scores1[c] for c in order},
                      "2": {c.name: scores2[c] for c in finalists}},
            "rung_steps": rung1.meta_steps, "seed": base.seed, "val_key": val_key,
            "rule": RULE}
