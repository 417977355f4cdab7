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
from jmandril.io import check_output, enable_compile_cache, write_json, write_text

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
    p.add_argument("--versus", default="", metavar="EARLIER.json",
                   help="with --page: an earlier protocol's headline JSON (v1's "
                        "docs/results/houses.json), given beside these results in one table")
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
        earlier = None
        if args.versus:
            if not args.page:
                raise ValueError("--versus puts a table on the results page: give --page too.")
            try:
                earlier = report.read_headline(
                    args.versus, check=lambda h: report.houses_versus(h, h))
            except ValueError as err:
                raise ValueError(f"--versus {err}") from None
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
    report.plot_houses_training(per_seed, out / "houses_training.png")
    curves = report.houses_curves(per_seed)
    paired = report.houses_paired(per_seed, list(M.METHODS))
    headline = report.houses_json(per_seed, tab, paired, curves)
    chosen = report.houses_picked(per_seed, "chosen_steps")
    rates = {seed: {m: f"{lr:.3g}" for m, lr in by.items()}
             for seed, by in report.houses_picked(per_seed, "chosen_lr").items()}
    seconds = time.perf_counter() - t0
    write_json(out / "results.json", {
        "config": cfg.to_json(), "config_name": args.config, "data": str(Path(args.data)),
        "data_manifest": dataset.read_manifest(args.data), "seeds": seeds,
        "eval_envs": {s: len(per_seed[0]["reference_tasks"][s]["expert"])
                      for s in report.HOUSES_SPLITS},
        "table": tab, "paired": paired, "headline": headline, "chosen_steps": chosen,
        "chosen_lr": report.houses_picked(per_seed, "chosen_lr"),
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
            f"{report.HOUSES_SPLITS[s]} {report.houses_diff(v)}" for s, v in by_split.items()))
    command = " ".join([".venv/bin/python experiments/houses/reproduce.py",
                        *(sys.argv[1:] if argv is None else argv)])
    if args.json:
        write_json(args.json, headline)
        print(f"wrote {args.json}")
    if args.page:
        report.write_houses_page(Path(args.page), per_seed, md, curves, (chosen, rates),
                                 paired, out, command, every_env=args.eval_envs == 0,
                                 planned=list(cfg.seeds or (cfg.seed,)), paper=PAPER,
                                 versus=None if earlier is None else (
                                     Path(args.versus).name, earlier, headline))
        print(f"wrote {args.page}")
    print(f"houses reproduce took {seconds:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
