"""Meta-test evaluation over the family protocol, for every environment: each method
adapts on each task's demos, its step size and step count are picked on the validation
split's curves (never on the test splits), and the test splits are scored at the pick.

`evaluate_runs` evaluates trained runs beside the family's untrained baselines and
writes results.json / .csv; `reproduce` trains and evaluates every method at several
seeds. `report` turns the results into tables and plots.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from jmandril import __version__
from jmandril import config as config_lib
from jmandril import family as family_lib
from jmandril.config import Config
from jmandril.io import DataError, write_json, write_text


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


@dataclasses.dataclass(frozen=True)
class Entry:
    """One method to evaluate: a trained run's parameters, or a baseline (params None)."""

    name: str  # its key in the results ("mandril", or "mandril:RUN" beside another)
    method: str
    cfg: Config
    params: object = None
    run: str | None = None


def _code_version() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, check=True).stdout.strip()
        return f"{__version__}+{rev}"
    except (OSError, subprocess.CalledProcessError):
        return __version__


def _measured() -> dict:
    """When and where results were measured, for the pages that print them."""
    import jax

    return {"date": datetime.date.today().isoformat(),
            "machine": f"{os.cpu_count()}-core {platform.machine()} {platform.system()}, "
                       f"{jax.default_backend()} backend ({jax.devices()[0].device_kind})"}


def _suffix(kind: str) -> str:
    return "" if kind == "hard" else f"_{kind}"


def _best_mean_ci(curve: np.ndarray, higher: bool) -> tuple[float, float]:
    """Mean +- 95% CI over tasks at the best step count of curve [N, steps + 1]; NaN
    where the adaptation diverged at every count."""
    try:
        return mean_ci(curve[:, pick_step(-curve if higher else curve)])
    except ValueError:
        return float("nan"), float("nan")


def load_entries(run_dirs: list[str], *, baselines: bool = True,
                 baseline_config: Config | None = None) -> tuple[str, list[Entry]]:
    """The runs' best checkpoints, and the family's baselines (with `baseline_config`,
    else the first run's config); returns the runs' env and the entries."""
    from jmandril import train as train_lib

    twice = sorted(run for run, k in Counter(map(str, run_dirs)).items() if k > 1)
    if twice:
        raise ValueError(f"run directories given more than once: {twice}.")
    loaded = [(run, *train_lib.load_params(run, "best")) for run in run_dirs]
    envs = sorted({cfg.env for _, _, cfg, _ in loaded})
    if len(envs) > 1:
        raise ValueError(f"the runs are of several environments ({', '.join(envs)}); "
                         "evaluate one environment at a time.")
    cfg0 = baseline_config or (loaded[0][2] if loaded else Config())
    env = envs[0] if envs else cfg0.env
    repeated = Counter(method for _, method, _, _ in loaded)
    # Several runs of one method (seeds, variants) are told apart by their directories.
    entries = [Entry(method if repeated[method] == 1 else f"{method}:{run}", method, cfg,
                     params, str(run)) for run, method, cfg, params in loaded]
    if baselines:
        entries += [Entry(b, b, cfg0) for b in family_lib.get(env).scoring.baselines]
    if not entries:
        raise ValueError("nothing to evaluate: give run directories or keep the baselines.")
    return env, entries


def evaluate_entries(
    fam: family_lib.Family, entries: list[Entry], *, data_dir: str, demos: list[int],
    seed: int | None = None, eval_limit: int = 0, progress: bool = True,
) -> dict:
    """Adapts every entry on each test split's tasks for each number of demos, at the
    step size and step count picked on the validation split, per kind of metric.

    Args:
      seed: the baselines' seed (their Glorot inits); None: each entry's cfg.seed.
      eval_limit: score the first `eval_limit` tasks of each test split (0: all).

    Returns:
      The results (JSON data): per method and split and demo count, each metric's
      mean +- 95% CI at its kind's pick, its per-task values (`tasks_<metric>`, the
      same task order for every method), the unadapted net's (`prior_<metric>`), and,
      with `scoring.full_curves`, the mean after every step (`curve_<metric>`); the
      picks, each step size's best validation score, the references and task groups.
    """
    t0 = time.perf_counter()
    sc = fam.scoring
    manifest = fam.read_manifest(data_dir)
    cfg0 = entries[0].cfg
    val = sc.load(data_dir, sc.val_split, cfg0, 0)
    tests = {s: sc.load(data_dir, s, cfg0, eval_limit) for s in sc.test_splits}
    most = min(sc.max_demos(d) for d in (val, *tests.values()))
    bad = [n for n in demos if not 1 <= n <= most]
    if bad:
        raise ValueError(f"demo counts must lie in [1, {most}] for {data_dir}, got {bad}.")
    results = {"env": fam.name, "methods": {}, "references": {}, "reference_tasks": {},
               "groups": {}, "demos": list(demos), "data": str(data_dir),
               "data_seed": manifest["seed"], "code_version": _code_version(),
               "measured": _measured(), "seed": seed}
    for split, data in tests.items():
        ref = sc.references(data_dir, split, data)
        results["references"][split] = {k: mean_ci(v) for k, v in ref.items()}
        results["reference_tasks"][split] = {k: np.asarray(v).tolist() for k, v in ref.items()}
        results["groups"][split] = {g: np.flatnonzero(m).tolist()
                                    for g, m in sc.groups(data).items()}
    kinds = list(sc.picks)
    sign = -1.0 if sc.higher_is_better else 1.0
    bar = tqdm(total=len(entries) * len(demos), desc="evaluating", disable=not progress,
               dynamic_ncols=True, unit="cell")
    for e in entries:
        s = e.cfg.seed if seed is None else seed
        rates = sc.rates(e.method, e.cfg)
        per = {"run": e.run, "method": e.method, "config": e.cfg.to_json(), "splits": {},
               "rates_tried": rates, "meta_val": {}}
        for kind in kinds:
            per["chosen_steps" + _suffix(kind)], per["chosen_lr" + _suffix(kind)] = {}, {}
        for n in demos:
            if not rates:  # the demos are an input, or nothing adapts: nothing to pick
                picked = {kind: (None, 0) for kind in kinds}
                per["meta_val"][str(n)] = {}
            else:
                # Only the picking metrics are needed on validation.
                curves = {lr: sc.adapt(e.method, e.cfg, e.params, val, num_demos=n, lr=lr,
                                       seed=s, split_index=-1, test_only=True)
                          for lr in rates}
                picked = {kind: pick_rate_and_step(
                    {lr: sign * c[sc.picks[kind]] for lr, c in curves.items()})
                    for kind in kinds}
                per["meta_val"][str(n)] = {
                    f"{lr:g}": {kind: _best_mean_ci(c[sc.picks[kind]], sc.higher_is_better)
                                for kind in kinds} for lr, c in curves.items()}
            for kind in kinds:
                lr, step = picked[kind]
                per["chosen_lr" + _suffix(kind)][str(n)] = lr
                per["chosen_steps" + _suffix(kind)][str(n)] = step
            for j, (split, data) in enumerate(tests.items()):
                per["splits"].setdefault(split, {})[str(n)] = _score_split(
                    sc, e, data, n, picked, s, j, rates)
            if progress:
                lr, step = picked[kinds[0]]
                first = sc.picks[kinds[0]]
                bar.write(f"  {e.name:>9} {n:>3} demo(s) " +
                          (" " * 20 if lr is None else f"lr={lr:<6g} step={step:<3} ") +
                          "  ".join(f"{sp}: {per['splits'][sp][str(n)][first][0]:6.2f}"
                                    for sp in tests))
            bar.update()
        results["methods"][e.name] = per
    bar.close()
    results["seconds"] = time.perf_counter() - t0
    return results


def _score_split(sc, e: Entry, data, n: int, picked: dict, seed: int, split_index: int,
                 rates: list) -> dict:
    """One test split's cell: every metric at its kind's pick, per task and summarised."""
    kw = dict(num_demos=n, seed=seed, split_index=split_index)
    columns = {}  # (step size, step count) -> {metric: [N]}
    curve = None
    if not rates:
        scores = sc.adapt(e.method, e.cfg, e.params, data, lr=None, **kw)
        columns[None, 0] = {k: v[:, 0] for k, v in scores.items()}
    for lr in dict.fromkeys(lr for lr, _ in picked.values() if lr is not None):
        steps_at = sorted({0} | {t for r, t in picked.values() if r == lr})
        if sc.full_curves:  # every step, for the curves; columns read off it
            scores = sc.adapt(e.method, e.cfg, e.params, data, lr=lr, **kw)
            if curve is None:  # the curve at the first kind's picked step size
                curve = {k: v.mean(0).tolist() for k, v in scores.items()}
            scores = {k: v[:, steps_at] for k, v in scores.items()}
        else:  # only before adapting and at the picked counts
            scores = sc.adapt(e.method, e.cfg, e.params, data, lr=lr, score_steps=steps_at,
                              **kw)
        for j, t in enumerate(steps_at):
            columns[lr, t] = {k: v[:, j] for k, v in scores.items()}
    at = {k: columns[picked[sc.metric_kind[k]]][k] for k in sc.metrics}
    cell = {k: mean_ci(v) for k, v in at.items()}
    cell.update({f"tasks_{k}": np.asarray(v).tolist() for k, v in at.items()})
    first = next(iter(picked.values()))[0]
    prior = columns[first, 0]  # step 0: the unadapted net, the same at every step size
    cell.update({f"prior_{k}": mean_ci(prior[k]) for k in sc.metrics})
    if curve is not None:
        cell.update({f"curve_{k}": v for k, v in curve.items()})
    return cell


def to_csv(results: dict) -> str:
    """One row per method, split, demo count and metric (mean, 95% CI half-width)."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "split", "demos", "metric", "mean", "ci95"])
    for name, per in results["methods"].items():
        for split, cells in per["splits"].items():
            for n, metrics in cells.items():
                for metric, v in metrics.items():
                    if metric.startswith(("tasks_", "prior_", "curve_")):
                        continue
                    w.writerow([name, split, n, metric, f"{v[0]:.4f}", f"{v[1]:.4f}"])
    for split, refs in results["references"].items():
        for k, (mean, ci) in refs.items():
            w.writerow([f"reference:{k}", split, "", "", f"{mean:.4f}", f"{ci:.4f}"])
    return buf.getvalue()


def evaluate_runs(
    run_dirs: list[str], *, data_dir: str, out: str, demos: list[int] | None = None,
    baselines: bool = True, baseline_config: Config | None = None,
    adapt_lrs: list[float] | None = None, scratch_lrs: list[float] | None = None,
    seed: int | None = None, eval_limit: int = 0, progress: bool = True,
) -> dict:
    """Evaluates runs of one environment beside its baselines; writes OUT/results.json
    and OUT/results.csv, and returns the results.

    Args:
      demos: demo counts (default: the family's `default_demos`, else the most each
        task offers: for Houses its 5).
      adapt_lrs, scratch_lrs: step-size grids that replace the configs' (None: keep).
    """
    for name, rates in (("adapt_lrs", adapt_lrs), ("scratch_lrs", scratch_lrs)):
        if rates is not None and (not rates or config_lib.bad_step_sizes(rates)):
            raise ValueError(f"{name} must be distinct step sizes > 0, got {rates}.")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a directory for the results.")
    env, entries = load_entries(run_dirs, baselines=baselines, baseline_config=baseline_config)
    grids = {k: tuple(v) for k, v in (("adapt_lrs", adapt_lrs), ("scratch_lrs", scratch_lrs))
             if v is not None}
    if grids:
        entries = [dataclasses.replace(e, cfg=e.cfg.replace(**grids)) for e in entries]
    fam = family_lib.get(env)
    try:
        fam.read_manifest(data_dir)
    except DataError as err:
        raise DataError(f"these are {env} runs; {err}") from err
    if demos is None:
        demos = list(fam.scoring.default_demos) or [fam.scoring.max_demos(
            fam.scoring.load(data_dir, fam.scoring.val_split, entries[0].cfg, 0))]
    results = evaluate_entries(fam, entries, data_dir=data_dir, demos=demos, seed=seed,
                               eval_limit=eval_limit, progress=progress)
    results["runs"] = [str(r) for r in run_dirs]
    write_json(out / "results.json", results)
    write_text(out / "results.csv", to_csv(results))
    return results


def reproduce(
    config: str, *, data_dir: str, out: str, seeds: list[int], methods: list[str] | None = None,
    demos: list[int] | None = None, eval_limit: int = 0, overrides: dict | None = None,
    progress: bool = True,
) -> list[dict]:
    """Trains every method of the config's family at each seed (finished runs are kept,
    interrupted ones resumed) and evaluates each seed's runs beside the baselines
    (seeded alike); returns each seed's results, kept in OUT/seedN/eval/results.json
    so that a rerun reads them back."""
    from jmandril import train as train_lib

    base = config_lib.load(config, **(overrides or {}))
    fam = family_lib.get(base.env)
    methods = list(methods or fam.methods)
    unknown = [m for m in methods if m not in fam.methods]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown} for env {base.env!r}; choose from "
                         f"{', '.join(fam.methods)}.")
    per_seed = []
    for seed in seeds:
        cfg = base.replace(seed=seed)
        root = Path(out) / f"seed{seed}"
        runs = []
        for method in methods:
            run = root / method
            runs.append(str(run))
            if progress:
                done = (run / "summary.json").is_file()  # train() checks and reuses it
                print(f"{run} is finished; reusing it" if done
                      else f"training {method}, seed {seed} -> {run}", flush=True)
            train_lib.train(method, cfg, data_dir=data_dir, out=str(run),
                            resume=(run / "run.json").is_file(), config_name=config,
                            progress=progress)
        saved = root / "eval" / "results.json"
        if saved.is_file():
            results = json.loads(saved.read_text())
            if results.get("runs") != runs or results.get("demos") != (demos or results["demos"]):
                raise ValueError(f"{saved} holds another evaluation (runs or demos differ); "
                                 "remove it or choose another --out.")
        else:
            results = evaluate_runs(runs, data_dir=data_dir, out=str(root / "eval"), demos=demos,
                                    baseline_config=cfg, seed=seed, eval_limit=eval_limit,
                                    progress=progress)
        per_seed.append(results)
    return per_seed
