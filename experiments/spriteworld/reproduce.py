"""`make reproduce`: the whole SpriteWorld experiment at the config's pre-registered seeds.

data (if missing) -> at every seed train MandRIL with the config's D_tr and with the
other form (sampled demos <-> exact expert visitations), pre-training, and the two
conditional baselines (their outer rate tuned on meta-val at the first seed); finished
runs are skipped, interrupted ones resumed -> evaluate every run and learning from
scratch on both meta-test splits for each number of demos (each seed's results cached
in OUT/seedN/eval) -> pool the seeds (bootstrap over seeds and tasks) into
OUT/eval-all/results.json/csv, EVD plots, and the tables. Prints the time it took.
`--seeds 0` runs one seed; the `paper` config runs unchanged on a GPU.

With `--keep DIR` each evaluated seed's results (and the first seed's tuning picks) are
also kept in DIR, and a seed already there is reused, not recomputed: the three seeds,
about six hours here, can be completed in parts on different machines (`make reproduce`
keeps them in docs/results/spriteworld-seeds). `--page` writes the results page from
every seed of the config that is in, saying which are still missing.
"""

import argparse
import sys
import time
from pathlib import Path

from jmandril import config, evaluate, experiment, report
from jmandril.envs.spriteworld import dataset
from jmandril.envs.spriteworld.methods import (
    ablation_specs,
    headline_names,
    is_conditional,
    run_specs,
    tuning_grids,
)
from jmandril.io import check_output, enable_compile_cache, write_json, write_text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--out", default="runs/spriteworld-cpu")
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--demos", default="1,2,3,5,10,20")
    parser.add_argument("--seeds", default="",
                        help="comma-separated training seeds (default: the config's seeds)")
    parser.add_argument("--train-only", action="store_true",
                        help="train every run, evaluate nothing")
    parser.add_argument("--tune-only", action="store_true",
                        help="run the first seed's tuning (protocol v2 rule 3) alone, keeping "
                             "its records in KEEP/tuning")
    parser.add_argument("--only", default="",
                        help="with --tune-only: comma-separated run names to tune (default: "
                             "every run with a grid); with --train-only: the runs to train "
                             "(their tuning first), at --seeds")
    parser.add_argument("--pack", action="store_true",
                        help="pack every unfinished run under --out, and every finished one "
                             "past tuning's first rung, into KEEP/carried, for a later run "
                             "on another machine to resume (stop the training first)")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config key (use a fresh --out)")
    parser.add_argument("--keep", default="", metavar="DIR",
                        help="keep each evaluated seed's results in DIR and reuse those "
                             "found there (e.g. docs/results/spriteworld-seeds)")
    parser.add_argument("--page", default="", metavar="PAGE.md",
                        help="also write the results page (and its JSON) there, from "
                             "every seed in (e.g. docs/results/spriteworld.md)")
    parser.add_argument("--ablation", default="", metavar="NAME",
                        help="with --keep: run an ablation of docs/ablations.md at the first "
                             "seed (d_test: the paper's MandRIL, D_test sampled demos, with "
                             "mandril_demos' tuned pick) and print it beside the run it "
                             "ablates")
    parser.add_argument("--check-cell", default="", metavar="RUN:DEMOS",
                        help="with --keep: recompute that cell of the first seed's kept "
                             "results (a trained run at a demo count, every test split) from "
                             "its checkpoint and check it bitwise; exit 1 where it differs")
    parser.add_argument("--versus", default="", metavar="EARLIER.json",
                        help="with --page: an earlier protocol's headline JSON (v1's "
                             "docs/results/spriteworld.json), given beside these results "
                             "in one table")
    args = parser.parse_args(argv)
    enable_compile_cache()  # a resumed or repeated run loads what this one compiles
    try:
        return _run(args)
    except (ValueError, PermissionError) as err:  # DataError is a ValueError
        raise SystemExit(f"spriteworld reproduce: error: {err}") from None


# `make reproduce-v2`'s --keep, --page, --versus and --config.
V2_MADE = ("docs/results/spriteworld-seeds/v2", "docs/results/spriteworld-v2.md",
           "docs/results/spriteworld.json", "cpu_v2")


def _conditional_runs(results: dict) -> list[str]:
    """A seed's conditional runs that were evaluated (their tuned outer rates) and are on
    this machine, for the reward pictures beside MandRIL's."""
    return [m["run"] for m in results["methods"].values()
            if is_conditional(m["method"]) and (Path(m["run"]) / "summary.json").is_file()]


def _ablation(args, demos: list[int], overrides: dict) -> int:
    """`--ablation NAME`: train and evaluate it at the first seed, then print its hard
    EVD beside the run it ablates (that seed's kept results), paired task by task."""
    spec, like = ablation_specs()[args.ablation]
    results, against = experiment.ablate(args.config, spec, like, data_dir=args.data,
                                         out=args.out, keep=args.keep, demos=demos,
                                         overrides=overrides)
    if against is None:
        print(f"{spec.name} is kept in {args.keep}/ablations; the comparison needs the first "
              f"seed's {like} (its kept seed file), not in yet")
        return 0
    both = {**against, "methods": {like: against["methods"][like],
                                   spec.name: results["methods"][spec.name]}}
    print(report.table(both))
    print(report.paired_table(both, against=like))
    return 0


def _check_cell(args, cfg) -> int:
    """`--check-cell RUN:DEMOS`: the golden check of a kept cell (its run unpacked from
    KEEP/carried where it is not on this machine)."""
    name, _, n = args.check_cell.partition(":")
    first = cfg.train_seeds[0]
    path = Path(args.keep) / f"seed{first}.json"
    if not path.is_file():
        raise ValueError(f"{path} does not exist: the first seed is not evaluated yet.")
    kept, protocol = evaluate.read_kept(path, "a kept seed's results", "recompute that seed",
                                        "protocol")
    run = kept.get("methods", {}).get(name, {}).get("run")
    if run:  # else check_cell says which runs there are
        experiment.Carry(Path(args.out), Path(args.keep) / "carried").unpack(Path(run))
    same = evaluate.check_cell(kept, name, int(n), data_dir=args.data,
                               eval_limit=protocol.get("eval_limit") or 0)
    for split, by_metric in same.items():
        print(f"{name}, {n} demo(s), {split}: " + ", ".join(
            f"{m} {'bitwise equal' if ok else 'DIFFERS'}" for m, ok in by_metric.items()))
    ok = all(all(v.values()) for v in same.values())
    print(f"the kept cell {'is' if ok else 'is NOT'} what this code makes ({path})")
    return 0 if ok else 1


def _run(args) -> int:
    t0 = time.perf_counter()
    if args.page:
        check_output(args.page, "file", "--page")
    if args.versus:
        if not args.page:
            raise ValueError("--versus puts a table on the results page: give --page too.")
        try:
            report.read_headline(args.versus)
        except ValueError as err:
            raise ValueError(f"--versus {err}") from None
    if args.ablation:
        if args.ablation not in ablation_specs():
            raise ValueError(f"--ablation: no ablation {args.ablation!r}; choose one of "
                             f"{', '.join(ablation_specs())}.")
        if not args.keep:
            raise ValueError("--ablation keeps its results: give --keep DIR.")
    if args.check_cell:
        name, _, n = args.check_cell.partition(":")
        if not name or not n.isdecimal() or not args.keep:
            raise ValueError(f"--check-cell takes RUN:DEMOS (e.g. mandril_demos:1) with --keep "
                             f"DIR, got {args.check_cell!r}" + ("" if args.keep else
                                                                " without --keep") + ".")
    if args.keep:
        check_output(args.keep, "dir", "--keep")
    overrides = config.parse_overrides(args.set)
    cfg = config.load(args.config, **overrides)
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else list(cfg.train_seeds)
    try:
        demos = [int(n) for n in args.demos.split(",")]
    except ValueError:
        raise ValueError(f"--demos takes comma-separated ints, got {args.demos!r}.") from None
    only = [n for n in args.only.split(",") if n] or None
    if only is not None and not args.tune_only:
        if not args.train_only:
            raise ValueError("--only goes with --tune-only or --train-only.")
        unknown = sorted(set(only) - {s.name for s in run_specs(cfg)})
        if unknown:
            raise ValueError(f"--only: no run named {unknown}; the runs are "
                             f"{', '.join(s.name for s in run_specs(cfg))}.")
    if not Path(args.data).exists() and not args.pack:
        dataset.generate(args.data, seed=0)
    if args.pack:
        if not args.keep:
            raise ValueError("--pack keeps the runs: give --keep DIR.")
        picks = Path(args.keep) / "tuning" / "picks.json"
        picked = {name: p["run"] for name, p in (evaluate.read_kept(
            picks, "tuning picks", "tune again") if picks.is_file() else {}).items()}
        for path in experiment.pack_runs(args.out, str(Path(args.keep) / "carried"),
                                       finished=True, picked=picked):
            print(f"packed {path}")
        return 0
    if args.ablation:
        return _ablation(args, demos, overrides)
    if args.check_cell:
        return _check_cell(args, cfg)
    if args.tune_only:
        if not args.keep:
            raise ValueError("--tune-only keeps its records: give --keep DIR.")
        grids = tuning_grids(cfg)
        names = [n for n in args.only.split(",") if n] or list(grids)
        unknown = sorted(set(names) - set(grids))
        if unknown:
            raise ValueError(f"--only: no tuning grid for {unknown}; the config tunes "
                             f"{', '.join(grids) or 'nothing'}.")
        specs = [s for s in run_specs(cfg) if s.name in names]
        specs.sort(key=lambda s: names.index(s.name))
        picks = experiment.tune_runs(
            cfg, specs, grids, data_dir=args.data, out=args.out,
            keep=str(Path(args.keep) / "tuning"), config_name=args.config,
            carry=experiment.Carry(Path(args.out), Path(args.keep) / "carried"))
        for name, pick in picks.items():
            print(f"{name}: {pick['picked']} ({pick['run']})")
        print(f"done in {time.perf_counter() - t0:.0f} s")
        return 0
    per_seed = experiment.reproduce(args.config, data_dir=args.data, out=args.out, seeds=seeds,
                                  specs=run_specs(cfg), demos=demos, overrides=overrides,
                                  train_only=args.train_only, keep=args.keep or None,
                                  grids=tuning_grids(cfg) or None, only=only)
    if args.train_only:
        print(f"\ntraining took {time.perf_counter() - t0:.0f} s; runs in {args.out}")
        return 0
    out = Path(args.out) / "eval-all"
    # Protocol v2 keeps each MandRIL form under its own name (rule 9 names the headline);
    # v1 calls the config's form "mandril".
    rename = {} if tuning_grids(cfg) else headline_names(cfg)
    results = evaluate.pool_seeds(per_seed, rename=rename)
    results["seeds_planned"] = list(cfg.train_seeds)  # the page says which are still out
    picks = Path(args.keep) / "tuning" / "picks.json" if args.keep else None
    if tuning_grids(cfg) and picks is not None and picks.is_file():  # v2: on the page too
        results["tuning"] = evaluate.read_kept(picks, "tuning picks", "tune again")
    write_json(out / "results.json", results)
    write_text(out / "results.csv", evaluate.to_csv(results))
    for env in ("test", "train"):
        report.plot(results, str(out / f"evd_{env}_env.png"), metric_env=env)
    report.plot(results, str(out / "evd_test_env_soft.png"), metric_env="test", kind="soft")
    report.plot_training(results, str(out / "training.png"))
    # The picture's seed by a fixed rule, whichever seeds this call ran: the config's
    # first whose runs are on this machine (a kept seed's may be on another).
    pooled = {r["seed"]: r for r in per_seed}
    for seed in [s for s in cfg.train_seeds if s in pooled] + sorted(set(pooled) -
                                                                     set(cfg.train_seeds)):
        first = Path(args.out) / f"seed{seed}" / f"mandril_{cfg.spriteworld.d_tr}"
        if (first / "summary.json").is_file():
            report.plot_rewards(str(first), args.data, str(out / "rewards.png"),
                                demos=min(5, max(demos)),
                                conditional=_conditional_runs(pooled[seed]))
            break
    print(report.table(results))
    print(report.paired_table(results))
    print(report.tails(results))
    print("\n".join(report.bars(results)))
    print(report.d_tr_rule(results))
    print(report.picks(results))
    print(report.table(results, "evd_train_hard"))
    print(report.table(results, "evd_test_soft"))
    print(f"\nreproduce took {time.perf_counter() - t0:.0f} s; results and plots in {out}")
    if args.page:
        made = {("docs/results/spriteworld-seeds", "docs/results/spriteworld.md", "", "cpu"):
                "make reproduce", V2_MADE: "make reproduce-v2"}
        command = made.get((args.keep, args.page, args.versus, args.config),
                           "python experiments/spriteworld/reproduce.py "
                           + " ".join(sys.argv[1:]))
        written = report.write_page(out / "results.json", args.page, command,
                                    versus=args.versus or None)
        print("wrote " + ", ".join(map(str, written)))
    else:
        print(f"the results page: jmandril table {out} --page docs/results/spriteworld.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
