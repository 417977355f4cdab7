"""Evaluation over runs: adapt every method on the meta-test splits for each number
of demos, pick the adaptation step count on meta-val, and write results.json / .csv.
"""

from __future__ import annotations

import csv
import io
import json
import subprocess
import time
from collections import Counter
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from jmandril import __version__, evaluate, plotting
from jmandril import config as config_lib
from jmandril import train as train_lib
from jmandril.config import Config
from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import methods
from jmandril.io import write_json, write_text

TEST_SPLITS = ("test_new_positions", "test_new_sprites")
KINDS = ("hard", "soft")


def _code_version() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, check=True).stdout.strip()
        return f"{__version__}+{rev}"
    except (OSError, subprocess.CalledProcessError):
        return __version__


def _measured() -> dict:
    """When and where results were measured, for the pages that print them."""
    import datetime
    import os
    import platform

    return {"date": datetime.date.today().isoformat(),
            "machine": f"{os.cpu_count()}-core {platform.machine()} {platform.system()}, "
                       f"{jax.default_backend()} backend ({jax.devices()[0].device_kind})"}


def _adapt(name, method, cfg: Config, params, data, n, seed, lr, **kw):
    if name == "scratch":
        return methods.adapt_and_score(method, cfg, None, data, num_demos=n,
                                        steps=cfg.scratch_steps, lr=lr, optimizer="adam",
                                        key=jax.random.key(seed), **kw)
    return methods.adapt_and_score(method, cfg, params, data, num_demos=n,
                                    steps=cfg.adapt_steps, lr=lr, **kw)


def _rates(name: str, cfg: Config, adapt_lrs, scratch_lrs) -> list[float]:
    """The step sizes one gradient method's adaptation tries on meta-val."""
    if name == "scratch":
        return list(scratch_lrs or cfg.scratch_lrs or (cfg.scratch_lr,))
    return list(adapt_lrs or cfg.adapt_lrs or (cfg.inner_lr,))


def _best_mean_ci(evd: np.ndarray) -> tuple[float, float]:
    """Mean +- 95% CI over tasks at the best step count of evd [N, steps + 1]; NaN
    where the adaptation diverged at every count."""
    try:
        return evaluate.mean_ci(evd[:, evaluate.pick_step(evd)])
    except ValueError:
        return float("nan"), float("nan")


def evaluate_runs(
    run_dirs: list[str],
    *,
    data_dir: str,
    demos: list[int],
    out: str,
    scratch: bool = True,
    scratch_config: Config | None = None,
    adapt_lrs: list[float] | None = None,
    scratch_lrs: list[float] | None = None,
    progress: bool = True,
) -> dict:
    """Evaluates runs (and learning from scratch) on both test splits; writes results.

    For each method and demo count, the adaptation's step size (from `adapt_lrs`, or
    `scratch_lrs` for scratch; None: the config's grid) and step count are picked on
    meta-val, separately for the hard and the soft policy.
    """
    t0 = time.perf_counter()
    manifest = dataset_lib.read_manifest(data_dir)
    twice = sorted(run for run, k in Counter(map(str, run_dirs)).items() if k > 1)
    if twice:
        raise ValueError(f"run directories given more than once: {twice}.")
    for name, rates in (("adapt_lrs", adapt_lrs), ("scratch_lrs", scratch_lrs)):
        if rates is not None and (not rates or config_lib.bad_step_sizes(rates)):
            raise ValueError(f"{name} must be distinct step sizes > 0, got {rates}.")
    loaded = [(run, *train_lib.load_params(run, "best")) for run in run_dirs]
    repeated = Counter(method for _, method, _, _ in loaded)
    # Results are keyed by name: several runs of one method (seeds, variants) are
    # told apart by their directories rather than overwriting each other.
    entries = [(method if repeated[method] == 1 else f"{method}:{run}", method, cfg, params, run)
               for run, method, cfg, params in loaded]
    if scratch:
        cfg = scratch_config or (entries[0][2] if entries else Config())
        entries.append(("scratch", "mandril", cfg, None, None))
    if not entries:
        raise ValueError("nothing to evaluate: give run directories or keep --scratch.")
    splits = {s: dataset_lib.load_split(data_dir, s) for s in ("meta_val",) + TEST_SPLITS}
    device = {s: methods.to_device(v) for s, v in splits.items()}
    results = {"methods": {}, "references": {}, "demos": demos, "data": str(data_dir),
               "data_seed": manifest["seed"], "code_version": _code_version(),
               "measured": _measured()}
    for split in TEST_SPLITS:
        ref = methods.reference_evds(device[split], splits[split].unit_cells)
        results["references"][split] = {k: evaluate.mean_ci(v) for k, v in ref.items()}
    bar = tqdm(total=len(entries) * len(demos), desc="evaluating", disable=not progress,
               dynamic_ncols=True, unit="cell")
    for name, method, cfg, params, run in entries:
        conditional = methods.is_conditional(method)
        rates = [] if conditional else _rates(name, cfg, adapt_lrs, scratch_lrs)
        per = {"run": run, "method": "scratch" if run is None else method,
               "config": cfg.to_json(), "splits": {}, "rates_tried": rates,
               "chosen_steps": {}, "chosen_steps_soft": {}, "chosen_lr": {},
               "chosen_lr_soft": {}, "meta_val": {}}
        for n in demos:
            if conditional:  # the demos are an input: nothing to adapt, nothing to pick
                picked = {kind: (cfg.inner_lr, 0) for kind in KINDS}
                per["meta_val"][str(n)] = {}
            else:
                # Only the test environment's EVDs pick, so meta-val scores only it.
                val = {lr: _adapt(name, method, cfg, params, device["meta_val"], n, cfg.seed,
                                  lr, test_only=True) for lr in rates}
                # Each policy's step size and count are picked on meta-val by its own
                # test-env EVD.
                picked = {kind: evaluate.pick_rate_and_step(
                    {lr: v[f"evd_test_{kind}"] for lr, v in val.items()}) for kind in KINDS}
                # Each step size's meta-val EVD at its own best count.
                per["meta_val"][str(n)] = {
                    f"{lr:g}": {kind: _best_mean_ci(v[f"evd_test_{kind}"]) for kind in KINDS}
                    for lr, v in val.items()}
            for kind, suffix in (("hard", ""), ("soft", "_soft")):
                lr, step = picked[kind]
                per["chosen_lr" + suffix][str(n)] = None if conditional else lr
                per["chosen_steps" + suffix][str(n)] = step
            for split in TEST_SPLITS:
                # Meta-test is scored only before adapting and at the picked counts.
                columns = {}  # (step size, step count) -> {metric: [N]}
                for lr in dict.fromkeys(lr for lr, _ in picked.values()):
                    steps_at = sorted({0} | {t for r, t in picked.values() if r == lr})
                    scores = _adapt(name, method, cfg, params, device[split], n, cfg.seed + 1,
                                    lr, score_steps=steps_at)
                    for j, t in enumerate(steps_at):
                        columns[lr, t] = {k: v[:, j] for k, v in scores.items()}
                at = {k: columns[picked[_metric_parts(k)[1]]][k] for k in methods.METRICS}
                cell = per["splits"].setdefault(split, {})
                cell[str(n)] = {k: evaluate.mean_ci(v) for k, v in at.items()}
                # Per task (same task order for every method): for paired differences.
                cell[str(n)].update({f"tasks_{k}": v.tolist() for k, v in at.items()})
                prior = columns[picked["hard"][0], 0]  # step 0: the same at every size
                cell[str(n)].update({f"prior_{k}": evaluate.mean_ci(prior[k])
                                     for k in methods.METRICS})
            if progress:
                lr, step = picked["hard"]
                bar.write(f"  {name:>9} {_demos(n):<9} " +
                          (" " * 20 if conditional else f"lr={lr:<6g} step={step:<3} ") +
                          "  ".join(f"{s}: {per['splits'][s][str(n)]['evd_test_hard'][0]:6.2f}"
                                    for s in TEST_SPLITS))
            bar.update()
        results["methods"][name] = per
    bar.close()
    results["seconds"] = time.perf_counter() - t0
    out = Path(out)
    write_json(out / "results.json", results)
    write_text(out / "results.csv", to_csv(results))
    return results


def to_csv(results: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "split", "demos", "metric", "mean", "ci95"])
    for name, per in results["methods"].items():
        for split, cells in per["splits"].items():
            for n, metrics in cells.items():
                for metric in methods.METRICS:
                    mean, ci = metrics[metric]
                    w.writerow([name, split, n, metric, f"{mean:.4f}", f"{ci:.4f}"])
    for split, refs in results["references"].items():
        for k, (mean, ci) in refs.items():
            kind = "soft" if k.endswith("_soft") else "hard"
            w.writerow([f"reference:{k.removesuffix('_soft')}", split, "", f"evd_{kind}",
                        f"{mean:.4f}", f"{ci:.4f}"])
    return buf.getvalue()


def load_results(path: str | Path) -> dict:
    """Reads a results.json written by `evaluate_runs`, with clear errors."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; `jmandril evaluate ... --out DIR` "
                                "writes DIR/results.json.")
    try:
        results = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}); re-run `jmandril evaluate`.") \
            from err
    missing = [k for k in ("methods", "references", "demos") if k not in results] \
        if isinstance(results, dict) else ["methods", "references", "demos"]
    if not missing:
        missing = [f"references for {s}" for s in TEST_SPLITS if s not in results["references"]]
    if missing:
        raise ValueError(f"{path} is not a SpriteWorld results file (no {', '.join(missing)}); "
                         "Houses results are printed by `jmandril evaluate` itself.")
    return results


def _metric_parts(metric: str) -> tuple[str, str]:
    """"evd_test_soft" -> ("test", "soft"), with a clear error for anything else."""
    if metric not in methods.METRICS:
        raise ValueError(f"unknown metric {metric!r}; choose one of "
                         f"{', '.join(methods.METRICS)}.")
    _, env, kind = metric.split("_")
    return env, kind


def _ref_key(ref: str, env: str, kind: str) -> str:
    return f"{ref}_{env}" + ("_soft" if kind == "soft" else "")


# A table cell: (mean, half-width of the 95% CI or None, NaN tasks, tasks).
Cell = tuple[float, float | None, int, int]
# A row: (name, cells per split, one per demo count, is a method (not a reference)).
Row = tuple[str, list[list[Cell]], bool]

# How `table(markdown=True)` names each method (the results key otherwise).
LABELS = {"mandril": "MandRIL", "pretrain": "pre-train + fine-tune", "scratch": "scratch",
          "democond": "demo-conditional", "lstm": "LSTM-conditional"}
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
CELL_W = 15  # a text cell: "-123.45+-12.34*"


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
    mean, ci = cell[metric]
    tasks = np.asarray(cell.get(f"tasks_{metric}", []), np.float64)
    return mean, ci, int(np.isnan(tasks).sum()), len(tasks)


def _nan_text(cell: Cell) -> str | None:
    """"NaN (k/N)": how many tasks' adaptations diverged, where any did."""
    mean, _, nans, total = cell
    return f"NaN ({nans}/{total})" if not np.isfinite(mean) and total else None


def _table_rows(results: dict, metric: str) -> tuple[list[Row], list[str]]:
    """The rows of `table`: every method, then the references that the results hold
    for the metric's environment and policy; and the references they lack."""
    env, kind = _metric_parts(metric)
    demos = [str(n) for n in results["demos"]]
    rows = [(name, [[_summary(per["splits"][split][n], metric) for n in demos]
                    for split in TEST_SPLITS], True)
            for name, per in results["methods"].items()]
    if _prior(results, TEST_SPLITS[0], env, kind) is not None:
        rows.append(("ref: MandRIL prior", [[(_prior(results, split, env, kind), None, 0, 0)]
                                            * len(demos) for split in TEST_SPLITS], False))
    missing = []
    for ref in ("zero", "goal_unknown_oracle", "true"):
        key = _ref_key(ref, env, kind)
        if key not in results["references"][TEST_SPLITS[0]]:
            missing.append(ref)
            continue
        rows.append((f"ref: {REF_LABELS[ref]}",
                     [[(*results["references"][split][key], 0, 0)] * len(demos)
                      for split in TEST_SPLITS], False))
    return rows, missing


def table(results: dict, metric: str = "evd_test_hard", *, markdown: bool = False) -> str:
    """A table, plain text or (`markdown`) GitHub markdown with the lowest method mean
    of each column in bold: mean +- 95% CI of `metric` per method, split and demos,
    with the reference lines for the same environment and policy."""
    _, kind = _metric_parts(metric)
    rows, missing = _table_rows(results, metric)
    title = f"{metric} (lower is better; mean +- 95% CI)"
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
    mean, ci = cell[:2]
    # The prior has no CI: it is a mean over the demo counts.
    return (f"{mean:7.2f}" if ci is None else f"{mean:7.2f}+-{ci:.2f}").ljust(CELL_W)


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
        mean, ci = cell[:2]
        if ci is None:
            return f"{mean:.2f}"
        if signed:
            return f"{mean:+.2f}±{ci:.2f}" + ("*" if abs(mean) > ci else "")
        return f"{mean:.2f}±{ci:.2f}"

    lines = [f"<!-- {title} -->", "| " + " | ".join(header) + " |",
             "|" + "---|" * len(header)]
    for name, cells, _ in flat:
        shown = [f"**{text(c)}**" if lowest.get(j) == name else text(c)
                 for j, c in enumerate(cells)]
        lines.append("| " + " | ".join([LABELS.get(name, name)] + shown) + " |")
    return "\n".join(lines)


def per_task(results: dict, method: str, split: str, demos: int | str,
             metric: str = "evd_test_hard") -> np.ndarray:
    """One method's per-task `metric` [N] at its picked step, with clear errors for a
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
    as mean +- 95% CI; '*' marks a CI that excludes 0. A positive difference means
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
                cells.append((*evaluate.mean_ci(diff), int(np.isnan(diff).sum()), len(diff)))
            per_split.append(cells)
        rows.append((name, per_split, True))
    title = (f"{metric}: method minus {against}, paired over tasks (mean +- 95% CI; "
             f"* = CI excludes 0; > 0: {against} is better)")
    if markdown:
        return _markdown(title, results["demos"], rows, signed=True)

    def text(cell: Cell) -> str:
        nan = _nan_text(cell)
        mean, ci = cell[:2]
        if nan:
            return f"{nan:>{CELL_W}}"
        return f"{mean:+7.2f}+-{ci:.2f}{'*' if abs(mean) > ci else ''}".ljust(CELL_W)

    lines = _head(title, demos)
    for name, per_split, _ in rows:
        lines.append(f"{name:>{NAME_W}} | " + " | ".join(
            "  ".join(text(c) for c in split_cells) for split_cells in per_split))
    return "\n".join(lines)


def picks(results: dict) -> str:
    """A plain-text table of what meta-val picked for each method and demo count:
    the adaptation's step size and step count, for the hard and the soft policy."""
    demos = [str(n) for n in results["demos"]]
    lines = ["adaptation picked on meta-val (step size @ step count; hard | soft policy)",
             f"{'method':>{NAME_W}} | " + "  ".join(f"{_demos(n):>21}" for n in demos)]
    for name, per in results["methods"].items():
        # Results written before the step size was picked used the config's.
        fixed = None if methods.is_conditional(per.get("method", name)) else \
            per["config"]["scratch_lr" if per.get("method") == "scratch" else "inner_lr"]
        cells = []
        for n in demos:
            parts = []
            for suffix in ("", "_soft"):
                lr = per.get("chosen_lr" + suffix, {n: fixed})[n]  # None: conditional
                step = per["chosen_steps" + suffix][n]
                parts.append(f"{'-' if lr is None else f'{lr:g}'}@{step}")
            cells.append(f"{' | '.join(parts):>21}")
        lines.append(f"{name:>{NAME_W}} | " + "  ".join(cells))
    # Why: each step size's meta-val hard EVD at its own best step count.
    for name, per in results["methods"].items():
        for n in demos:
            by_rate = per.get("meta_val", {}).get(n)
            if by_rate and len(by_rate) > 1:
                lines.append(f"  {name} {n} demo(s), meta-val hard EVD by step size: " + ", ".join(
                    f"{lr} {v['hard'][0]:.2f}" for lr, v in by_rate.items()))
    return "\n".join(lines)


def _prior(results: dict, split: str, env: str, kind: str = "hard") -> float | None:
    """MandRIL's EVD before adaptation (step 0), averaged over the demo counts (of the
    first MandRIL run, where there are several); None where it was not recorded."""
    found = [per for name, per in results["methods"].items()
             if per.get("method", name) == "mandril"]
    if not found:
        return None
    per = found[0]
    values = []
    for cell in per["splits"][split].values():
        if f"prior_evd_{env}_{kind}" in cell:
            values.append(cell[f"prior_evd_{env}_{kind}"][0])
        elif f"curve_evd_{env}_{kind}" in cell:  # results written before session 9
            values.append(cell[f"curve_evd_{env}_{kind}"][0])
    return float(np.mean(values)) if values else None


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
        for name, per in results["methods"].items():
            cells = per["splits"][split]
            mean = np.array([cells[str(n)][metric][0] for n in demos])
            ci = np.array([cells[str(n)][metric][1] for n in demos])
            gaps |= bool(np.isnan(mean).any())
            colour = plotting.colour(per.get("method", name))
            ax.plot(demos, mean, "-o", label=LABELS.get(name, name), ms=4, color=colour)
            ax.fill_between(demos, mean - ci, mean + ci, color=colour, alpha=0.2)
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
    fig.tight_layout()
    plotting.save_png(fig, out)


def plot_rewards(
    run_dir: str, root: str, out: str, *, split: str = "test_new_positions", tasks: int = 3,
    demos: int = 5,
) -> None:
    """Draws, per task, the test environment's image and true cost beside a run's learned
    reward before and after adapting on `demos` demos of the training environment, and
    learning from scratch's. Each reward panel has its own colour scale (a reward's
    scale is arbitrary): light = attractive (a high reward), dark = avoided."""
    import jax

    plt = plotting.pyplot()
    method, cfg, params = train_lib.load_params(run_dir, "best")
    if cfg.env != "spriteworld" or methods.is_conditional(method):
        raise ValueError(f"{run_dir} is a {cfg.env} {method} run; reward pictures are drawn "
                         "for SpriteWorld's mandril and pretrain runs.")
    split_data = dataset_lib.load_split(root, split)
    half = split_data.demo_states.shape[2] // 2
    if not 1 <= demos <= half:
        raise ValueError(f"--demos must lie in [1, {half}] for {root}, got {demos}.")
    if not 1 <= tasks <= split_data.num_tasks:
        raise ValueError(f"--tasks must lie in [1, {split_data.num_tasks}] for {split}, "
                         f"got {tasks}.")
    data = methods.to_device(split_data)
    fig, axes = plt.subplots(tasks, 5, figsize=(15, 3.0 * tasks), squeeze=False)
    for row in range(tasks):
        prior, adapted = methods.adapted_rewards(
            method, cfg, params, data, row, num_demos=demos, steps=cfg.adapt_steps,
            lr=cfg.inner_lr)
        _, scratch = methods.adapted_rewards(
            method, cfg, None, data, row, num_demos=demos, steps=cfg.scratch_steps,
            lr=cfg.scratch_lr, optimizer="adam", key=jax.random.key(row))
        panels = [
            (np.asarray(data.image[row, 1]), "test env. image"),
            (-np.asarray(data.cost[row, 1]), "true reward (-cost)"),
            (prior, f"{LABELS.get(method, method)} prior"),
            (adapted, f"after {cfg.adapt_steps} steps"),
            (scratch, f"scratch after {cfg.scratch_steps} steps"),
        ]
        for ax, (pic, title) in zip(axes[row], panels, strict=True):
            if pic.ndim == 1:
                im = ax.imshow(pic.reshape(20, 20), cmap="magma")
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
            else:
                ax.imshow(pic)
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{split}, task 0-{tasks - 1}: rewards learned from {demos} demos of the "
                 "training environment, shown in the test environment (light = attractive)",
                 fontsize=9)
    fig.tight_layout()
    plotting.save_png(fig, out)


PLOTS = {"evd_test_env.png": "Test-environment EVD (hard policy) against demonstrations",
         "evd_train_env.png": "Training-environment EVD (hard policy), the paper's Fig. 7",
         "evd_test_env_soft.png": "Test-environment EVD of the soft (MaxEnt) policy",
         "rewards.png": "Learned rewards in test environments"}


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
    measured = results.get("measured", {})
    parts = [
        f"# SpriteWorld results\n\nRegenerate this page: `{command}` (after `make reproduce`, "
        f"which writes `{src}`).",
        f"Measured {measured.get('date', '(date not recorded)')} on "
        f"{measured.get('machine', '(machine not recorded)')}; jmandril "
        f"{results.get('code_version', '?')}; data seed {results.get('data_seed', '?')}. "
        f"Every method's config: `{stem}.json` beside this page.",
        "Expected value difference (EVD) of the learned reward's optimal policy, mean ± 95% "
        "CI over each split's tasks, lower is better; **bold**: the lowest method mean in "
        "its column. NaN (k/N): k of N tasks' adaptations diverged. Paired tables give "
        "each method minus MandRIL over the same tasks (* where the CI excludes 0).",
        "## Test environment, hard policy (the paper's Figs. 4/5)",
        table(results, "evd_test_hard", markdown=True),
        paired_table(results, "evd_test_hard", markdown=True),
        "## Training environment, hard policy (Fig. 7)",
        table(results, "evd_train_hard", markdown=True),
        "## Test environment, soft policy",
        table(results, "evd_test_soft", markdown=True),
        "## What validation picked",
        "```\n" + picks(results) + "\n" + PICKS_LEGEND + "\n```",
        "```\n" + LEGEND + "\n```",
    ]
    written = []
    for name, caption in PLOTS.items():
        if (src.parent / name).is_file():
            target = page.with_name(f"{stem}_{name}")
            _copy(src.parent / name, target)
            written.append(target)
            parts.append(f"![{caption}]({target.name})")
    for name in ("results.json", "results.csv"):
        if (src.parent / name).is_file():
            target = page.with_name(f"{stem}.{name.split('.')[1]}")
            _copy(src.parent / name, target)
            written.append(target)
    write_text(page, "\n\n".join(parts) + "\n")
    return [page] + written


def _copy(src: Path, dst: Path) -> None:
    from jmandril.io import atomic_path

    with atomic_path(dst) as tmp:
        Path(tmp).write_bytes(src.read_bytes())
