"""Tables, plots and pages from results.json (`evaluate.evaluate_runs`): SpriteWorld's
EVD against demonstrations (the paper's Figs. 4, 5, 7) and Houses' success rates in
Table 5's layout.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jmandril import evaluate, plotting
from jmandril import train as train_lib
from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import methods
from jmandril.io import atomic_path, write_text

TEST_SPLITS = methods.TEST_SPLITS


def read_results(path: str | Path, env: str | None = None) -> dict:
    """Reads a results.json written by `evaluate.evaluate_runs` (a directory holding one,
    or its path), with clear errors; `env` requires that environment's."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; `jmandril evaluate ... --out DIR` "
                                "writes DIR/results.json.")
    try:
        results = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not valid JSON ({err}); re-run `jmandril evaluate`.") \
            from None
    missing = [k for k in ("methods", "references", "demos") if k not in results] \
        if isinstance(results, dict) else ["methods", "references", "demos"]
    found = results.get("env", "spriteworld") if not missing else None
    if found is not None and found not in ("spriteworld", "houses"):
        raise ValueError(f"{path}: 'env' must be \"spriteworld\" or \"houses\", got {found!r}.")
    if not missing and not isinstance(results["references"], dict):
        raise ValueError(f"{path}: 'references' must be an object, got "
                         f"{type(results['references']).__name__}.")
    splits = HOUSES_SPLITS if found == "houses" else TEST_SPLITS
    if not missing:
        missing = [f"references for {s}" for s in splits if s not in results["references"]]
    if missing:
        raise ValueError(f"{path} is not a jmandril results file (no {', '.join(missing)}).")
    if env is not None and found != env:
        raise ValueError(f"{path} holds {found} results; this needs {env} results.")
    bad = _results_type_errors(results, splits)
    if bad:
        raise ValueError(f"{path} is not a jmandril results file: {bad}.")
    # Files are written with sorted keys; tables list the methods in a fixed order.
    rank = {name: i for i, name in enumerate(ORDER)}
    results["methods"] = dict(sorted(results["methods"].items(),
                                     key=lambda kv: rank.get(kv[0].split(":")[0], len(rank))))
    return results


def _is_num(v) -> bool:
    return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))


def _nums(v) -> bool:
    """A number, or a (nested) list of numbers; None stands for a missing figure."""
    return _is_num(v) or (isinstance(v, list) and all(_nums(x) for x in v))


def _pair(v) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_is_num(x) for x in v)


def _cell_errors(cell, where: str, metrics: tuple[str, ...]) -> str | None:
    if not isinstance(cell, dict):
        return f"{where} must be an object"
    missing = [m for m in metrics if m not in cell]
    if missing:
        return f"{where}.{missing[0]} is missing"
    for k, v in cell.items():
        if k.startswith(("tasks_", "curve_", "per_seed_", "ci_", "tail_", "diverged")):
            ok, want = _nums(v), "numbers"
        else:
            ok, want = _pair(v), "[mean, ci]"
        if not ok:
            return f"{where}.{k} must be {want}, got {v!r}"[:300]
    return None


def _picks_errors(per: dict, name: str, demos: list, pooled: bool) -> str | None:
    """The picks' fields: chosen_*, demo count -> a number (pooled over seeds: a list
    of them, one per seed), and meta_val, demo count -> an object (pooled: a list)."""
    one = (lambda v: isinstance(v, list) and all(map(_is_num, v))) if pooled else _is_num
    for key in ("chosen_lr", "chosen_lr_soft", "chosen_steps", "chosen_steps_soft"):
        if key not in per:
            continue
        picks = per[key]
        if not isinstance(picks, dict) or any(str(n) not in picks for n in demos):
            return f"methods.{name}.{key} must map every demo count to a pick"
        if not all(one(v) for v in picks.values()):
            return (f"methods.{name}.{key} must hold " + ("a list of numbers per demo count"
                                                          if pooled else "numbers"))
    for suffix in ("", "_soft"):
        if ("chosen_lr" + suffix in per) != ("chosen_steps" + suffix in per):
            return f"methods.{name} must hold chosen_lr{suffix} and chosen_steps{suffix} together"
    for key, tp in (("config", dict), ("method", str), ("rates_tried", list),
                    ("meta_val", list if pooled else dict)):
        if key in per and not isinstance(per[key], tp):
            return f"methods.{name}.{key} has the wrong type ({type(per[key]).__name__})"
    vals = per.get("meta_val", [] if pooled else {})
    for by_count in (vals if pooled else [vals]):
        if not isinstance(by_count, dict) or not all(
                isinstance(v, dict) and all(isinstance(r, dict) for r in v.values())
                for v in by_count.values()):
            return f"methods.{name}.meta_val must map demo counts to step sizes to objects"
    return None


# What every SpriteWorld reference row needs, per split.
_REFERENCES = tuple(f"{ref}_{env}{kind}" for ref in ("zero", "goal_unknown_oracle", "true")
                    for env in ("train", "test") for kind in ("", "_soft"))


def _results_type_errors(results: dict, splits) -> str | None:
    """The first field of a results file that is missing or of the wrong type, in words
    (a schema of what the tables read)."""
    houses = results.get("env") == "houses"
    demos = results["demos"]
    if not isinstance(demos, list) or not demos or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in demos):
        return f"'demos' must be a non-empty list of counts >= 1, got {demos!r}"
    if not isinstance(results["methods"], dict):
        return f"'methods' must be an object, got {type(results['methods']).__name__}"
    metrics = ("success",) if houses else methods.METRICS
    for name, per in results["methods"].items():
        if not isinstance(per, dict) or not isinstance(per.get("splits"), dict):
            return f"methods.{name} must be an object with a 'splits' object"
        for split in splits:
            cells = per["splits"].get(split)
            if not isinstance(cells, dict):
                return f"methods.{name}.splits.{split} must map demo counts to objects"
            for n in ([] if houses else demos):
                if str(n) not in cells:
                    return f"methods.{name}.splits.{split}.{n} is missing"
            for n, cell in cells.items():
                bad = _cell_errors(cell, f"methods.{name}.splits.{split}.{n}", metrics)
                if bad:
                    return bad
        bad = _picks_errors(per, name, [] if houses else demos, "seeds" in results)
        if bad:
            return bad
    for split in splits:
        refs = results["references"].get(split)
        if not isinstance(refs, dict):
            return f"references.{split} must be an object"
        for k in ([] if houses else _REFERENCES):
            if k not in refs:
                return f"references.{split}.{k} is missing"
        for k, v in refs.items():
            if not (_pair(v) or (houses and _nums(v))):
                return f"references.{split}.{k} must be [mean, ci], got {v!r}"[:300]
    return None


def load_results(path: str | Path) -> dict:
    """Reads a SpriteWorld results.json (see `read_results`)."""
    return read_results(path, "spriteworld")


def _metric_parts(metric: str) -> tuple[str, str]:
    """"evd_test_soft" -> ("test", "soft"), with a clear error for anything else."""
    if metric not in methods.METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of "
                         f"{', '.join(methods.METRICS)}.")
    _, env, kind = metric.split("_")
    return env, kind


def _ref_key(ref: str, env: str, kind: str) -> str:
    return f"{ref}_{env}" + ("_soft" if kind == "soft" else "")


# A table cell: (mean, the 95% CI (low, high) or None, NaN tasks, tasks), and for a
# paired difference whether its CI excludes 0.
Cell = tuple[float, tuple[float, float] | None, int, int]
# A row: (name, cells per split, one per demo count, is a method (not a reference)).
Row = tuple[str, list[list[Cell]], bool]

# How `table(markdown=True)` names each method (the results key otherwise).
LABELS = {"mandril": "MandRIL", "pretrain": "pre-train + fine-tune", "scratch": "scratch",
          "democond": "demo-conditional", "lstm": "LSTM-conditional",
          "mandril_demos": "MandRIL, D_tr = sampled demos",
          "mandril_expert": "MandRIL, D_tr = expert visitations",
          "democond_paper": "demo-conditional (appendix: map channel)",
          "lstm_paper": "LSTM-conditional (appendix: map channel)"}
# The order tables list methods in (others follow, in their stored order).
ORDER = ("mandril", "mandril_expert", "mandril_demos", "pretrain", "democond", "lstm",
         "democond_paper", "lstm_paper", "scratch")
REF_LABELS = {"zero": "zero reward", "goal_unknown_oracle": "goal-unknown oracle",
              "true": "true reward"}
# What the tables' words mean, printed under them.
LEGEND = (
    "EVD: expected value difference, the true return lost by the learned reward's optimal\n"
    "  policy against the expert's (0 is perfect). refs: the zero reward (a random walk),\n"
    "  the goal-unknown oracle (the true cost with every unit, the goal too, an obstacle:\n"
    "  the best a prior can do without the demos), the true reward.")
PICKS_LEGEND = ("  step size @ step count: the adaptation's SGD (scratch: Adam) step size and\n"
                "  number of steps, picked on meta-val per method and demo count.")


NAME_W = 25  # the text tables' first column: the longest row name fits
CELL_W = 24  # a text cell: "-12.34 [-20.11, -3.10]*"


def _demos(n) -> str:
    return f"{n} demo" + ("" if str(n) == "1" else "s")


def _head(title: str, demos: list[str]) -> list[str]:
    """The title and the two header rows shared by the text tables."""
    header = f"{'method':>{NAME_W}} | " + " | ".join(
        f"{s.replace('test_', ''):^{(CELL_W + 2) * len(demos) - 2}}" for s in TEST_SPLITS)
    sub = f"{'':>{NAME_W}} | " + " | ".join(
        "  ".join(f"{_demos(n):>{CELL_W}}" for n in demos) for _ in TEST_SPLITS)
    return [title, header, sub, "-" * len(sub)]


def _summary(cell: dict, metric: str) -> Cell:
    mean, half = cell[metric]
    tasks = np.asarray(cell.get(f"tasks_{metric}", []), np.float64)  # [N] or [seeds, N]
    return mean, _low_high(cell, metric), int(np.isnan(tasks).sum()), tasks.size


def _low_high(cell: dict, metric: str) -> tuple[float, float]:
    """A cell's 95% CI (low, high): pooled cells keep the bootstrap's own, `ci_<metric>`
    (often asymmetric); a single evaluation's normal interval is mean +- its half-width."""
    if f"ci_{metric}" in cell:
        low, high = cell[f"ci_{metric}"]
        return float(low), float(high)
    mean, half = cell[metric]
    return mean - half, mean + half


def _ref_cell(value) -> Cell:
    """A reference's [mean, half-width] as a cell."""
    mean, half = value
    return mean, (mean - half, mean + half), 0, 0


def _interval_text(mean: float, ci, signed: bool = False) -> str:
    """"4.69 [1.72, 9.94]" (`signed`: "+4.69 [+1.72, +9.94]"); the mean alone where
    there is no CI."""
    f = "+.2f" if signed else ".2f"
    if ci is None:
        return format(mean, f)
    return f"{mean:{f}} [{ci[0]:{f}}, {ci[1]:{f}}]"


def _nan_text(cell: Cell) -> str | None:
    """"NaN (k/N)": how many tasks' adaptations diverged, where any did."""
    mean, _, nans, total = cell[:4]
    return f"NaN ({nans}/{total})" if not np.isfinite(mean) and total else None


def _table_rows(results: dict, metric: str) -> tuple[list[Row], list[str]]:
    """The rows of `table`: every method, then the references that the results hold
    for the metric's environment and policy; and the references they lack."""
    env, kind = _metric_parts(metric)
    demos = [str(n) for n in results["demos"]]
    rows = [(name, [[_summary(per["splits"][split][n], metric) for n in demos]
                    for split in TEST_SPLITS], True)
            for name, per in results["methods"].items()]
    if all(_prior(results, split, env, kind) is not None for split in TEST_SPLITS):
        rows.append(("ref: MandRIL prior", [[(_prior(results, split, env, kind), None, 0, 0)]
                                            * len(demos) for split in TEST_SPLITS], False))
    missing = []
    for ref in ("zero", "goal_unknown_oracle", "true"):
        key = _ref_key(ref, env, kind)
        if key not in results["references"][TEST_SPLITS[0]]:
            missing.append(ref)
            continue
        rows.append((f"ref: {REF_LABELS[ref]}",
                     [[_ref_cell(results["references"][split][key])] * len(demos)
                      for split in TEST_SPLITS], False))
    return rows, missing


def table(results: dict, metric: str = "evd_test_hard", *, markdown: bool = False) -> str:
    """A table, plain text or (`markdown`) GitHub markdown with the lowest method mean
    of each column in bold: mean [95% CI] of `metric` per method, split and demos,
    with the reference lines for the same environment and policy."""
    _, kind = _metric_parts(metric)
    rows, missing = _table_rows(results, metric)
    title = f"{metric} (lower is better; mean [95% CI])"
    if markdown:
        lines = [_markdown(title, results["demos"], rows, bold_lowest=True)]
    else:
        lines = _head(title, [str(n) for n in results["demos"]])
        for name, per_split, _ in rows:
            lines.append(f"{name:>{NAME_W}} | " + " | ".join(
                "  ".join(_text_cell(c) for c in split_cells) for split_cells in per_split))
    if missing:  # results written before soft references existed
        lines.append(f"(no {kind}-policy references ({', '.join(missing)}) in these results; "
                     "re-run `jmandril evaluate` to get them)")
    return "\n".join(lines)


def _text_cell(cell: Cell) -> str:
    nan = _nan_text(cell)
    if nan:
        return f"{nan:>{CELL_W}}"
    # The prior has no CI: it is a mean over the demo counts.
    return f"{_interval_text(*cell[:2]):>7}".ljust(CELL_W)


def _markdown(title: str, demos: list, rows: list[Row], *, bold_lowest: bool = False,
              signed: bool = False) -> str:
    """Rows as a GitHub markdown table, the title as an HTML comment above it; `signed`
    cells (paired differences) get a sign and '*' where the CI excludes 0."""
    header = ["method"] + [f"{label}: {n}" if j == 0 else str(n)
                           for label in ("new positions", "new sprites")
                           for j, n in enumerate(demos)]
    flat = [(name, [c for split_cells in per_split for c in split_cells], is_method)
            for name, per_split, is_method in rows]
    lowest = {}
    if bold_lowest:
        for j in range(len(header) - 1):
            means = [(cells[j][0], name) for name, cells, is_method in flat
                     if is_method and np.isfinite(cells[j][0])]
            lowest[j] = min(means)[1] if means else None

    def text(cell: Cell) -> str:
        nan = _nan_text(cell)
        if nan:
            return nan
        if signed:
            return _interval_text(*cell[:2], signed=True) + (
                "*" if _excludes_zero(cell) else "")
        return _interval_text(*cell[:2])

    lines = [f"<!-- {title} -->", "| " + " | ".join(header) + " |",
             "|" + "---|" * len(header)]
    for name, cells, _ in flat:
        shown = [f"**{text(c)}**" if lowest.get(j) == name else text(c)
                 for j, c in enumerate(cells)]
        lines.append("| " + " | ".join([LABELS.get(name, name)] + shown) + " |")
    return "\n".join(lines)


def _excludes_zero(cell) -> bool:
    """Whether a paired cell's CI excludes 0 (its own flag, else its (low, high))."""
    return bool(cell[4]) if len(cell) > 4 else bool(cell[1][0] > 0 or cell[1][1] < 0)


def per_task(results: dict, method: str, split: str, demos: int | str,
             metric: str = "evd_test_hard") -> np.ndarray:
    """One method's per-task `metric` at its picked step, [N] (or [seeds, N] for pooled
    results, `evaluate.pool_seeds`), with clear errors for a
    method, split or demo count the results lack, or results without per-task EVDs."""
    _metric_parts(metric)
    if method not in results["methods"]:
        raise ValueError(f"no method {method!r} in these results; choose one of "
                         f"{', '.join(results['methods'])}.")
    if split not in TEST_SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(TEST_SPLITS)}.")
    cells = results["methods"][method]["splits"][split]
    if str(demos) not in cells:
        raise ValueError(f"no {demos}-demo results for {method!r}; these have "
                         f"{', '.join(cells)} demos.")
    cell = cells[str(demos)]
    if f"tasks_{metric}" not in cell:
        raise ValueError("these results have no per-task EVDs (written before they were "
                         "stored); re-run `jmandril evaluate` to get them.")
    return np.asarray(cell[f"tasks_{metric}"], np.float64)


def paired_table(results: dict, metric: str = "evd_test_hard", against: str = "mandril", *,
                 markdown: bool = False) -> str:
    """A table (plain text, or `markdown`) of paired differences: each method's `metric`
    minus that of `against`, task by task (every method is scored on the same tasks),
    as mean [95% CI]; '*' marks a CI that excludes 0. A positive difference means
    `against` is better. Where either method diverged on a task it says on how many.

    Paired CIs are tighter than the two methods' own CIs, which both carry the tasks'
    spread in difficulty; CIs of the means that do not overlap are a stronger test.
    """
    demos = [str(n) for n in results["demos"]]
    # Every cell is read (and checked) before anything is formatted.
    ref = {split: [per_task(results, against, split, n, metric) for n in demos]
           for split in TEST_SPLITS}
    rows = []
    for name in results["methods"]:
        if name == against:
            continue
        per_split = []
        for split in TEST_SPLITS:
            cells = []
            for n, r in zip(demos, ref[split], strict=True):
                diff = per_task(results, name, split, n, metric) - r
                mean, low, high = evaluate.interval(diff)
                cells.append((mean, (low, high), int(np.isnan(diff).sum()), diff.size,
                              bool(low > 0 or high < 0)))
            per_split.append(cells)
        rows.append((name, per_split, True))
    pooled = "seeds and tasks" if "seeds" in results else "tasks"
    title = (f"{metric}: method minus {against}, paired over {pooled} (mean [95% CI]; "
             f"* = CI excludes 0; > 0: {against} is better)")
    if markdown:
        return _markdown(title, results["demos"], rows, signed=True)

    def text(cell: Cell) -> str:
        nan = _nan_text(cell)
        if nan:
            return f"{nan:>{CELL_W}}"
        star = "*" if _excludes_zero(cell) else ""
        return f"{_interval_text(*cell[:2], signed=True):>7}{star}".ljust(CELL_W)

    lines = _head(title, demos)
    for name, per_split, _ in rows:
        lines.append(f"{name:>{NAME_W}} | " + " | ".join(
            "  ".join(text(c) for c in split_cells) for split_cells in per_split))
    return "\n".join(lines)


def tails(results: dict, metric: str = "evd_test_hard", *, markdown: bool = False) -> str:
    """The share of tasks (seed-task pairs, for pooled results) on which each method's
    `metric` is worse than the zero reward's on the same task, per split and demos."""
    demos = [str(n) for n in results["demos"]]
    rows = []
    for name, per in results["methods"].items():
        shares = []
        for split in TEST_SPLITS:
            cells = per["splits"][split]
            shares.append([cells[n].get(f"tail_{metric}", _tail(results, cells[n], split,
                                                                 metric)) for n in demos])
        rows.append((name, shares))
    title = (f"{metric}: share of tasks scored worse than the zero reward on the same task "
             "(lower is better)")
    if markdown:
        header = ["method"] + [f"{label}: {n}" if j == 0 else n
                               for label in ("new positions", "new sprites")
                               for j, n in enumerate(demos)]
        lines = [f"<!-- {title} -->", "| " + " | ".join(header) + " |",
                 "|" + "---|" * len(header)]
        for name, shares in rows:
            lines.append("| " + " | ".join([LABELS.get(name, name)] + [
                f"{100 * v:.0f}%" for split in shares for v in split]) + " |")
        return "\n".join(lines)
    lines = _head(title, demos)
    for name, shares in rows:
        lines.append(f"{name:>{NAME_W}} | " + " | ".join(
            "  ".join(f"{100 * v:6.1f}%".ljust(CELL_W) for v in split) for split in shares))
    return "\n".join(lines)


def _tail(results: dict, cell: dict, split: str, metric: str) -> float:
    env, kind = _metric_parts(metric)
    zero = results.get("reference_tasks", {}).get(split, {}).get(_ref_key("zero", env, kind))
    if zero is None or f"tasks_{metric}" not in cell:
        return float("nan")
    tasks = np.asarray(cell[f"tasks_{metric}"], np.float64)
    return float((tasks > np.asarray(zero, np.float64)).mean())


def _cell(results: dict, name: str, split: str, n, metric: str = "evd_test_hard") -> list:
    return results["methods"][name]["splits"][split][str(n)][metric]


def bars(results: dict, mandril: str | None = None) -> list[str]:
    """The SpriteWorld issue's bars and the paper's findings, each read off the results
    (test-environment hard EVD, seed means) and marked met or missed with its figures,
    for the MandRIL run named `mandril` (default: "mandril", else rule 5's headline form)
    against every run that is not a MandRIL form."""
    demos = [str(n) for n in results["demos"]]
    names = list(results["methods"])
    name = mandril or ("mandril" if "mandril" in names else headline_mandril(results))
    if name not in names:
        return ["(no MandRIL run in these results)"]
    forms = mandril_forms(results)
    base = [n for n in HEADLINE_METHODS if n in names and n != "mandril"] if \
        "mandril" in names else [n for n in names if n not in forms]
    cond = [n for n in names if methods.is_conditional(results["methods"][n].get("method", n))]
    # The paper's findings compare MandRIL with the baselines, not with its other form.
    others = [n for n in names if n == name or n not in forms]
    out = []

    def mark(ok: bool) -> str:
        return "met" if ok else "missed"

    first, five, last = demos[0], next((n for n in demos if int(n) >= 5), demos[-1]), demos[-1]
    for split in TEST_SPLITS:
        m = _cell(results, name, split, first)[0]
        parts, ok = [], True
        for b in base:
            diff = per_task(results, b, split, first) - per_task(results, name, split, first)
            mean, low, high = evaluate.interval(diff)
            below = _cell(results, b, split, first)[0] > m and low > 0
            ok &= below
            parts.append(f"{b} {_cell(results, b, split, first)[0]:.2f} (diff {mean:+.2f}, "
                         f"CI {low:+.2f} to {high:+.2f})")
        out.append(f"[{mark(ok)}] {split}, {_demos(first)}: MandRIL {m:.2f} below every "
                   f"baseline with the paired CI above 0: " + "; ".join(parts))
    for split in TEST_SPLITS:
        m = _cell(results, name, split, five)[0]
        oracle = results["references"][split]["goal_unknown_oracle_test"][0]
        out.append(f"[{mark(m < oracle)}] {split}, {_demos(five)}: MandRIL {m:.2f} below the "
                   f"goal-unknown oracle's {oracle:.2f}")
    for split in TEST_SPLITS:
        zero = results["references"][split]["zero_test"][0]
        for c in cond:
            one, many = (_cell(results, c, split, n)[0] for n in (first, last))
            out.append(f"[{mark(many < one and many < zero)}] {split}: {c} uses its demos: "
                       f"{_demos(last)} {many:.2f} below {_demos(first)} {one:.2f} and the "
                       f"zero reward's {zero:.2f}")
    cells = [_cell(results, name, split, n)[0] for name in names for split in TEST_SPLITS
             for n in demos]
    finite = bool(np.isfinite(cells).all())
    diverged = sum(per["splits"][split][n].get("diverged", 0) for per in results["methods"].values()
                   for split in TEST_SPLITS for n in demos)
    out.append(f"[{mark(finite)}] every test-environment cell is finite "
               f"({diverged} seed-task adaptations hit a non-finite step and kept their last "
               "finite reward)")
    if "scratch" in names:
        per = results["methods"]["scratch"]
        cap = per.get("config", {}).get("scratch_steps")
        picked = [s for n in demos for s in np.ravel(per["chosen_steps"][n])]
        out.append(f"[{mark(cap is not None and max(picked) < cap)}] scratch's picked step "
                   f"counts ({min(picked)}-{max(picked)}) are below its cap of {cap}")
    # The paper's findings, as the same figures read them.
    best = {n: min(others, key=lambda k, n=n: np.mean(
        [_cell(results, k, sp, n)[0] for sp in TEST_SPLITS])) for n in demos}
    few = [n for n in demos if int(n) <= 3]
    out.append(f"[{mark(all(best[n] == name for n in few))}] paper: MandRIL is best "
               "at few demos: lowest mean (both splits averaged) at " + ", ".join(
                   f"{_demos(n)}: {best[n]}" for n in few))
    for c in cond:
        curve = [np.mean([_cell(results, c, sp, n)[0] for sp in TEST_SPLITS]) for n in demos]
        gaps = [np.mean([_cell(results, c, sp, n)[0] - _cell(results, name, sp, n)[0]
                         for sp in TEST_SPLITS]) for n in demos]
        out.append(f"[{mark(curve[-1] < curve[0] and gaps[0] > 0 and gaps[-1] < gaps[0])}] "
                   f"paper: {c} trails MandRIL at {_demos(first)} and improves with demos "
                   "(the paper: overfits until about 10 demos): EVD " + ", ".join(
                       f"{n}: {v:.2f}" for n, v in zip(demos, curve, strict=True)))
    if "scratch" in names:
        gaps = [np.mean([_cell(results, "scratch", sp, n)[0] - _cell(results, name, sp, n)[0]
                         for sp in TEST_SPLITS]) for n in demos]
        fewer = [g for n, g in zip(demos, gaps, strict=True) if int(n) < 20]
        # Caught up: at the most demos the paired 95% CI of scratch minus MandRIL holds 0
        # on every split (a narrowing gap alone is not catching up).
        last = {sp: evaluate.interval(per_task(results, "scratch", sp, demos[-1])
                                      - per_task(results, name, sp, demos[-1]))
                for sp in TEST_SPLITS}
        caught = all(low <= 0 <= high for _, low, high in last.values())
        ok = bool(fewer) and min(fewer) > 0 and caught
        out.append(f"[{mark(ok)}] paper: scratch trails MandRIL below 20 demos and catches "
                   "up with more: scratch minus MandRIL " + ", ".join(
                       f"{n}: {g:+.2f}" for n, g in zip(demos, gaps, strict=True))
                   + f"; at {_demos(demos[-1])} paired CI " + ", ".join(
                       f"{sp}: {low:+.2f} to {high:+.2f}" for sp, (_, low, high) in last.items()))
    return out


def meta_val_score(per: dict, demos: list) -> float:
    """A method's mean over `demos` of its seed-mean meta-val hard EVD at its picked step
    size and count (docs/protocol.md, rule 5)."""
    vals = per["meta_val"] if isinstance(per["meta_val"], list) else [per["meta_val"]]
    lrs = per["chosen_lr"]
    out = []
    for n in map(str, demos):
        picked = lrs[n] if isinstance(lrs[n], list) else [lrs[n]]
        out.append(np.mean([v[n][f"{lr:g}"]["hard"][0]
                            for v, lr in zip(vals, picked, strict=True)]))
    return float(np.mean(out))


def mandril_forms(results: dict) -> list[str]:
    """The names of the MandRIL runs in the results that pairs are taken against:
    "mandril" (v1's headline form) where present, and each form under its own name."""
    return [name for name, per in results["methods"].items()
            if per.get("method") == "mandril" and (name == "mandril" or name.startswith(
                "mandril_"))]


def headline_mandril(results: dict) -> str | None:
    """The MandRIL run that rule 5 names the headline: of the runs of each D_tr form, the
    one with the lower meta-val score (a difference under 0.05 keeps the paper's form);
    "mandril" where the results already name one so; None without both forms."""
    if "mandril" in results["methods"]:
        return "mandril"
    forms = {per["config"].get("spriteworld", {}).get("d_tr"): name
             for name, per in results["methods"].items() if per.get("method") == "mandril"}
    if not {"expert", "demos"} <= set(forms):
        return None
    scores = {f: meta_val_score(results["methods"][forms[f]], results["demos"])
              for f in ("expert", "demos")}
    return forms["expert" if scores["expert"] < scores["demos"] - 0.05 else "demos"]


def d_tr_rule(results: dict) -> str:
    """Rule 5 of docs/protocol.md applied to the MandRIL runs in the results: which D_tr
    form is the default, and the figures that decide it."""
    forms = {per["config"].get("spriteworld", {}).get("d_tr"): (name, per)
             for name, per in results["methods"].items() if per.get("method") == "mandril"}
    if not {"expert", "demos"} <= set(forms):
        return "(the D_tr rule needs a MandRIL run of each form, expert and demos)"
    scores = {form: meta_val_score(per, results["demos"]) for form, (_, per) in forms.items()}
    winner = "expert" if scores["expert"] < scores["demos"] - 0.05 else "demos"
    return ("MandRIL's D_tr by meta-val (mean over demo counts of the seed-mean hard EVD at "
            "the pick): " + ", ".join(f"{f} ({forms[f][0]}) {v:.2f}" for f, v in scores.items())
            + f" -> the default is {winner!r}")


def picks(results: dict) -> str:
    """A plain-text table of what meta-val picked for each method and demo count:
    the adaptation's step size and step count, for the hard and the soft policy."""
    demos = [str(n) for n in results["demos"]]
    lines = ["adaptation picked on meta-val (step size @ step count; hard | soft policy)",
             f"{'method':>{NAME_W}} | " + "  ".join(f"{_demos(n):>21}" for n in demos)]
    for name, per in results["methods"].items():
        # Results written before the step size was picked used the config's.
        fixed = None if methods.is_conditional(per.get("method", name)) else \
            per.get("config", {}).get("scratch_lr" if per.get("method") == "scratch"
                                      else "inner_lr")
        seeds = results.get("seeds") or [None]
        for j, seed in enumerate(seeds):
            cells = []
            for n in demos:
                parts = []
                for suffix in ("", "_soft"):
                    lr = per.get("chosen_lr" + suffix, {n: fixed})[n]  # None: conditional
                    step = per["chosen_steps" + suffix][n]
                    if seed is not None:  # pooled results: one pick per seed
                        lr, step = lr[j], step[j]
                    parts.append(f"{'-' if lr is None else f'{lr:g}'}@{step}")
                cells.append(f"{' | '.join(parts):>21}")
            label = name if seed is None else f"{name} s{seed}"
            lines.append(f"{label:>{NAME_W}} | " + "  ".join(cells))
    # Why: each step size's meta-val hard EVD at its own best step count.
    for name, per in results["methods"].items():
        vals = per.get("meta_val", {})
        for j, by_demos in enumerate(vals if isinstance(vals, list) else [vals]):
            seed = f" s{results['seeds'][j]}" if isinstance(vals, list) else ""
            for n in demos:
                by_rate = by_demos.get(n)
                if by_rate and len(by_rate) > 1:
                    lines.append(f"  {name}{seed} {n} demo(s), meta-val hard EVD by step size: "
                                 + ", ".join(f"{lr} {v['hard'][0]:.2f}"
                                             + (f" ({v['diverged']} diverged)"
                                                if v.get("diverged") else "")
                                             for lr, v in by_rate.items()))
    return "\n".join(lines)


def _prior(results: dict, split: str, env: str, kind: str = "hard") -> float | None:
    """MandRIL's EVD before adaptation (step 0), averaged over the demo counts (of the
    run named "mandril", the headline one, else the first MandRIL run); None where it
    was not recorded."""
    found = [per for name, per in sorted(results["methods"].items(),
                                         key=lambda item: item[0] != "mandril")
             if per.get("method", name) == "mandril"]
    if not found:
        return None
    per = found[0]
    values = []
    for cell in per["splits"][split].values():
        if f"prior_evd_{env}_{kind}" in cell:
            values.append(cell[f"prior_evd_{env}_{kind}"][0])
        elif f"curve_evd_{env}_{kind}" in cell:  # older results kept the prior in the curve
            values.append(cell[f"curve_evd_{env}_{kind}"][0])
    return float(np.mean(values)) if values else None


def footer(results: dict | list[dict]) -> str:
    """A figure's foot (`plotting.measured_footer`) for pooled or one-seed results, or
    a list of per-seed results."""
    if isinstance(results, list):
        return plotting.measured_footer([r.get("seed", "?") for r in results],
                                        [r.get("measured", {}) for r in results])
    seeds = results.get("seeds", [results["seed"]] if "seed" in results else [])
    return plotting.measured_footer(
        seeds, results.get("measured_per_seed") or [results.get("measured", {})])


def plot(results: dict, out: str, metric_env: str = "test", kind: str = "hard") -> None:
    """Draws EVD against the number of demos, one line per method with its 95% CI
    band, one panel per split, with the reference lines (the paper's Figs. 4/5/7;
    `kind` "hard" is their policy, "soft" the MaxEnt one)."""
    plt = plotting.pyplot()
    metric = f"evd_{metric_env}_{kind}"
    _metric_parts(metric)
    demos = results["demos"]
    fig, axes = plt.subplots(1, len(TEST_SPLITS), figsize=(5 * len(TEST_SPLITS), 3.8),
                             sharey=True)
    gaps = False
    for ax, split in zip(axes, TEST_SPLITS, strict=True):
        drawn = []  # methods with a line already: a second run of one is dashed
        for name, per in results["methods"].items():
            cells = per["splits"][split]
            mean = np.array([cells[str(n)][metric][0] for n in demos])
            low, high = np.array([_low_high(cells[str(n)], metric) for n in demos]).T
            gaps |= bool(np.isnan(mean).any())
            method = per.get("method", name)
            colour = plotting.colour(method)
            style = "--s" if method in drawn else "-o"
            drawn.append(method)
            ax.plot(demos, mean, style, label=LABELS.get(name, name), ms=4, color=colour)
            ax.fill_between(demos, low, high, color=colour, alpha=0.2)  # asymmetric
        refs = results["references"][split]
        for ref, style in (("zero", ":"), ("goal_unknown_oracle", "--"), ("true", "-")):
            if _ref_key(ref, metric_env, kind) in refs:  # old results: no soft references
                ax.axhline(refs[_ref_key(ref, metric_env, kind)][0], color="gray", ls=style,
                           lw=1, label=f"ref: {REF_LABELS[ref]}")
        prior = _prior(results, split, metric_env, kind)
        if prior is not None:
            ax.axhline(prior, color="black", ls="-.", lw=1, label="ref: MandRIL prior")
        ax.set_title(f"{split.replace('test_', '').replace('_', ' ')} ({metric_env} env.)")
        ax.set_xlabel("demonstrations")
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(demos, [str(n) for n in demos])
    axes[0].set_ylabel(f"expected value difference ({kind} policy)")
    note = "lines: mean over tasks; bands: 95% CI"
    if gaps:
        note += "; a gap: an adaptation diverged (NaN) on some test task"
    fig.suptitle(f"EVD against demonstrations, lower is better ({note})", fontsize=9)
    # Outside the panels, so that it never covers the data.
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.35 / fig.get_figheight()))
    plotting.save_png(fig, out, footer=footer(results))


def _conditional_reward_fn(run_dir: str):
    """A conditional run's method and `(data, task, demos) -> reward [S]`: its reward of a
    task's test environment given `demos` demos of the training environment (their image
    and paths). The run is loaded once."""
    import jax.numpy as jnp

    method, cfg, params = train_lib.load_params(run_dir, "best")
    if cfg.env != "spriteworld" or not methods.is_conditional(method):
        raise ValueError(f"{run_dir} is a {cfg.env} {method} run, not a SpriteWorld "
                         "conditional (democond, lstm) run.")
    fn = methods.reward_fn(method, cfg)

    def reward(data, task: int, demos: int) -> np.ndarray:
        inputs = (data.image[task, 1], data.image[task, 0],
                  data.demo_states[task, 0, :demos], jnp.full((demos,), 1.0 / demos, jnp.float32))
        return np.asarray(fn(params, inputs))

    return method, reward


def plot_rewards(
    run_dir: str, root: str, out: str, *, split: str = "test_new_positions",
    tasks: int | None = None, demos: int | None = None, conditional: Sequence[str] = (),
    adapt: tuple[float, int] | None = None, scratch: tuple[float, int] | None = None,
) -> None:
    """Draws, per task, the test environment's image and true cost beside a run's learned
    reward before and after adapting on `demos` demos of the training environment, and
    learning from scratch's; then, for each run in `conditional` (democond, lstm), its
    reward given those demos. Each reward panel has its own colour scale (a reward's
    scale is arbitrary): light = attractive (a high reward), dark = avoided.

    adapt, scratch: (step size, step count) of the run's SGD adaptation and of learning
    from scratch (e.g. what meta-val picked); default: the config's inner_lr and
    adapt_steps, scratch_lr and scratch_steps."""
    import jax

    plt = plotting.pyplot()
    method, cfg, params = train_lib.load_params(run_dir, "best")
    if cfg.env != "spriteworld" or methods.is_conditional(method):
        raise ValueError(f"{run_dir} is a {cfg.env} {method} run; reward pictures are drawn "
                         "for SpriteWorld's mandril and pretrain runs (a conditional run "
                         "goes in `conditional`).")
    split_data = dataset_lib.load_split(root, split)
    half = split_data.demo_states.shape[2] // 2
    # Defaults (3 tasks, 5 demos) shrink to what a small data set holds.
    tasks = min(3, split_data.num_tasks) if tasks is None else tasks
    demos = min(5, half) if demos is None else demos
    if not 1 <= demos <= half:
        raise ValueError(f"--demos must lie in [1, {half}] for {root}, got {demos}.")
    if not 1 <= tasks <= split_data.num_tasks:
        raise ValueError(f"--tasks must lie in [1, {split_data.num_tasks}] for {split}, "
                         f"got {tasks}.")
    data = methods.to_device(split_data)
    cond_fns = [_conditional_reward_fn(run) for run in conditional]  # refused before drawing
    columns = 5 + len(conditional)
    fig, axes = plt.subplots(tasks, columns, figsize=(3.0 * columns, 3.0 * tasks),
                             squeeze=False)
    adapt_lr, adapt_steps = adapt or (cfg.inner_lr, cfg.adapt_steps)
    scratch_lr, scratch_steps = scratch or (cfg.scratch_lr, cfg.scratch_steps)
    for row in range(tasks):
        prior, adapted = methods.adapted_rewards(
            method, cfg, params, data, row, num_demos=demos, steps=adapt_steps, lr=adapt_lr)
        _, from_scratch = methods.adapted_rewards(
            method, cfg, None, data, row, num_demos=demos, steps=scratch_steps,
            lr=scratch_lr, optimizer="adam", key=jax.random.key(row))
        panels = [
            (np.asarray(data.image[row, 1]), "test env. image"),
            (-np.asarray(data.cost[row, 1]), "true reward (-cost)"),
            (prior, f"{LABELS.get(method, method)} prior"),
            (adapted, f"after {adapt_steps} steps at {adapt_lr:g}"),
            (from_scratch, f"scratch after {scratch_steps} steps at {scratch_lr:g}"),
        ]
        for cond, reward in cond_fns:
            panels.append((reward(data, row, demos), f"{LABELS.get(cond, cond)}, {demos} demos"))
        for ax, (pic, title) in zip(axes[row], panels, strict=True):
            if pic.ndim == 1:
                im = ax.imshow(pic.reshape(20, 20), cmap="magma")
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
            else:
                ax.imshow(pic)
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{split}, task 0-{tasks - 1}, training seed {cfg.seed}: rewards learned "
                 f"from {demos} demos of the training environment, shown in the test "
                 "environment (light = attractive)",
                 fontsize=9)
    # Room for the title above the first row's panel titles, however many rows.
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.45 / fig.get_figheight()))
    # The rewards are computed here and now (adaptation included), so the picture is
    # measured today on this machine, whenever the run was trained.
    plotting.save_png(fig, out, footer=plotting.measured_footer(
        [cfg.seed], [evaluate.measured()]))


HEADLINE_METHODS = ("mandril", "pretrain", "democond", "lstm", "scratch")
REFERENCES = ("zero", "goal_unknown_oracle", "true")


def headline(results: dict) -> dict:
    """The results in the machine-readable headline layout (docs/results/spriteworld.json):
    seeds; cells {method, split, demos, metric, mean, ci_low, ci_high, per_seed, tail};
    paired {method, against, split, demos, metric, diff_mean, ci_low, ci_high} (method
    minus `against`, each MandRIL form, over the same seeds and tasks); references
    {name: {split: {metric: mean}}}; headline_mandril (rule 5's form); picks {method,
    seed, demos, metric, lr, steps, lrs_tried, steps_cap, at_limit}; training {method,
    seed, steps, loss, val}; and, for v1's results, the same cells and pairs for runs
    beside the headline methods ("variants")."""
    demos = [str(n) for n in results["demos"]]
    out = {"seeds": results.get("seeds", [results.get("seed")]),
           "seeds_planned": results.get("seeds_planned", results.get("seeds")),
           "measured": results.get("measured", {}), "code_version": results.get("code_version"),
           "data_seed": results.get("data_seed"), "cells": [], "paired": [],
           "references": {}, "variants": {"cells": [], "paired": []}}
    # v1's results name the headline form "mandril" and keep other runs as variants;
    # v2's keep every run under its own name, all of them headline cells.
    top = HEADLINE_METHODS if "mandril" in results["methods"] else tuple(results["methods"])
    for name, per in results["methods"].items():
        where = out if name in top else out["variants"]
        for split in TEST_SPLITS:
            for n in demos:
                cell = per["splits"][split][n]
                for metric in methods.METRICS:
                    mean, half = cell[metric]
                    low, high = cell.get(f"ci_{metric}", (mean - half, mean + half))
                    where["cells"].append({
                        "method": name, "split": split, "demos": int(n), "metric": metric,
                        "mean": mean, "ci_low": low, "ci_high": high,
                        "per_seed": cell.get(f"per_seed_{metric}", [mean]),
                        "tail": cell.get(f"tail_{metric}", _tail(results, cell, split, metric)),
                        "diverged": cell.get("diverged" + ("_soft" if "soft" in metric else ""),
                                             0)})
                    if name == "mandril" or "mandril" not in results["methods"]:
                        continue
                    diff = (per_task(results, name, split, n, metric)
                            - per_task(results, "mandril", split, n, metric))
                    d_mean, d_low, d_high = evaluate.interval(diff)
                    where["paired"].append({
                        "method": name, "split": split, "demos": int(n), "metric": metric,
                        "diff_mean": d_mean, "ci_low": d_low, "ci_high": d_high})
    forms = mandril_forms(results)
    for name in results["methods"]:
        where = out if name in top else out["variants"]
        for against in forms:
            if name == against or name == "mandril" or (
                    against == "mandril" and "mandril" in results["methods"]):
                continue  # v1's pairs against "mandril" are written above
            for split in TEST_SPLITS:
                for n in demos:
                    for metric in methods.METRICS:
                        diff = (per_task(results, name, split, n, metric)
                                - per_task(results, against, split, n, metric))
                        d_mean, d_low, d_high = evaluate.interval(diff)
                        where["paired"].append({
                            "method": name, "against": against, "split": split,
                            "demos": int(n), "metric": metric, "diff_mean": d_mean,
                            "ci_low": d_low, "ci_high": d_high})
    for entry in (*out["paired"], *out["variants"]["paired"]):
        entry.setdefault("against", "mandril")
    out["headline_mandril"] = headline_mandril(results)
    out["picks"] = [{"method": name, **pick} for name, per in results["methods"].items()
                    for pick in per.get("picks", [])]
    out["training"] = [{"method": name, **curve} for name, per in results["methods"].items()
                       for curve in _curves(per)]
    for ref in REFERENCES:
        out["references"][ref] = {split: {
            m: results["references"][split][_ref_key(ref, *_metric_parts(m))][0]
            for m in methods.METRICS
            if _ref_key(ref, *_metric_parts(m)) in results["references"][split]}
            for split in TEST_SPLITS}
    return out


def _curves(per: dict) -> list[dict]:
    """A method's kept training curves: one evaluation's (a dict, `evaluate`) or each
    seed's (a list, `evaluate.pool_seeds`); none for an untrained method."""
    curves = per.get("training")
    return [curves] if isinstance(curves, dict) else list(curves or [])


def plot_training(results: dict, out: str) -> bool:
    """Draws every trained run's curves (`evaluate.training_curve`, kept with the
    results): its mean training loss between validations and its validation score,
    against steps, a line per run and seed. Returns False, drawing nothing, where the
    results keep no curves."""
    runs = [(name, per.get("method", name), curve)
            for name, per in results["methods"].items() for curve in _curves(per)]
    if not runs:
        return False
    plt = plotting.pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8))
    styles = ("-", "--", ":", "-.")
    seeds = sorted({c.get("seed", 0) for _, _, c in runs}, key=str)
    drawn = set()
    for name, method, curve in runs:
        style = styles[seeds.index(curve.get("seed", 0)) % len(styles)]
        label = None if name in drawn else LABELS.get(name, name)
        drawn.add(name)
        colour = plotting.colour(name if name in plotting.METHOD_COLOURS else method)
        left.plot(curve["steps"], curve["loss"], style, color=colour, label=label, lw=1)
        right.plot(curve["steps"], curve["val"], style, color=colour, lw=1)
    left.set_title("training loss (mean since the last validation)")
    right.set_title("validation score (checkpoint rule; lower is better)")
    for ax in (left, right):
        ax.set_xlabel("training steps")
    fig.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.suptitle("Every trained run; line style: seed "
                 + ", ".join(f"{s} {st}" for s, st in zip(seeds, styles, strict=False)),
                 fontsize=9)
    fig.tight_layout()
    plotting.save_png(fig, out, footer=footer(results))
    return True


PLOTS = {"evd_test_env.png": "Test-environment EVD (hard policy) against demonstrations",
         "evd_train_env.png": "Training-environment EVD (hard policy), the paper's Fig. 7",
         "evd_test_env_soft.png": "Test-environment EVD of the soft (MaxEnt) policy",
         "rewards.png": "Learned rewards in test environments",
         "training.png": "Every trained run's training loss and validation curve"}


def write_page(results_path: str | Path, page: str | Path, command: str) -> list[Path]:
    """Writes a SpriteWorld results page (markdown) from a results.json, with the
    command that regenerates it at its top, and copies the results file and the plots
    found beside it next to the page (named after it). Returns the files written."""
    src = Path(results_path)
    src = src / "results.json" if src.is_dir() else src
    results = load_results(src)
    page = Path(page)
    if page.suffix != ".md":
        raise ValueError(f"--page takes a markdown file's path (PAGE.md), got {page}.")
    page.parent.mkdir(parents=True, exist_ok=True)
    stem = page.stem
    parts = [
        f"# SpriteWorld results\n\nRegenerate this page: `{command}`"
        + ("." if command.startswith("make reproduce") else
           f" (after `make reproduce`, which writes `{src}`)."),
        f"Measured {measured_text(results)}; data seed {results.get('data_seed', '?')}. "
        f"The headline in machine-readable form: `{stem}.json` beside this page (every "
        f"cell, paired difference and reference); every method's config and per-task "
        f"scores: `{stem}_full.json`; `{stem}.csv`.",
        *_partial_text(results),
        _spread_text(results),
        "## Test environment, hard policy (the paper's Figs. 4/5)",
        table(results, "evd_test_hard", markdown=True),
        *_paired_tables(results),
        "### Tail: tasks scored worse than the zero reward",
        tails(results, "evd_test_hard", markdown=True),
        "## Training environment, hard policy (Fig. 7)",
        table(results, "evd_train_hard", markdown=True),
        "## Test environment, soft policy",
        table(results, "evd_test_soft", markdown=True),
        "## The bars, read off these results",
        *_bars_text(results),
        "## What validation picked",
        "```\n" + d_tr_rule(results) + "\n\n" + picks(results) + "\n" + PICKS_LEGEND
        + "\n```",
        "```\n" + LEGEND + "\n```",
    ]
    written = []
    for name, caption in PLOTS.items():
        if (src.parent / name).is_file():
            target = page.with_name(f"{stem}_{name}")
            _copy(src.parent / name, target)
            written.append(target)
            parts.append(f"![{caption}]({target.name})")
    full = page.with_name(f"{stem}_full.json")
    _copy(src, full)
    summary = page.with_name(f"{stem}.json")
    write_text(summary, json.dumps({"command": command, **headline(results)}, indent=1) + "\n")
    written += [full, summary]
    if (src.parent / "results.csv").is_file():
        target = page.with_name(f"{stem}.csv")
        _copy(src.parent / "results.csv", target)
        written.append(target)
    write_text(page, "\n\n".join(parts) + "\n")
    return [page] + written


def _paired_tables(results: dict) -> list[str]:
    """The page's paired tables: against "mandril" (v1's results), else against each
    MandRIL form (v2's), the headline form first."""
    if "mandril" in results["methods"]:
        return [paired_table(results, "evd_test_hard", markdown=True)]
    head = headline_mandril(results)
    forms = sorted(mandril_forms(results), key=lambda f: f != head)
    return [paired_table(results, "evd_test_hard", against=f, markdown=True) for f in forms]


def _bars_text(results: dict) -> list[str]:
    """The page's bars: for "mandril" (v1), else for each MandRIL form, the headline
    form (rule 9) first and named so."""
    if "mandril" in results["methods"] or not mandril_forms(results):
        return ["\n".join(f"- {line}" for line in bars(results))]
    head = headline_mandril(results)
    out = []
    for form in sorted(mandril_forms(results), key=lambda f: f != head):
        label = LABELS.get(form, form) + (" (the headline form, rule 9)" if form == head else "")
        out += [f"### {label}", "\n".join(f"- {line}" for line in bars(results, form))]
    return out


def measured_text(results: dict) -> str:
    """Date, machine, CPU and code version: one phrase, or one per seed where the seeds
    were completed in parts on other machines or code versions."""
    def one(m: dict, version) -> str:
        return (f"{m.get('date', '(date not recorded)')} on "
                f"{m.get('machine', '(machine not recorded)')}"
                f"{', CPU ' + m['cpu'] if m.get('cpu') else ''}; jmandril {version or '?'}")

    seeds = results.get("seeds", [])
    per = list(zip(results.get("measured_per_seed", []), results.get("code_versions", []),
                   strict=False))
    if len(per) == len(seeds) > 1 and len({json.dumps(p, sort_keys=True) for p in per}) > 1:
        return "; ".join(f"seed {s}: {one(m, v)}" for s, (m, v)
                         in zip(seeds, per, strict=True))
    return one(results.get("measured", {}), results.get("code_version"))


def _partial_text(results: dict) -> list[str]:
    """A banner where fewer seeds are in than the protocol fixed (`seeds_planned`)."""
    seeds, planned = results.get("seeds") or [], results.get("seeds_planned") or []
    missing = [s for s in planned if s not in seeds]
    if not missing:
        return []
    return [f"**Partial: training seed(s) {seeds} of the pre-registered {planned} are in; "
            f"{missing} still to run.** Every cell, interval and bar below is over the "
            "seeds in only; `make reproduce` computes the rest (each seed's results are "
            "kept in `spriteworld-seeds/`, so the experiment completes in parts)."]


def _spread_text(results: dict) -> str:
    seeds = results.get("seeds")
    what = ("Expected value difference (EVD) of the learned reward's optimal policy, lower "
            "is better; **bold**: the lowest method mean in its column. NaN (k/N): k of N "
            "tasks' adaptations diverged.")
    if seeds and len(seeds) > 1:
        return (what + f" Each cell: the mean over training seeds {seeds} (fixed before any "
                "run) and each split's tasks, then [low, high] of its 95% bootstrap "
                "interval, which resamples seeds and tasks. Paired tables "
                "give each method minus MandRIL over the same seeds and tasks (* where the "
                "interval excludes 0).")
    return (what + " Mean [95% CI] over each split's tasks. Paired tables give each method "
            "minus MandRIL over the same tasks (* where the CI excludes 0).")


def _copy(src: Path, dst: Path) -> None:
    from jmandril.io import atomic_path

    with atomic_path(dst) as tmp:
        Path(tmp).write_bytes(src.read_bytes())


# ---- Houses: Table 5's layout -------------------------------------------------------

HOUSES_SPLITS = {"test": "TEST", "unseen": "UNSEEN HOUSES"}
GROUPS = ("PICK", "NAV", "TOTAL")
HOUSES_IRL = ("mandril", "pretrain", "scratch")  # the methods with a success-by-step curve
HOUSES_NAMES = {"mandril": "MandRIL (ours)", "pretrain": "pre-trained IRL",
                "scratch": "per-task IRL", "bc": "behavioural cloning", "dagger": "DAgger",
                "expert": "expert (reference)", "zero_reward": "zero reward (reference)"}


def _houses_tasks(results: dict, name: str, split: str) -> np.ndarray | None:
    """A method's (or reference's) per-environment success at its pick, [N]."""
    if name in results["methods"]:
        cells = results["methods"][name]["splits"][split]
        return np.asarray(next(iter(cells.values()))["tasks_success"], np.float64)
    refs = results.get("reference_tasks", {}).get(split, {})
    return np.asarray(refs[name], np.float64) if name in refs else None


def _houses_matrix(per_seed: list[dict], name: str, split: str, group: str):
    """[seeds, envs of the group] success of a method or reference (None if absent)."""
    rows = []
    for res in per_seed:
        tasks = _houses_tasks(res, name, split)
        if tasks is None:
            return None
        idx = (np.arange(tasks.size) if group == "TOTAL"
               else np.asarray(res["groups"][split][group], int))
        rows.append(tasks[idx])
    return np.stack(rows) if rows and rows[0].size else None


def houses_table(per_seed: list[dict], names: list[str]) -> dict:
    """Mean success in % per split and group over environments x seeds, with a 95% CI
    from the two-level bootstrap (`evaluate.interval`: resampling seeds and environments;
    with one seed its normal interval over environments, clipped to [0, 100] as a
    success rate cannot leave it) and each seed's mean.

    Args:
      per_seed: each seed's Houses results (the same environments at every seed).

    Returns:
      {name: {split: {group: {"mean", "ci_low", "ci_high": %, "per_seed": [%],
      "envs": environments}}}}.
    """
    out = {}
    for name in names:
        out[name] = {}
        for split in HOUSES_SPLITS:
            out[name][split] = {}
            for group in GROUPS:
                x = _houses_matrix(per_seed, name, split, group)
                if x is None:  # a group may be empty in a small evaluation
                    continue
                mean, low, high = evaluate.interval(100.0 * x)
                low, high = max(low, 0.0), min(high, 100.0)
                out[name][split][group] = {
                    "mean": mean, "ci_low": low, "ci_high": high,
                    "per_seed": (100.0 * x.mean(1)).tolist(), "envs": int(x.shape[1])}
    return out


def houses_paired(per_seed: list[dict], methods_: list[str], base: str = "mandril") -> dict:
    """{method: {split: {"diff_mean", "ci_low", "ci_high"}}}: `base` minus the method's
    TOTAL success (%), environment by environment, pooled like `houses_table`."""
    out = {}
    for name in methods_:
        if name == base:
            continue
        for split in HOUSES_SPLITS:
            a = _houses_matrix(per_seed, base, split, "TOTAL")
            b = _houses_matrix(per_seed, name, split, "TOTAL")
            if a is None or b is None:
                continue
            mean, low, high = evaluate.interval(100.0 * (a - b))
            out.setdefault(name, {})[split] = {"diff_mean": mean, "ci_low": low,
                                               "ci_high": high}
    return out


HOUSES_JSON_NAMES = {"mandril": "mandril", "pretrain": "pretrain", "scratch": "per_task_irl",
                     "bc": "bc", "dagger": "dagger"}


def houses_json(per_seed: list[dict], tab: dict, paired: dict, curves: dict) -> dict:
    """The machine-readable Houses headline (docs/results/houses.json): seeds, cells,
    by_step, paired and references, every number from `houses_table` / `houses_paired`
    / `houses_curves` (the page's tables are made from the same dicts)."""
    cells = [{"method": HOUSES_JSON_NAMES[m], "split": split, "kind": group,
              "mean": v["mean"], "ci_low": v["ci_low"], "ci_high": v["ci_high"],
              "per_seed": v["per_seed"]}
             for m in HOUSES_JSON_NAMES if m in tab
             for split, by_group in tab[m].items() for group, v in by_group.items()]
    by_step = [{"method": HOUSES_JSON_NAMES[m], "split": split, "steps": int(k), "mean": v}
               for m, by_split in curves.items() for split, c in by_split.items()
               for k, v in c.items()]
    pairs = [{"method": HOUSES_JSON_NAMES[m], "split": split, **v}
             for m, by_split in paired.items() for split, v in by_split.items()]
    refs = {name: {split: tab[key][split]["TOTAL"]["mean"] for split in HOUSES_SPLITS
                   if "TOTAL" in tab.get(key, {}).get(split, {})}
            for name, key in (("expert", "expert"), ("zero", "zero_reward"))}
    out = {"seeds": [int(r["seed"]) for r in per_seed], "cells": cells, "by_step": by_step,
           "paired": pairs, "references": refs}
    # Protocol v2's picks and training curves, where the seeds' results keep them.
    picks = [{"method": HOUSES_JSON_NAMES.get(m, m), "seed": int(r["seed"]), **pick}
             for r in per_seed for m, per in r["methods"].items()
             for pick in per.get("picks", [])]
    training = [{"method": HOUSES_JSON_NAMES.get(m, m), "seed": int(r["seed"]),
                 **per["training"]}
                for r in per_seed for m, per in r["methods"].items() if "training" in per]
    # A fixed order, whatever order a kept file holds its methods in.
    order = list(HOUSES_JSON_NAMES.values())

    def rank(entry):
        m = entry["method"]
        return (order.index(m) if m in order else len(order), m, entry["seed"],
                entry.get("demos", 0))

    if picks:
        out["picks"] = sorted(picks, key=rank)
    if training:
        out["training"] = sorted(training, key=rank)
    return out


def houses_markdown(tab: dict, names: dict[str, str] | None = None) -> str:
    """Table 5's layout as a Markdown table: mean [95% CI] over environments x seeds."""
    names = HOUSES_NAMES if names is None else names
    head = "| method | " + " | ".join(f"{HOUSES_SPLITS[s]} {g}" for s in HOUSES_SPLITS
                                     for g in GROUPS) + " |"
    lines = [head, "|" + "---|" * (1 + len(HOUSES_SPLITS) * len(GROUPS))]
    for method, by_split in tab.items():
        cells = []
        for s in HOUSES_SPLITS:
            for g in GROUPS:
                v = by_split.get(s, {}).get(g)
                cells.append(f"{v['mean']:.1f} [{v['ci_low']:.1f}, {v['ci_high']:.1f}]"
                             if v else "–")
        lines.append(f"| {names.get(method, method)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def houses_csv(tab: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "split", "group", "mean_success_pct", "ci_low_pct", "ci_high_pct",
                "per_seed_pct", "envs"])
    for method, by_split in tab.items():
        for s, by_group in by_split.items():
            for g, v in by_group.items():
                w.writerow([method, s, g, f"{v['mean']:.3f}", f"{v['ci_low']:.3f}",
                            f"{v['ci_high']:.3f}", " ".join(f"{x:.3f}" for x in v["per_seed"]),
                            v["envs"]])
    return buf.getvalue()


def houses_curves(per_seed: list[dict], steps=(0, 1, 2, 3, 5, 10, 20)) -> dict:
    """{method: {split: {step: mean TOTAL success %}}} over seeds and environments, for
    the IRL methods (the curves at their picked step sizes)."""
    out = {}
    for name in (m for m in per_seed[0]["methods"] if m in HOUSES_IRL):
        for split in HOUSES_SPLITS:
            curves = [next(iter(r["methods"][name]["splits"][split].values())).get(
                "curve_success") for r in per_seed]
            if curves and all(c is not None and len(c) > 1 for c in curves):
                mean = 100 * np.mean(curves, 0)
                out.setdefault(name, {})[split] = {int(k): float(mean[k]) for k in steps
                                                   if k < mean.size}
    return out


def plot_houses(tab: dict, path, names: dict[str, str] | None = None,
                foot: str | None = None) -> None:
    """Bar chart of `houses_table` (mean, 95% CI as error bars), a panel a split;
    `foot` (`footer`) under it."""
    plt = plotting.pyplot()
    names = HOUSES_NAMES if names is None else names
    fig, axes = plt.subplots(1, len(HOUSES_SPLITS), figsize=(5.5 * len(HOUSES_SPLITS), 3.6),
                             sharey=True)
    shown = list(tab)
    width = 0.8 / len(shown)
    for ax, split in zip(axes, HOUSES_SPLITS, strict=True):
        for j, m in enumerate(shown):
            nan = {"mean": np.nan, "ci_low": np.nan, "ci_high": np.nan}
            vals = [tab[m][split].get(g, nan) for g in GROUPS]
            x = np.arange(len(GROUPS)) + (j - (len(shown) - 1) / 2) * width
            err = [[v["mean"] - v["ci_low"] for v in vals],
                   [v["ci_high"] - v["mean"] for v in vals]]
            ax.bar(x, [v["mean"] for v in vals], width, yerr=err,
                   label=names.get(m, m), capsize=2, color=plotting.colour(m))
        ax.set_xticks(np.arange(len(GROUPS)), GROUPS)
        ax.set_title(HOUSES_SPLITS[split])
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("success rate (%)")
    fig.suptitle("Success rate, mean over environments and seeds (error bars: the 95% CI "
                 "of the results page)", fontsize=9)
    axes[-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    plotting.save_png(fig, path, dpi=120, footer=foot)


def plot_houses_curves(per_seed: list[dict], path, names: dict[str, str] | None = None) -> None:
    """TOTAL success (mean over seeds and environments) against adaptation steps."""
    plt = plotting.pyplot()
    names = HOUSES_NAMES if names is None else names
    fig, axes = plt.subplots(1, len(HOUSES_SPLITS), figsize=(5.0 * len(HOUSES_SPLITS), 3.4),
                             sharey=True)
    for ax, split in zip(axes, HOUSES_SPLITS, strict=True):
        for name in (m for m in per_seed[0]["methods"] if m in HOUSES_IRL):
            curves = [next(iter(r["methods"][name]["splits"][split].values())).get(
                "curve_success") for r in per_seed]
            if not curves or any(c is None or len(c) < 2 for c in curves):
                continue
            mean = 100 * np.mean(curves, 0)
            ax.plot(np.arange(mean.size), mean, marker=".", label=names.get(name, name),
                    color=plotting.colour(name))
        ax.set_title(HOUSES_SPLITS[split])
        ax.set_xlabel("adaptation steps on the 5 demos")
        ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True, steps=[1, 2, 5, 10]))
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("success rate (%), TOTAL")
    axes[-1].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    plotting.save_png(fig, path, dpi=120, footer=footer(per_seed))


def houses_picked(per_seed: list[dict], key: str) -> dict:
    """{seed: {method: its pick}} of `key` ("chosen_steps" / "chosen_lr") for every
    method that picks (one demo count in Houses)."""
    return {str(r["seed"]): {m: next(iter(per[key].values()))
                             for m, per in r["methods"].items() if per["rates_tried"]}
            for r in per_seed}


def houses_diff(v: dict) -> str:
    return f"{v['diff_mean']:+.1f} [{v['ci_low']:+.1f}, {v['ci_high']:+.1f}]"


def _houses_picks_table(steps: dict, rates: dict) -> str:
    """A markdown table: a row per method, a column per seed, "rate, steps" in each."""
    seeds = list(steps)
    rows = [f"| method | {' | '.join(f'seed {s}' for s in seeds)} |",
            "|---" * (len(seeds) + 1) + "|"]
    for m in [m for m in HOUSES_NAMES if m in next(iter(steps.values()), {})]:
        rows.append(f"| {HOUSES_NAMES[m]} | " + " | ".join(
            f"{rates[s][m]}, {steps[s][m]} steps" for s in seeds) + " |")
    return "\n".join(rows)


def write_houses_page(page: Path, per_seed, md: str, curves: dict,
                      chosen: tuple[dict, dict], paired: dict, out: Path, command: str, *,
                      every_env: bool, planned: list[int], paper: dict) -> None:
    """The Houses results page: its command, when and where, the table, the curves, the
    plots. chosen: ({seed: {method: steps}}, {seed: {method: rate}}); paper: Table 5's
    success per method (TEST / UNSEEN x PICK / NAV / TOTAL)."""
    page.parent.mkdir(parents=True, exist_ok=True)
    measured = measured_text({
        "seeds": [r["seed"] for r in per_seed], "measured": per_seed[0].get("measured", {}),
        "code_version": per_seed[0].get("code_version"),
        "measured_per_seed": [r.get("measured", {}) for r in per_seed],
        "code_versions": [r.get("code_version") for r in per_seed]})
    envs = {s: len(per_seed[0]["reference_tasks"][s]["expert"]) for s in HOUSES_SPLITS}
    rows = ["| after steps | " + " | ".join(map(str, (0, 1, 2, 3, 5, 10, 20))) + " |",
            "|---" * 8 + "|"]
    for m, by_split in curves.items():
        cells = [" / ".join(f"{by_split[s][k]:.0f}" if k in by_split[s] else "" for s in
                            HOUSES_SPLITS) for k in (0, 1, 2, 3, 5, 10, 20)]
        rows.append(f"| {HOUSES_NAMES[m]}, TEST / UNSEEN | " + " | ".join(cells) + " |")
    paper = "\n".join(f"| *paper, {HOUSES_NAMES[m].split(' (')[0]} (Table 5, SUNCG)* | "
                      + " | ".join(f"*{v}*" for v in vals) + " |" for m, vals in paper.items())
    pair_rows = ["| method | " + " | ".join(HOUSES_SPLITS.values()) + " |",
                 "|---" * (1 + len(HOUSES_SPLITS)) + "|"]
    for m, by_split in paired.items():
        pair_rows.append(f"| {HOUSES_NAMES[m]} | " + " | ".join(
            houses_diff(by_split[s]) if s in by_split else "–" for s in HOUSES_SPLITS) + " |")
    for name in ("houses_success.png", "houses_adaptation.png"):
        with atomic_path(page.parent / name) as tmp:
            tmp.write_bytes((out / name).read_bytes())
    scope = " (all of them)" if every_env else " (the first of each split)"
    missing = [x for x in planned if x not in [r["seed"] for r in per_seed]]
    partial = (f"**Partial: seeds {[r['seed'] for r in per_seed]} of the pre-registered "
               f"{planned} are in; {missing} still to run.**\n\n" if missing else "")
    how = ("a two-level bootstrap over seeds and environments" if len(per_seed) > 1 else
           "one seed: the normal interval over environments, clipped to [0, 100]")
    text = f"""# Houses results

Regenerate this page: `{command}`.

{partial}Measured {measured}; seeds
{', '.join(str(r['seed']) for r in per_seed)}; {envs['test']} TEST and {envs['unseen']}
UNSEEN HOUSES environments{scope}. Success rate (%) of the optimal policy of the
learned reward (BC and DAgger: of the learned policy), mean [95% CI] over environments x
seeds ({how}), Table 5's layout; each method at the rate and step count
picked on the validation houses, among the grids of [protocol.md](../protocol.md), widened
where a pick sat at an edge (the picks are the last table).

{md.rstrip()}
{paper}

MandRIL minus each method, TOTAL success (points), environment by environment:

{chr(10).join(pair_rows)}

TOTAL success against adaptation steps (mean over seeds and environments):

{chr(10).join(rows)}

![Houses success rates](houses_success.png)
![Houses success against adaptation steps](houses_adaptation.png)

Each method's step size and step count, picked on the validation houses, per seed:

{_houses_picks_table(*chosen)}
"""
    write_text(page, text)
