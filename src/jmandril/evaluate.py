"""Meta-test evaluation over the family protocol, for every environment: each method
adapts on each task's demos, its step size and step count are picked on the validation
split's curves (never on the test splits), and the test splits are scored at the pick.

`evaluate_runs` evaluates trained runs beside the family's untrained baselines and
writes results.json / .csv; `pool_seeds` pools several seeds' results. The multi-seed
experiment that trains the runs is `experiment`; `report` turns results into tables and
plots.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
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
from jmandril.stats import BOOT_REPS, interval, mean_ci  # noqa: F401 (re-exported)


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


def _eligible(curves: dict, exclude: bool = True) -> list:
    """The step sizes that may be picked: every one, or with `exclude` (protocol v1's
    rule 3) those on which no validation task's adaptation diverged at any step (all of
    them, where every one diverged somewhere)."""
    if not exclude:
        return list(curves)
    clean = [lr for lr, c in curves.items()
             if "diverged" not in c or not np.asarray(c["diverged"]).any()]
    return clean or list(curves)


@dataclasses.dataclass(frozen=True)
class Entry:
    """One method to evaluate: a trained run's parameters, or a baseline (params None)."""

    name: str  # its key in the results ("mandril", or "mandril:RUN" beside another)
    method: str
    cfg: Config
    params: object = None
    run: str | None = None


def _read_code_version() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, cwd=Path(__file__).parent, check=True).stdout.strip()
        return f"{__version__}+{rev}"
    except (OSError, subprocess.CalledProcessError):
        return __version__


# Read once, when this module is imported: the code a long run executes is the code it
# started with, whatever is committed while it runs.
_CODE_VERSION = _read_code_version()


def code_version() -> str:
    return _CODE_VERSION


def cpu_model() -> str:
    """The CPU's model name: XLA:CPU's float rounding depends on the instruction set, so
    the same seed can train to other numbers on another CPU."""
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() or "unknown"
    name = next((x.split(":", 1)[1].strip() for x in info if x.startswith("model name")),
                platform.processor() or "unknown")
    flags = next((x.split(":", 1)[1].split() for x in info if x.startswith("flags")), [])
    simd = [f for f in ("avx512f", "avx2", "fma") if f in flags]
    return f"{name} ({', '.join(simd)})" if simd else name


def measured() -> dict:
    """When and where results were measured, for the pages that print them."""
    import jax

    return {"date": datetime.date.today().isoformat(),
            "machine": f"{os.cpu_count()}-core {platform.machine()} {platform.system()}, "
                       f"{jax.default_backend()} backend ({jax.devices()[0].device_kind})",
            "cpu": cpu_model()}


def _suffix(kind: str) -> str:
    return "" if kind == "hard" else f"_{kind}"


def _best_mean_ci(curve: np.ndarray, higher: bool) -> tuple[float, float]:
    """Mean +- 95% CI over tasks at the best step count of curve [N, steps + 1]; NaN
    where the adaptation diverged at every count."""
    try:
        return mean_ci(curve[:, pick_step(-curve if higher else curve)])
    except ValueError:
        return float("nan"), float("nan")


def training_curve(run_dir: str | None) -> dict | None:
    """A trained run's curves from its metrics.jsonl: {"steps": the validated steps,
    "loss": the mean training loss over the steps since the previous validation,
    "val": the validation score there}; None where the run or its log is absent (a run
    evaluated on another machine)."""
    path = None if run_dir is None else Path(run_dir) / "metrics.jsonl"
    if path is None or not path.is_file():
        return None
    steps, loss, val, window = [], [], [], []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except ValueError:
            continue  # a line cut by a kill
        window.append(row["loss"])
        if any(k.startswith("val_") for k in row):
            steps.append(row["step"])
            loss.append(float(np.mean(window)))
            val.append(next(v for k, v in row.items() if k.startswith("val_")))
            window = []
    return {"steps": steps, "loss": loss, "val": val}


def load_entries(run_dirs: list[str], *, baselines: bool = True,
                 baseline_config: Config | None = None, names: list[str] | None = None,
                 unloaded: dict[str, tuple[str, Config]] | None = None,
                 ) -> tuple[str, list[Entry]]:
    """The runs' best checkpoints (named `names`, else by method), and the family's
    baselines (with `baseline_config`, else the first run's config); returns the runs'
    env and the entries. `unloaded` {run: (method, config)}: runs whose evaluation is
    kept already (`evaluate_entries`' kept_parts), entered without their checkpoint."""
    from jmandril import train as train_lib

    twice = sorted(run for run, k in Counter(map(str, run_dirs)).items() if k > 1)
    if twice:
        raise ValueError(f"run directories given more than once: {twice}.")
    unloaded = unloaded or {}
    loaded = [(run, *unloaded[str(run)], None) if str(run) in unloaded
              else (run, *train_lib.load_params(run, "best")) for run in run_dirs]
    envs = sorted({cfg.env for _, _, cfg, _ in loaded})
    if len(envs) > 1:
        raise ValueError(f"the runs are of several environments ({', '.join(envs)}); "
                         "evaluate one environment at a time.")
    cfg0 = baseline_config or (loaded[0][2] if loaded else Config())
    env = envs[0] if envs else cfg0.env
    repeated = Counter(method for _, method, _, _ in loaded)
    # Several runs of one method (seeds, variants) are told apart by their directories.
    if names is not None and (len(names) != len(loaded) or len(set(names)) != len(names)):
        raise ValueError(f"give one distinct name per run, got {names} for {len(loaded)} runs.")
    entries = [Entry(names[j] if names else method if repeated[method] == 1
                     else f"{method}:{run}", method, cfg, params, str(run))
               for j, (run, method, cfg, params) in enumerate(loaded)]
    if baselines:
        entries += [Entry(b, b, cfg0) for b in family_lib.get(env).scoring.baselines]
    if not entries:
        raise ValueError("nothing to evaluate: give run directories or keep the baselines.")
    return env, entries


def evaluate_entries(
    fam: family_lib.Family, entries: list[Entry], *, data_dir: str, demos: list[int],
    seed: int | None = None, eval_limit: int = 0, progress: bool = True,
    cache: str | None = None, kept_parts: str | None = None,
) -> dict:
    """Adapts every entry on each test split's tasks for each number of demos, at the
    step size and step count picked on the validation split, per kind of metric.

    Args:
      seed: the baselines' seed (their Glorot inits); None: each entry's cfg.seed.
      eval_limit: score the first `eval_limit` tasks of each test split (0: all).
      cache: a directory where each entry's finished results are kept and reused (by
        run, config, seed and demos), so an interrupted evaluation resumes. A change to
        jmandril's scoring is not detected: remove the directory after one.
      kept_parts: a second such directory, of finished entries only (NAME.json, with
        the same key), read where `cache` holds none and written as each entry
        finishes: an evaluation then completes entry by entry on different machines.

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
               "data_seed": manifest["seed"], "code_version": code_version(),
               "measured": measured(), "seed": _common_seed(entries, seed)}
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
        edges = _edge_rule(sc, e.cfg)
        if edges["extend"]:  # part of the protocol, so of the cache key
            per["edge_rule"] = edges
        stem = f"{e.name.replace('/', '_')}.json"
        part = None if cache is None else Path(cache) / stem
        far = None if kept_parts is None else Path(kept_parts) / stem
        # An interrupted evaluation resumes method by method: a finished one's cell is
        # reused when it was made from the same run, config, seed and demos.
        done = _finished_part(part, per, s, demos, eval_limit)
        if done is None:
            done = _finished_part(far, per, s, demos, eval_limit)
        if done is not None:
            results["methods"][e.name] = done
            if far is not None and not far.is_file():
                write_json(far, {"key": _cache_key(per, s, demos, eval_limit), "per": done})
            bar.update(len(demos))
            continue
        if e.run is not None and e.params is None:  # entered for its kept part alone
            raise ValueError(f"{far or part} does not hold {e.name}'s evaluation as this one "
                             f"would make it (run, config, seed or demos differ); remove it "
                             f"to train and evaluate {e.name} again.")
        homes = [path for path in (part, far) if path is not None]  # where pieces are kept
        for kind in kinds:
            per["chosen_steps" + _suffix(kind)], per["chosen_lr" + _suffix(kind)] = {}, {}
        for n in demos:
            scored = e  # the entry the test splits adapt, with its (possibly doubled) cap
            if not rates:  # the demos are an input, or nothing adapts: nothing to pick
                picked = {kind: (None, 0) for kind in kinds}
                per["meta_val"][str(n)] = {}
            else:
                picked, curves, cfg_n = _pick_on_validation(
                    sc, e, val, n, rates, edges, homes, per, s, demos, eval_limit, sign)
                if cfg_n != e.cfg:  # the step cap doubled (rule 7): the test splits too
                    scored = dataclasses.replace(e, cfg=cfg_n)
                per["meta_val"][str(n)] = {
                    f"{lr:g}": {kind: _best_mean_ci(c[sc.picks[kind]], sc.higher_is_better)
                                for kind in kinds}
                    | ({"diverged": int(np.asarray(c["diverged"]).any(1).sum())}
                       if "diverged" in c else {})
                    for lr, c in curves.items()}
            for kind in kinds:
                lr, step = picked[kind]
                per["chosen_lr" + _suffix(kind)][str(n)] = lr
                per["chosen_steps" + _suffix(kind)][str(n)] = step
            for j, (split, data) in enumerate(tests.items()):
                per["splits"].setdefault(split, {})[str(n)] = _piece(
                    homes, f"{split}-{n}", per, s, demos, eval_limit,
                    functools.partial(_score_split, sc, scored, data, n, picked, s, j, rates),
                    arrays=False)
            if progress:
                lr, step = picked[kinds[0]]
                first = sc.picks[kinds[0]]
                bar.write(f"  {e.name:>9} {n:>3} demo(s) " +
                          (" " * 20 if lr is None else f"lr={lr:<6g} step={step:<3} ") +
                          "  ".join(f"{sp}: {per['splits'][sp][str(n)][first][0]:6.2f}"
                                    for sp in tests))
            bar.update()
        per["code_version"] = code_version()  # a kept part may come from other code
        curve = training_curve(e.run)
        if curve is not None:  # kept with the results: the run may not travel with them
            per["training"] = curve
        results["methods"][e.name] = per
        for path in (far, part):
            if path is not None:
                write_json(path, {"key": _cache_key(per, s, demos, eval_limit), "per": per})
        for home in homes:
            for piece in home.parent.glob(f"{home.stem}.*.json"):  # the method's pieces
                piece.unlink()
    bar.close()
    results["seconds"] = time.perf_counter() - t0
    return results


def _common_seed(entries: list[Entry], seed: int | None) -> int | None:
    """The seed the results were made with: `seed`, else the entries' own where they
    share one (None where they differ)."""
    if seed is not None:
        return seed
    seeds = {e.cfg.seed for e in entries}
    return seeds.pop() if len(seeds) == 1 else None


def read_kept(path: Path, what: str, remedy: str, *fields: str):
    """The JSON kept at `path`, and the values of `fields` inside it (each a key path
    "a/b"); one-line ValueError naming `what` it should be and the `remedy`."""
    try:
        kept = json.loads(path.read_text())
        values = []
        for field in fields:
            value = kept
            for k in field.split("/"):
                value = value[k]
            values.append(value)
    except (OSError, ValueError, KeyError, TypeError):
        raise ValueError(f"{path} is not {what}; remove it to {remedy}.") from None
    return (kept, *values) if fields else kept


def _finished_part(path: Path | None, per: dict, seed: int, demos: list[int],
                   eval_limit: int) -> dict | None:
    """A finished entry's results kept at `path`, if made with the same key."""
    if path is None or not path.is_file():
        return None
    kept = read_kept(path, "readable JSON", "evaluate that entry again")
    if not isinstance(kept, dict) or kept.get("key") != _cache_key(per, seed, demos,
                                                                     eval_limit):
        return None
    return kept["per"]


def _edge_rule(sc, cfg: Config) -> dict:
    """How far validation extends a pick at a grid's edge: {"extend": rate extensions
    per side, "factor": EDGE_FACTOR}, plus, where the config sets its own (protocol v2),
    "grid": "half-decade" (`tuning.next_rate`) and "steps": the step cap's doublings."""
    if cfg.rate_extensions < 0 and not cfg.step_extensions:
        return {"extend": sc.extend_edges, "factor": EDGE_FACTOR}  # v1's, as kept
    return {"extend": max(cfg.rate_extensions, 0), "factor": EDGE_FACTOR,
            "grid": "half-decade", "steps": cfg.step_extensions,
            "exclude_diverged": cfg.exclude_diverged}


def _pick_on_validation(sc, e: Entry, val, n: int, rates: list, edges: dict, homes,
                        per: dict, seed: int, demos: list[int], eval_limit: int,
                        sign: float) -> tuple[dict, dict, Config]:
    """Validates `rates` at n demos, extends at the edges (rule 7: in rate, then, while a
    kind's pick is at the step cap, with the cap doubled) and picks per kind.

    Returns ({kind: (rate, step count)}, the curves picked from, the config whose step
    cap they were made with); records each pick in per["picks"] and the rates validated
    in per["rates_validated"]."""
    kinds = list(sc.picks)
    exclude = e.cfg.exclude_diverged
    cfg, doublings, rates = e.cfg, 0, list(rates)
    # Each step size's adaptation state, kept across the cap's doublings so that a
    # doubled cap continues from the last one's steps (bitwise the same scores). Only
    # where the cap may double: the states hold every task's parameters for every rate
    # (Houses v2: 24 environments x 3.2M parameters and their momentum, per rate).
    states: dict[float, dict] | None = {} if edges.get("steps", 0) > 0 else None
    while True:
        # Only the picking metrics are needed on validation, at the family's step
        # counts (None: every step).
        grid = sc.score_grid(e.method, cfg)
        cap = sc.step_cap(e.method, cfg)

        def validate_at(lr, cfg=cfg, grid=grid, suffix=f"-cap{cap}" if doublings else ""):
            return _validate(sc, dataclasses.replace(e, cfg=cfg), val, n, grid, homes, per,
                             seed, demos, eval_limit, lr, suffix=suffix,
                             resume=None if states is None else states.setdefault(lr, {}))

        curves = {lr: validate_at(lr) for lr in rates}
        if edges["extend"]:
            curves = _extend_at_edges(curves, validate_at, sc, sign, kinds, edges["extend"],
                                      exclude, half_decade="grid" in edges)
        eligible = _eligible(curves, exclude)
        picked = {}
        for kind in kinds:
            lr, j = pick_rate_and_step(
                {lr: sign * curves[lr][sc.picks[kind]] for lr in eligible})
            picked[kind] = (lr, j if grid is None else grid[j])
        at_cap = any(step == cap for _, step in picked.values())
        if not at_cap or doublings >= edges.get("steps", 0):
            break
        doublings += 1
        cfg, rates = sc.with_step_cap(e.method, cfg, 2 * cap), list(curves)
    if edges["extend"]:
        per.setdefault("rates_validated", {})[str(n)] = list(curves)
    tried = sorted(curves)
    for kind in kinds:
        lr, step = picked[kind]
        rate_edge = len(tried) > 1 and lr in (tried[0], tried[-1])
        per.setdefault("picks", []).append({
            "demos": n, "metric": sc.picks[kind], "lr": lr, "steps": step,
            "lrs_tried": tried, "steps_cap": cap,
            "at_limit": bool((rate_edge and edges["extend"] > 0) or (
                step == cap and doublings >= edges.get("steps", 0) > 0))})
    return picked, curves, cfg


def _validate(sc, e: Entry, val, n: int, grid, homes, per: dict, seed: int,
              demos: list[int], eval_limit: int, lr: float, suffix: str = "",
              resume: dict | None = None) -> dict:
    """One step size's validation curves (kept as a piece: see `_piece`); `resume`, the
    adaptation's state from a smaller step cap (`Scoring.adapt`)."""
    return _piece(homes, f"val-{n}-{lr!r}{suffix}", per, seed, demos, eval_limit,
                  functools.partial(
        sc.adapt, e.method, e.cfg, e.params, val, num_demos=n, lr=lr, seed=seed,
        split_index=-1, test_only=True, resume=resume,
        **({} if grid is None else {"score_steps": grid})))


def _piece(homes: list[Path], name: str, per: dict, seed: int, demos: list[int],
           eval_limit: int, compute, arrays: bool = True):
    """`compute()`, kept beside the method's part (each of `homes`, the local cache and
    the kept parts) as PART.NAME.json until the method is done, so that an evaluation
    interrupted within a method (a validation step size, a test split) resumes there,
    on this machine or another. arrays: the value is {key: array} (dtypes kept exactly);
    otherwise it is JSON already (a split's cell)."""
    key = _cache_key(per, seed, demos, eval_limit)
    paths = [home.with_name(f"{home.stem}.{name}.json") for home in homes]
    for path in paths:
        if not path.is_file():
            continue
        kept = read_kept(path, "readable JSON", "compute that piece again")
        if isinstance(kept, dict) and kept.get("key") == key:
            if not arrays:
                value = kept["value"]
            else:
                value = {k: np.asarray(v, dtype=kept["dtypes"][k])
                         for k, v in kept["value"].items()}
            for other in paths:  # found elsewhere: kept here too
                if not other.is_file():
                    write_json(other, kept)
            return value
    value = compute()
    if arrays:
        value = {k: np.asarray(v) for k, v in value.items()}
        kept = {"key": key, "value": {k: v.tolist() for k, v in value.items()},
                "dtypes": {k: v.dtype.str for k, v in value.items()}}
    else:
        value = json.loads(json.dumps(value))
        kept = {"key": key, "value": value}
    for path in paths:
        write_json(path, kept)
    return value


def _cache_key(per: dict, seed: int, demos: list[int], eval_limit: int) -> dict:
    key = {"run": per["run"], "method": per["method"], "config": per["config"], "seed": seed,
           "demos": list(demos), "eval_limit": eval_limit}
    if "edge_rule" in per:
        key["edge_rule"] = per["edge_rule"]
    return json.loads(json.dumps(key))


EDGE_FACTOR = 3.0  # how far beyond a grid's edge `Scoring.extend_edges` tries the next rate


def _extend_at_edges(curves: dict, validate_at, sc, sign: float, kinds: list[str],
                     limit: int, exclude: bool = True, half_decade: bool = False) -> dict:
    """Validation curves {step size: curves} widened where a pick lies at an edge.

    While the step size picked by one of `kinds`' metrics is the smallest or the
    largest tried, the next one below or above it is validated too (EDGE_FACTOR away,
    or with `half_decade` the next point of 1e-4, 3e-4, 1e-3, ...), at most `limit`
    times per side. Validation alone decides: a grid fixed in advance whose edge a
    method's best rate sits on does not cap that method. The result keeps ascending
    order where the grid was ascending (ties go to the smaller rate).
    """
    from jmandril.tuning import next_rate

    ascending = list(curves) == sorted(curves)
    widened = {"low": 0, "high": 0}
    while True:
        sides = []
        for kind in kinds:
            lr, _ = pick_rate_and_step({r: sign * curves[r][sc.picks[kind]]
                                        for r in _eligible(curves, exclude)})
            side = "low" if lr == min(curves) else "high" if lr == max(curves) else None
            if side is not None and widened[side] < limit:
                sides.append((side, lr))
        if not sides:
            return dict(sorted(curves.items())) if ascending else curves
        side, lr = sides[0]
        widened[side] += 1
        if half_decade:
            nxt = next_rate(lr, side)
        else:
            nxt = lr / EDGE_FACTOR if side == "low" else lr * EDGE_FACTOR
        curves[nxt] = validate_at(nxt)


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
        if sc.full_curves is True or e.method in (sc.full_curves or ()):
            # every step, for the curves; columns read off it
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
    for kind, pick in picked.items():  # tasks whose adaptation hit a non-finite step
        if "diverged" in columns[pick]:
            cell["diverged" + _suffix(kind)] = int(np.asarray(columns[pick]["diverged"]).sum())
    cell.update({f"tasks_{k}": np.asarray(v).tolist() for k, v in at.items()})
    first = next(iter(picked.values()))[0]
    prior = columns[first, 0]  # step 0: the unadapted net, the same at every step size
    cell.update({f"prior_{k}": mean_ci(prior[k]) for k in sc.metrics})
    if curve is not None:
        cell.update({f"curve_{k}": v for k, v in curve.items()})
    return cell


def pool_seeds(per_seed: list[dict], *, rename: dict[str, str] | None = None,
               out: str | None = None) -> dict:
    """Pools per-seed results (`evaluate_runs`, one per training seed, the same tasks)
    into one results dict of the same layout: each cell's metric is [mean over seeds
    and tasks, half-width of its 95% CI] with `ci_<metric>` [low, high] (`interval`),
    `per_seed_<metric>` (each seed's mean), `tasks_<metric>` [S][N], `tail_<metric>`
    (the share of seed-task pairs whose score is worse than the zero reward's on that
    task, where the family has a zero reference), and the picks per seed. `rename`
    maps run names to table names. Writes OUT/results.json/csv with `out`."""
    if not per_seed:
        raise ValueError("no per-seed results to pool.")
    first = per_seed[0]
    for r in per_seed[1:]:
        for key in ("env", "demos", "data_seed"):
            if r.get(key) != first.get(key):
                raise ValueError(f"per-seed results differ in {key}: {first.get(key)!r} vs "
                                 f"{r.get(key)!r}; pool results of one evaluation only.")
        if set(r["methods"]) != set(first["methods"]):  # the order a file keeps may differ
            raise ValueError("per-seed results hold different methods: "
                             f"{list(first['methods'])} vs {list(r['methods'])}.")
    rename = rename or {}
    keep = ("env", "demos", "data", "data_seed", "code_version", "measured", "references",
            "reference_tasks", "groups")
    pooled = {k: first[k] for k in keep if k in first}
    pooled["seeds"] = [r.get("seed") for r in per_seed]
    pooled["seconds_per_seed"] = [r.get("seconds") for r in per_seed]
    # Seeds completed in parts may come from other code versions and machines.
    pooled["code_versions"] = [r.get("code_version") for r in per_seed]
    pooled["measured_per_seed"] = [r.get("measured", {}) for r in per_seed]
    pooled["runs"] = [r.get("runs") for r in per_seed]
    pooled["methods"] = {}
    for name in first["methods"]:
        pers = [r["methods"][name] for r in per_seed]
        per = {"method": pers[0]["method"], "runs": [p["run"] for p in pers],
               "config": pers[0]["config"], "rates_tried": pers[0]["rates_tried"],
               "splits": {}, "meta_val": [p.get("meta_val", {}) for p in pers]}
        for key in pers[0]:
            if key.startswith(("chosen_steps", "chosen_lr")):
                per[key] = {n: [p[key][n] for p in pers] for n in pers[0][key]}
        seeds = [r.get("seed") for r in per_seed]
        if any("picks" in p for p in pers):
            per["picks"] = [{"seed": s, **pick} for s, p in zip(seeds, pers, strict=True)
                            for pick in p.get("picks", [])]
        if any("training" in p for p in pers):
            per["training"] = [{"seed": s, **p["training"]}
                               for s, p in zip(seeds, pers, strict=True) if "training" in p]
        for split, cells in pers[0]["splits"].items():
            per["splits"][split] = {
                n: _pool_cell([p["splits"][split][n] for p in pers],
                              first["reference_tasks"].get(split, {}))
                for n in cells}
        pooled["methods"][rename.get(name, name)] = per
    if out is not None:
        write_json(Path(out) / "results.json", pooled)
        write_text(Path(out) / "results.csv", to_csv(pooled))
    return pooled


def _zero_key(metric: str) -> str | None:
    """The zero reward's reference key of a SpriteWorld-style metric "evd_<env>_<kind>"."""
    parts = metric.split("_")
    if len(parts) != 3 or parts[0] != "evd":
        return None
    return f"zero_{parts[1]}" + ("_soft" if parts[2] == "soft" else "")


def _pool_cell(cells: list[dict], refs: dict) -> dict:
    out = {}
    for key in cells[0]:
        if not key.startswith("tasks_"):
            continue
        metric = key[len("tasks_"):]
        tasks = np.asarray([c[key] for c in cells], np.float64)  # [S, N]
        mean, low, high = interval(tasks)
        out[metric] = [mean, (high - low) / 2]
        out[f"ci_{metric}"] = [low, high]
        out[f"per_seed_{metric}"] = tasks.mean(1).tolist()
        out[key] = tasks.tolist()
        zero = _zero_key(metric)
        if zero in refs:
            out[f"tail_{metric}"] = float((tasks > np.asarray(refs[zero])[None]).mean())
        if f"prior_{metric}" in cells[0]:
            out[f"prior_{metric}"] = [float(np.mean([c[f"prior_{metric}"][0] for c in cells])),
                                      float("nan")]
    for key in cells[0]:
        if key.startswith("diverged"):
            out[key] = int(sum(c[key] for c in cells))
    return out


def to_csv(results: dict) -> str:
    """One row per method, split, demo count and metric: mean, the 95% CI's half-width,
    low and high ends, and (pooled results) each seed's mean, ';'-separated."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "split", "demos", "metric", "mean", "ci95", "ci_low", "ci_high",
                "per_seed"])
    for name, per in results["methods"].items():
        for split, cells in per["splits"].items():
            for n, metrics in cells.items():
                for metric, v in metrics.items():
                    if not (isinstance(v, (list, tuple)) and len(v) == 2) or metric.startswith(
                            ("tasks_", "prior_", "curve_", "ci_", "per_seed_")):
                        continue
                    low, high = metrics.get(f"ci_{metric}", (v[0] - v[1], v[0] + v[1]))
                    seeds = ";".join(f"{x:.4f}" for x in metrics.get(f"per_seed_{metric}", []))
                    w.writerow([name, split, n, metric, f"{v[0]:.4f}", f"{v[1]:.4f}",
                                f"{low:.4f}", f"{high:.4f}", seeds])
    for split, refs in results["references"].items():
        for k, (mean, ci) in refs.items():
            w.writerow([f"reference:{k}", split, "", "", f"{mean:.4f}", f"{ci:.4f}",
                        f"{mean - ci:.4f}", f"{mean + ci:.4f}", ""])
    return buf.getvalue()


def evaluate_runs(
    run_dirs: list[str], *, data_dir: str, out: str, demos: list[int] | None = None,
    baselines: bool = True, baseline_config: Config | None = None,
    adapt_lrs: list[float] | None = None, scratch_lrs: list[float] | None = None,
    seed: int | None = None, eval_limit: int = 0, progress: bool = True,
    names: list[str] | None = None, only: list[str] | None = None,
    kept_parts: str | None = None, unloaded: dict[str, tuple[str, Config]] | None = None,
) -> dict:
    """Evaluates runs of one environment beside its baselines; writes OUT/results.json
    and OUT/results.csv, and returns the results.

    Args:
      demos: demo counts (default: the family's `default_demos`, else the most each
        task offers: for Houses its 5).
      adapt_lrs, scratch_lrs: step-size grids that replace the configs' (None: keep).
      only: evaluate these entries (by name) alone, a part of the evaluation, and
        write no results files; each finished entry is kept in OUT/parts (and in
        `kept_parts`), where a later call that evaluates them all finds it.
      kept_parts: see `evaluate_entries`; unloaded: see `load_entries`.
    """
    for name, rates in (("adapt_lrs", adapt_lrs), ("scratch_lrs", scratch_lrs)):
        if rates is not None and (not rates or config_lib.bad_step_sizes(rates)):
            raise ValueError(f"{name} must be distinct step sizes > 0, got {rates}.")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a directory for the results.")
    env, entries = load_entries(run_dirs, baselines=baselines, baseline_config=baseline_config,
                                names=names, unloaded=unloaded)
    grids = {k: tuple(v) for k, v in (("adapt_lrs", adapt_lrs), ("scratch_lrs", scratch_lrs))
             if v is not None}
    if grids:
        entries = [dataclasses.replace(e, cfg=e.cfg.replace(**grids)) for e in entries]
    if only is not None:
        unknown = sorted(set(only) - {e.name for e in entries})
        if unknown or not only:
            raise ValueError(f"nothing to evaluate by the name(s) {unknown or only}; the "
                             f"entries are {', '.join(e.name for e in entries)}.")
        entries = [e for e in entries if e.name in only]
    fam = family_lib.get(env)
    try:
        fam.read_manifest(data_dir)
    except DataError as err:
        raise DataError(f"these are {env} runs; {err}") from err
    # Every split it reads is checked in full before any work, so a damaged one stops
    # the evaluation before anything is computed or cached.
    fam.check_data(data_dir, (fam.scoring.val_split, *fam.scoring.test_splits))
    if demos is None:
        demos = list(fam.scoring.default_demos) or [fam.scoring.max_demos(
            fam.scoring.load(data_dir, fam.scoring.val_split, entries[0].cfg, 0))]
    results = evaluate_entries(fam, entries, data_dir=data_dir, demos=demos, seed=seed,
                               eval_limit=eval_limit, progress=progress,
                               cache=str(out / "parts"), kept_parts=kept_parts)
    results["runs"] = [str(r) for r in run_dirs]
    if only is not None:  # a part: results files are for whole evaluations
        return results
    write_json(out / "results.json", results)
    write_text(out / "results.csv", to_csv(results))
    return results


def check_cell(results: dict, name: str, n: int, *, data_dir: str,
               eval_limit: int = 0) -> dict[str, dict[str, bool]]:
    """Recomputes one kept cell of one seed's results (a trained run `name`, `n` demos,
    every test split) from its run's best checkpoint at the kept picks, as
    `evaluate_entries` scored it, and compares every per-task score with the kept one.
    Returns {split: {metric: whether they are bitwise equal}}; a golden check that the
    code at hand still makes the kept numbers."""
    from jmandril import train as train_lib

    per = results.get("methods", {}).get(name)
    if not isinstance(per, dict) or not per.get("run"):
        raise ValueError(f"no trained run named {name!r} in these results; the runs are "
                         + ", ".join(k for k, v in results.get("methods", {}).items()
                                     if v.get("run")) + ".")
    if str(n) not in per.get("chosen_lr", {}):
        raise ValueError(f"{name} was not evaluated at {n} demos; it was at "
                         f"{', '.join(per.get('chosen_lr', {}))}.")
    method, cfg, params = train_lib.load_params(per["run"], "best")
    fam = family_lib.get(cfg.env)
    sc = fam.scoring
    kinds = list(dict.fromkeys(sc.metric_kind[m] for m in sc.metrics))
    picked = {kind: (per["chosen_lr" + _suffix(kind)][str(n)],
                     per["chosen_steps" + _suffix(kind)][str(n)]) for kind in kinds}
    caps = [p["steps_cap"] for p in per.get("picks", []) if p.get("demos") == n]
    if caps:  # the cap the picks were made under (rule 7 may have doubled it)
        cfg = sc.with_step_cap(method, cfg, max(caps))
    entry = Entry(name, method, cfg, params, per["run"])
    seed = results.get("seed", cfg.seed)
    out = {}
    for j, split in enumerate(sc.test_splits):
        data = sc.load(data_dir, split, cfg, eval_limit)
        cell = _score_split(sc, entry, data, n, picked, seed, j, per.get("rates_tried", []))
        kept = per["splits"][split][str(n)]
        out[split] = {m: json.dumps(cell[f"tasks_{m}"]) == json.dumps(kept[f"tasks_{m}"])
                      for m in sc.metrics}
    return out
