"""`make train`: data (if missing) -> MandRIL meta-training (cpu config) -> meta-test
adaptation on both splits, beside learning from scratch -> an EVD table and pictures.

Re-running it resumes an interrupted training run and skips finished stages.
"""

import argparse
import time
from pathlib import Path

from jmandril import config, evaluate, report, train
from jmandril.envs.spriteworld import dataset
from jmandril.io import enable_compile_cache


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", default="data/spriteworld", help="SpriteWorld data set")
    parser.add_argument("--out", default="runs/spriteworld-cpu", help="runs directory")
    parser.add_argument("--config", default="cpu", help="a shipped config or a JSON path")
    parser.add_argument("--demos", default="1,5", help="comma-separated demo counts")
    parser.add_argument("--seed", type=int, default=0, help="the data set's seed")
    args = parser.parse_args(argv)
    enable_compile_cache()  # a resumed or repeated run loads what this one compiles
    try:
        _run(args)
    except (ValueError, PermissionError) as err:  # a bad data set, config or run: one line
        raise SystemExit(f"make train: error: {err}") from None
    return 0


def _run(args) -> None:
    t0 = time.perf_counter()
    cfg = config.load(args.config)  # a bad config stops before any work
    try:
        demos = [int(n) for n in args.demos.split(",")]
    except ValueError:
        raise ValueError(f"--demos takes comma-separated ints, got {args.demos!r}.") from None
    if not Path(args.data).exists():
        print(f"[1/4] generating SpriteWorld into {args.data}", flush=True)
        dataset.generate(args.data, seed=args.seed)
    else:
        dataset.read_manifest(args.data)  # fail early and clearly on a bad data set
        print(f"[1/4] using the data set in {args.data}")
    # The run `make reproduce` makes first (its seed, its D_tr form), so it is reused there.
    run = Path(args.out) / f"seed{cfg.seed}" / f"mandril_{cfg.spriteworld.d_tr}"
    if (run / "summary.json").exists():  # train() checks its config and reuses it
        print(f"[2/4] {run} is finished; reusing it")
    else:
        print(f"[2/4] meta-training MandRIL ({args.config} config, {cfg.meta_steps} steps; "
              f"validation every {cfg.eval_every}) into {run}", flush=True)
    train.train("mandril", cfg, data_dir=args.data, out=str(run),
                resume=(run / "run.json").exists(), config_name=args.config)
    print("[3/4] adapting on the meta-test tasks (MandRIL and learning from scratch)",
          flush=True)
    out = Path(args.out) / "quickstart"
    # The config's step-size grids, not those stored with a run trained before they existed.
    results = evaluate.evaluate_runs([str(run)], names=["mandril"], data_dir=args.data,
                                   demos=demos, out=str(out),
                                   adapt_lrs=list(cfg.adapt_lrs) or None,
                                   scratch_lrs=list(cfg.scratch_lrs) or None)
    print("[4/4] drawing the pictures", flush=True)
    plot, rewards = out / "evd_test_env.png", out / "rewards.png"
    report.plot(results, str(plot), metric_env="test")
    # Adapted as meta-val picked (hard policy) at the most demos, as the tables are.
    most = str(max(demos))
    picked = {name: (per["chosen_lr"][most], per["chosen_steps"][most])
              for name, per in results["methods"].items()}
    report.plot_rewards(str(run), args.data, str(rewards), demos=max(demos),
                        adapt=picked["mandril"], scratch=picked["scratch"])
    print()
    print(report.table(results))
    print()
    print(report.paired_table(results))
    print()
    print(report.picks(results))
    print(report.LEGEND)
    print(report.PICKS_LEGEND)
    print(f"\npictures: {plot} (EVD against demos), {rewards} (learned rewards)")
    print(f"make train took {time.perf_counter() - t0:.0f} s; results in {out}/results.json")


if __name__ == "__main__":
    raise SystemExit(main())
