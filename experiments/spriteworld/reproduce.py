"""`make reproduce`: the whole SpriteWorld experiment on one config.

data (if missing) -> train mandril, pretrain, democond, lstm (finished runs are
skipped, interrupted ones resumed) -> evaluate every method and learning from scratch
on both meta-test splits for each number of demos -> results.json/csv, EVD plots.
Prints the time it took. The `paper` config runs unchanged on a GPU.
"""

import argparse
import time
from pathlib import Path

from jmandril import config, evaluate, report, train
from jmandril.envs.spriteworld import dataset
from jmandril.envs.spriteworld.methods import METHODS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--out", default="runs/spriteworld-cpu")
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--demos", default="1,2,3,5,10,20")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config key (use a fresh --out)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    if not Path(args.data).exists():
        dataset.generate(args.data, seed=args.seed)
    cfg = config.load(args.config, **config.parse_overrides(args.set))
    runs = []
    for method in args.methods.split(","):
        run = Path(args.out) / method
        runs.append(str(run))
        finished = (run / "summary.json").exists()  # train() checks its config, reuses it
        print(f"{run} is finished; reusing it" if finished else f"training {method} into {run}")
        train.train(method, cfg, data_dir=args.data, out=str(run),
                    resume=(run / "run.json").exists(), config_name=args.config)
    demos = [int(n) for n in args.demos.split(",")]
    out = Path(args.out) / "eval-all"
    # The config's step-size grids, not those stored with runs trained before they existed.
    results = evaluate.evaluate_runs(runs, data_dir=args.data, demos=demos, out=str(out),
                                   adapt_lrs=list(cfg.adapt_lrs) or None,
                                   scratch_lrs=list(cfg.scratch_lrs) or None)
    for env in ("test", "train"):
        report.plot(results, str(out / f"evd_{env}_env.png"), metric_env=env)
    report.plot(results, str(out / "evd_test_env_soft.png"), metric_env="test", kind="soft")
    if "mandril" in args.methods.split(","):
        report.plot_rewards(str(Path(args.out) / "mandril"), args.data, str(out / "rewards.png"))
    print(report.table(results))
    print(report.paired_table(results))
    print(report.picks(results))
    print(report.table(results, "evd_train_hard"))
    print(report.table(results, "evd_test_soft"))
    print(f"\nreproduce took {time.perf_counter() - t0:.0f} s; results and plots in {out}")
    print(f"the results page: jmandril table {out} --page docs/results/spriteworld.md")


if __name__ == "__main__":
    main()
