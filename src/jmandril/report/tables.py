"""SpriteWorld's tables from results: EVD cells with their 95% intervals, paired
differences, tails, what validation picked, the bars read off the results, and the
machine-readable headline layout."""

from __future__ import annotations

import numpy as np

from jmandril import evaluate, plotting
from jmandril.envs.spriteworld import methods
from jmandril.report.results import TEST_SPLITS, _metric_parts, _ref_key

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


def paired_table(results: dict, metric: str = "evd_test_hard", against: str | None = None,
                 *, markdown: bool = False) -> str:
    """A table (plain text, or `markdown`) of paired differences: each method's `metric`
    minus that of `against`, task by task (every method is scored on the same tasks),
    as mean [95% CI]; '*' marks a CI that excludes 0. A positive difference means
    `against` is better. Where either method diverged on a task it says on how many.
    `against` None: "mandril" (v1's results), else rule 5's headline MandRIL form.

    Paired CIs are tighter than the two methods' own CIs, which both carry the tasks'
    spread in difficulty; CIs of the means that do not overlap are a stronger test.
    """
    if against is None:
        against = "mandril" if "mandril" in results["methods"] else (
            headline_mandril(results) or "mandril")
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
        # v2 records each pick with the cap it was made under (rule 7 doubles a cap that
        # a pick reaches); v1's one cap is the config's.
        hard = [p for p in per.get("picks", []) if p.get("metric") == "evd_test_hard"]
        if hard:
            picked = [p["steps"] for p in hard]
            ok = all(p["steps"] < p["steps_cap"] for p in hard)
            caps = sorted({p["steps_cap"] for p in hard})
            cap_text = ("their caps " if len(caps) > 1 else "its cap of ") + ", ".join(
                map(str, caps))
        else:
            cap = per.get("config", {}).get("scratch_steps")
            picked = [s for n in demos for s in np.ravel(per["chosen_steps"][n])]
            ok, cap_text = cap is not None and max(picked) < cap, f"its cap of {cap}"
        out.append(f"[{mark(ok)}] scratch's picked step counts ({min(picked)}-{max(picked)}) "
                   f"are below {cap_text}")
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


def tuning_table(results: dict) -> str | None:
    """A markdown table of protocol v2's tuning at the first seed (rule 3, kept with the
    results as `tuning`): per tuned run, each rung's candidates with their best
    validation scores, the pick, and whether it is at its grid's limit; None where the
    results keep no tuning."""
    tuning = results.get("tuning")
    if not tuning:
        return None
    rows = ["| run | rung 1 (best validation score per candidate) | rung 2 | pick | at the "
            "limit |", "|---|---|---|---|---|"]
    for name, rec in tuning.items():
        rung = {k: "; ".join(f"{c} {v:.3f}" for c, v in sorted(
            rec.get("rungs", {}).get(k, {}).items(), key=lambda kv: kv[1])) or "–"
            for k in ("1", "2")}
        pick = ", ".join(f"{k} {v:g}" for k, v in rec.get("picked", {}).items())
        rows.append(f"| {LABELS.get(name, name)} | {rung['1']} | {rung['2']} | {pick} | "
                    f"{'yes' if rec.get('at_limit') else 'no'} |")
    return "\n".join(rows)


def conditional_check(results: dict) -> list[str]:
    """Protocol v2's check of the conditional models: with the most demos, in the
    training environment (the one the demos were shown in, where a model that reads
    them can do well), each beats the zero reward. Where one does not, the line gives
    the evidence the results hold: its EVD with the fewest demos (does it read them?)
    and the share of tasks worse than the zero reward; and, for every trained run, its
    best validation score and where it fell in the steps trained (had it stopped
    improving?), per seed."""
    demos = [str(n) for n in results["demos"]]
    first, last = demos[0], demos[-1]
    out = []
    for name, per in results["methods"].items():
        if not methods.is_conditional(per.get("method", name)):
            continue
        for split in TEST_SPLITS:
            many = _cell(results, name, split, last, "evd_train_hard")[0]
            zero = results["references"][split]["zero_train"][0]
            line = (f"[{'met' if many < zero else 'missed'}] {split}: {name} with "
                    f"{_demos(last)}, in the training environment, {many:.2f} below the zero "
                    f"reward's {zero:.2f}")
            if not many < zero:
                one = _cell(results, name, split, first, "evd_train_hard")[0]
                tail = _tail(results, per["splits"][split][last], split, "evd_train_hard")
                line += (f" (with {_demos(first)}: {one:.2f}; {tail:.0%} of tasks worse than "
                         "the zero reward)")
            out.append(line)
    return out


def plateau_check(results: dict) -> list[str]:
    """Whether every trained run had stopped improving (protocol v2 rule 2: at most
    `meta_steps`, stopped once the best validation score is `patience` steps old): a line
    per trained method, met where at every seed the run ended before its budget or its
    best was at least `patience` steps before its end, with each seed's best score and
    step and the steps trained (read off the kept training curves)."""
    out = []
    for name, per in results["methods"].items():
        curves = [c for c in _curves(per) if c.get("val")]
        if not curves:
            continue
        cfg = per.get("config", {})
        budget, patience = cfg.get("meta_steps"), cfg.get("patience") or 0
        ok, parts = True, []
        for c in curves:
            best, last = c["steps"][int(np.argmin(c["val"]))], c["steps"][-1]
            ok &= budget is not None and (last < budget or last - best >= max(patience, 1))
            parts.append(f"seed {c.get('seed', 0)}: best {min(c['val']):.2f} at step {best} "
                         f"of {last}")
        out.append(f"[{'met' if ok else 'missed'}] {name} had stopped improving within its "
                   f"budget of {budget} steps: " + "; ".join(parts))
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
    forms = {per["config"].get(methods.ENV, {}).get("d_tr"): name
             for name, per in results["methods"].items() if per.get("method") == "mandril"}
    if not {"expert", "demos"} <= set(forms):
        return None
    scores = {f: meta_val_score(results["methods"][forms[f]], results["demos"])
              for f in ("expert", "demos")}
    return forms["expert" if scores["expert"] < scores["demos"] - 0.05 else "demos"]


def d_tr_rule(results: dict) -> str:
    """Rule 5 of docs/protocol.md applied to the MandRIL runs in the results: which D_tr
    form is the default, and the figures that decide it."""
    forms = {per["config"].get(methods.ENV, {}).get("d_tr"): (name, per)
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


HEADLINE_METHODS = ("mandril", "pretrain", "democond", "lstm", "scratch")


REFERENCES = ("zero", "goal_unknown_oracle", "true")


def headline(results: dict) -> dict:
    """The results in the machine-readable headline layout (docs/results/spriteworld.json):
    seeds; cells {method, split, demos, metric, mean, ci_low, ci_high, per_seed, tail};
    paired {method, against, split, demos, metric, diff_mean, ci_low, ci_high} (method
    minus `against`, each MandRIL form, over the same seeds and tasks); references
    {name: {split: {metric: mean}}}; headline_mandril (rule 5's form); picks {method,
    seed, demos, metric, lr, steps, lrs_tried, steps_cap, at_limit}; training {method,
    seed, steps, loss, val}; tuning {run, picked, at_limit, rungs} (v2's, where the
    results keep it); and, for v1's results, the same cells and pairs for runs beside
    the headline methods ("variants")."""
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
    if results.get("tuning"):  # v2's tuning at the first seed (rule 3)
        out["tuning"] = [{"run": name, "picked": rec.get("picked"),
                          "at_limit": bool(rec.get("at_limit")), "rungs": rec.get("rungs")}
                         for name, rec in results["tuning"].items()]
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



MANDRIL_NAMES = tuple(f"mandril_{form}" for form in methods.MANDRIL_FORMS)  # v2's names


def _earlier_names(earlier: dict) -> dict[str, str]:
    """An earlier protocol's method names -> today's: v1 called its headline MandRIL form
    "mandril" and kept the other as a variant, so "mandril" is the form that is not among
    its variants (the one it names itself where it has both or neither is left out)."""
    kept = {c["method"] for c in earlier.get("variants", {}).get("cells", [])}
    forms = [f for f in MANDRIL_NAMES if f not in kept]
    return {"mandril": forms[0]} if len(forms) == 1 else {}



def versus(results: dict, earlier: dict, metric: str = "evd_test_hard",
           labels: tuple[str, str] = ("v1", "v2")) -> str:
    """A markdown table of an earlier protocol's figures beside these results': a row
    per method and demo count that both hold, a column pair per test split, each
    "mean [low, high]". `earlier` is a headline JSON (`headline`) of the earlier
    results, its variants included; raises ValueError where it is not one."""
    cells = earlier.get("cells") if isinstance(earlier, dict) else None
    if not isinstance(cells, list) or not all(
            isinstance(c, dict) and {"method", "split", "demos", "metric", "mean", "ci_low",
                                     "ci_high"} <= set(c) for c in cells):
        raise ValueError("the earlier results are not a headline JSON (a results page's "
                         "NAME.json, with cells of method, split, demos, metric, mean, "
                         "ci_low, ci_high).")
    rename = _earlier_names(earlier)
    old = {(rename.get(c["method"], c["method"]), c["split"], str(c["demos"])): c
           for c in cells + earlier.get("variants", {}).get("cells", [])
           if c["metric"] == metric}
    a, b = labels
    rows = ["| method | demos | " + " | ".join(f"{s.replace('test_', '').replace('_', ' ')}, "
                                                f"{v}" for s in TEST_SPLITS for v in labels)
            + " |", "|---" * (2 + 2 * len(TEST_SPLITS)) + "|"]
    for name, per in results["methods"].items():
        for n in map(str, results["demos"]):
            if not all((name, s, n) in old for s in TEST_SPLITS):
                continue
            parts = []
            for s in TEST_SPLITS:
                c = old[name, s, n]
                mean, ci = _summary(per["splits"][s][n], metric)[:2]
                parts += [_interval_text(c["mean"], (c["ci_low"], c["ci_high"])),
                          _interval_text(mean, ci)]
            rows.append(f"| {LABELS.get(name, name)} | {n} | " + " | ".join(parts) + " |")
    if len(rows) == 2:
        return f"(no method and demo count is in both {a} and {b})"
    return "\n".join(rows)
