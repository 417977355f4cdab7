"""`make train`: data (if missing) -> MandRIL meta-training (cpu config) -> meta-test
adaptation on both splits, beside learning from scratch -> an EVD table.

Re-running it resumes an interrupted training run and skips finished stages.
"""

import argparse
import time
from pathlib import Path

from jmandril import config, report, train
from jmandril.envs.spriteworld import dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--out", default="runs/spriteworld-cpu")
    parser.add_argument("--config", default="cpu")
    parser.add_argument("--demos", default="1,5")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    t0 = time.perf_counter()
    if not Path(args.data).exists():
        print(f"[1/3] generating SpriteWorld into {args.data}")
        dataset.generate(args.data, seed=args.seed)
    else:
        dataset.read_manifest(args.data)  # fail early and clearly on a bad data set
        print(f"[1/3] using the data set in {args.data}")
    run = Path(args.out) / "mandril"
    if (run / "summary.json").exists():  # train() checks its config and reuses it
        print(f"[2/3] {run} is finished; reusing it")
    else:
        print(f"[2/3] meta-training MandRIL ({args.config} config) into {run}")
    cfg = config.load(args.config)
    train.train("mandril", cfg, data_dir=args.data, out=str(run),
                resume=(run / "run.json").exists(), config_name=args.config)
    print("[3/3] adapting on the meta-test tasks (MandRIL and learning from scratch)")
    demos = [int(n) for n in args.demos.split(",")]
    # The config's step-size grids, not those stored with a run trained before they existed.
    results = report.evaluate_runs([str(run)], data_dir=args.data, demos=demos,
                                   out=str(Path(args.out) / "eval"),
                                   adapt_lrs=list(cfg.adapt_lrs) or None,
                                   scratch_lrs=list(cfg.scratch_lrs) or None)
    print()
    print(report.table(results))
    print(report.paired_table(results))
    print(report.picks(results))
    print(f"\nmake train took {time.perf_counter() - t0:.0f} s; "
          f"results in {Path(args.out) / 'eval'}/results.json")


if __name__ == "__main__":
    main()
