"""Reproduces the Houses (SUNCG stand-in) experiment, Table 5's layout, in one command.

  .venv/bin/python experiments/houses/reproduce.py   # houses_cpu config, cpu data preset
  .venv/bin/python experiments/houses/reproduce.py --small   # a smoke run, minutes
  .venv/bin/python experiments/houses/reproduce.py --config houses_paper --preset paper \
      --data data/houses --out runs/houses-paper --eval-envs 0        # on a GPU

`experiment.reproduce` trains MandRIL and pre-trained IRL at each seed (OUT/seedN/, resumed
if interrupted) and evaluates every method on each held-out environment's 5 demos
(TEST: new tasks and starts in the training houses; UNSEEN HOUSES), each IRL method at
the step count picked on the validation environments; each seed's results are kept in
OUT/seedN/eval/, so a rerun picks up where it stopped. This main writes
OUT/results.{json,csv,md}, OUT/houses_success.png and OUT/houses_adaptation.png.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from jmandril import config as config_lib
from jmandril import experiment, report
from jmandril.envs.houses import dataset
from jmandril.envs.houses import methods as M
from jmandril.io import atomic_path, check_output, enable_compile_cache, write_json, write_text

PAPER = {  # Table 5 (appendix D): success %, TEST / UNSEEN HOUSES x PICK / NAV / TOTAL
    "dagger": (1.0, 12.8, 7.5, 7.4, 15.5, 11.8),
    "mandril": (52.3, 90.7, 77.3, 56.3, 91.0, 82.6),
}


# --small: the small preset's 4 validation environments, and a short training.
SMALL = {"val_tasks": 4, "meta_steps": 20, "eval_every": 10, "checkpoint_every": 10}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default="houses_cpu")
    p.add_argument("--preset", default="cpu", help="data preset generated if --data is missing")
    p.add_argument("--data", default="data/houses-cpu")
    p.add_argument("--out", default="runs/houses-cpu")
    p.add_argument("--seeds", default=None,
                   help="comma-separated training seeds (default: the config's `seeds`)")
    p.add_argument("--eval-envs", type=int, default=0,
                   help="evaluate the first N environments of each split (0: all, the default)")
    p.add_argument("--json", default=None, metavar="FILE.json",
                   help="also write the machine-readable headline there "
                        "(e.g. docs/results/houses.json)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--page", default=None, metavar="PAGE.md",
                   help="also write a results page there (e.g. docs/results/houses.md), "
                        "with the plots beside it")
    p.add_argument("--keep", default="", metavar="DIR",
                   help="keep each evaluated seed's results in DIR and reuse those found "
                        "there (e.g. docs/results/houses-seeds), so that the seeds can be "
                        "completed in parts on different machines")
    p.add_argument("--only", default=None, metavar="METHODS",
                   help="with --keep: evaluate only these comma-separated methods (e.g. "
                        "bc,dagger, which need no training) at each seed not yet kept, and "
                        "keep them in KEEP/seedN-parts; a later run without --only reuses "
                        "them. Writes no page")
    p.add_argument("--small", action="store_true",
                   help="a smoke run: the small preset (data/houses-small, runs/houses-small) "
                        "and 20 meta-steps")
    args = p.parse_args(argv)
    enable_compile_cache()  # a resumed or repeated run loads what this one compiles
    t0 = time.perf_counter()
    overrides = config_lib.parse_overrides(args.set)
    if args.small:
        args.preset, args.data, args.out = "small", "data/houses-small", "runs/houses-small"
        overrides = {**SMALL, **overrides}
    try:  # every output is checked before hours of work, not after
        check_output(args.out, "dir")
        for flag, path in (("--page", args.page), ("--json", args.json)):
            if path:
                check_output(path, "file", flag)
        if args.keep:
            check_output(args.keep, "dir", "--keep")
        elif args.only is not None:
            raise ValueError("--only keeps its part of each seed in --keep DIR; give --keep.")
        only = None if args.only is None else [m for m in args.only.split(",") if m]
        if only is not None and (not only or set(only) - set(M.METHODS)):
            raise ValueError(f"--only takes methods among {', '.join(M.METHODS)}, got "
                             f"{args.only!r}.")
    except (ValueError, PermissionError) as err:
        raise SystemExit(f"houses reproduce: error: {err}") from None
    cfg = config_lib.load(args.config, **overrides)
    if cfg.env != "houses":
        raise SystemExit(f"config {args.config!r} is not a Houses config (env {cfg.env!r}).")
    if not (Path(args.data) / "manifest.json").is_file():
        print(f"generating the {args.preset} Houses data set into {args.data}")
        dataset.generate(args.data, seed=0, preset=args.preset)
    out = Path(args.out)
    seeds = (list(cfg.seeds or (cfg.seed,)) if args.seeds is None
             else [int(s) for s in args.seeds.split(",")])
    try:
        per_seed = experiment.reproduce(args.config, data_dir=args.data, out=str(out),
                                      seeds=seeds, eval_limit=args.eval_envs,
                                      overrides=overrides, keep=args.keep or None,
                                      only=only)
    except (ValueError, PermissionError) as err:  # a kept file of another protocol, ...
        raise SystemExit(f"houses reproduce: error: {err}") from None
    if args.only is not None:
        print(f"{args.only} evaluated at the seeds not yet kept, and kept in "
              f"{args.keep}/seedN-parts; run without --only to complete the seeds "
              f"(houses reproduce took {time.perf_counter() - t0:.0f} s)")
        return 0
    seeds = [r["seed"] for r in per_seed]  # with --keep: every seed that is in
    shown = list(M.METHODS) + ["expert", "zero_reward"]
    tab = report.houses_table(per_seed, shown)
    md = report.houses_markdown(tab)
    report.plot_houses({m: tab[m] for m in M.METHODS}, out / "houses_success.png",
                       foot=report.footer(per_seed))
    report.plot_houses_curves(per_seed, out / "houses_adaptation.png")
    curves = report.houses_curves(per_seed)
    paired = report.houses_paired(per_seed, list(M.METHODS))
    headline = report.houses_json(per_seed, tab, paired, curves)
    chosen = _picked(per_seed, "chosen_steps")
    rates = {seed: {m: f"{lr:.3g}" for m, lr in by.items()}
             for seed, by in _picked(per_seed, "chosen_lr").items()}
    seconds = time.perf_counter() - t0
    write_json(out / "results.json", {
        "config": cfg.to_json(), "config_name": args.config, "data": str(Path(args.data)),
        "data_manifest": dataset.read_manifest(args.data), "seeds": seeds,
        "eval_envs": {s: len(per_seed[0]["reference_tasks"][s]["expert"])
                      for s in report.HOUSES_SPLITS},
        "table": tab, "paired": paired, "headline": headline, "chosen_steps": chosen,
        "chosen_lr": _picked(per_seed, "chosen_lr"),
        "success_by_adaptation_step": curves,
        "paper": {m: dict(zip([f"{s}/{g}" for s in report.HOUSES_SPLITS
                               for g in report.GROUPS], v, strict=True))
                  for m, v in PAPER.items()},
        "seconds": seconds, "command": " ".join(sys.argv)})
    write_text(out / "results.csv", report.houses_csv(tab))
    write_text(out / "results.md", md)
    print(md)
    for seed, steps in chosen.items():
        print(f"seed {seed}: chosen on validation, steps {steps}, rates {rates[seed]}")
    print("TOTAL success (%) after 0/1/2/3/5/10/20 adaptation steps:")
    for m, by_split in curves.items():
        print(f"  {report.HOUSES_NAMES[m]:>16}: " + "; ".join(
            f"{report.HOUSES_SPLITS[s]} " + " ".join(f"{v:.0f}" for v in c.values())
            for s, c in by_split.items()))
    print("paper (Table 5): MandRIL", PAPER["mandril"], "DAgger", PAPER["dagger"])
    for m, by_split in paired.items():
        print(f"  MandRIL minus {report.HOUSES_NAMES[m]}: " + "; ".join(
            f"{report.HOUSES_SPLITS[s]} {_diff(v)}" for s, v in by_split.items()))
    command = " ".join([".venv/bin/python experiments/houses/reproduce.py",
                        *(sys.argv[1:] if argv is None else argv)])
    if args.json:
        write_json(args.json, headline)
        print(f"wrote {args.json}")
    if args.page:
        _write_page(Path(args.page), per_seed, md, curves, (chosen, rates), paired, out,
                    command,
                    every_env=args.eval_envs == 0, planned=list(cfg.seeds or (cfg.seed,)))
        print(f"wrote {args.page}")
    print(f"houses reproduce took {seconds:.0f} s")
    return 0


def _picked(per_seed: list[dict], key: str) -> dict:
    """{seed: {method: its pick}} of `key` ("chosen_steps" / "chosen_lr") for every
    method that picks (one demo count in Houses)."""
    return {str(r["seed"]): {m: next(iter(per[key].values()))
                             for m, per in r["methods"].items() if per["rates_tried"]}
            for r in per_seed}


def _diff(v: dict) -> str:
    return f"{v['diff_mean']:+.1f} [{v['ci_low']:+.1f}, {v['ci_high']:+.1f}]"


def _picks_table(steps: dict, rates: dict) -> str:
    """A markdown table: a row per method, a column per seed, "rate, steps" in each."""
    seeds = list(steps)
    rows = [f"| method | {' | '.join(f'seed {s}' for s in seeds)} |",
            "|---" * (len(seeds) + 1) + "|"]
    for m in M.METHODS:
        rows.append(f"| {report.HOUSES_NAMES[m]} | " + " | ".join(
            f"{rates[s][m]}, {steps[s][m]} steps" for s in seeds) + " |")
    return "\n".join(rows)


def _write_page(page: Path, per_seed, md: str, curves: dict, chosen: tuple[dict, dict],
                paired: dict, out: Path, command: str, every_env: bool,
                planned: list[int]) -> None:
    """The results page: its command, when and where, the table, the curves, the plots.
    chosen: ({seed: {method: steps}}, {seed: {method: rate}})."""
    page.parent.mkdir(parents=True, exist_ok=True)
    measured = report.measured_text({
        "seeds": [r["seed"] for r in per_seed], "measured": per_seed[0].get("measured", {}),
        "code_version": per_seed[0].get("code_version"),
        "measured_per_seed": [r.get("measured", {}) for r in per_seed],
        "code_versions": [r.get("code_version") for r in per_seed]})
    envs = {s: len(per_seed[0]["reference_tasks"][s]["expert"]) for s in report.HOUSES_SPLITS}
    rows = ["| after steps | " + " | ".join(map(str, (0, 1, 2, 3, 5, 10, 20))) + " |",
            "|---" * 8 + "|"]
    for m, by_split in curves.items():
        cells = [" / ".join(f"{by_split[s][k]:.0f}" if k in by_split[s] else "" for s in
                            report.HOUSES_SPLITS) for k in (0, 1, 2, 3, 5, 10, 20)]
        rows.append(f"| {report.HOUSES_NAMES[m]}, TEST / UNSEEN | " + " | ".join(cells) + " |")
    paper = "\n".join(f"| *paper, {report.HOUSES_NAMES[m].split(' (')[0]} (Table 5, SUNCG)* | "
                      + " | ".join(f"*{v}*" for v in vals) + " |" for m, vals in PAPER.items())
    pair_rows = ["| method | " + " | ".join(report.HOUSES_SPLITS.values()) + " |",
                 "|---" * (1 + len(report.HOUSES_SPLITS)) + "|"]
    for m, by_split in paired.items():
        pair_rows.append(f"| {report.HOUSES_NAMES[m]} | " + " | ".join(
            _diff(by_split[s]) if s in by_split else "–" for s in report.HOUSES_SPLITS) + " |")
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

{_picks_table(*chosen)}
"""
    write_text(page, text)


if __name__ == "__main__":
    sys.exit(main())
