"""Scores runs on meta-val, for choosing hyper-parameters without touching the
meta-test splits: hard EVD in the held-out environment after adapting each run's best
checkpoint, at the best step count, after the meta-trained inner steps, and of the prior.

    .venv/bin/python experiments/spriteworld/meta_val.py runs/a runs/b [--demos 1,5]
        [--lr 3e-4,1e-3] [--data DIR] [--adapt-start init]

`--data` may name a larger validation set made for this (e.g. `jmandril data spriteworld
--out data/spriteworld-val160 --seed 1 --val-tasks 160 ...`: a different seed, so none
of its tasks is a meta-test task).
"""

import argparse

from jmandril import config, evaluate, train
from jmandril.envs.spriteworld import dataset, methods


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", help="mandril or pretrain run directories")
    parser.add_argument("--data", default="data/spriteworld", help="SpriteWorld data set")
    parser.add_argument("--demos", default="1,5", help="comma-separated demo counts")
    parser.add_argument("--lr", default="",
                        help="comma-separated SGD step sizes to adapt at (default: each "
                             "run's inner_lr)")
    parser.add_argument("--adapt-start", choices=methods.ADAPT_STARTS, default="demos",
                        help="the adaptation loss's start distribution: the demos' own "
                             "starts (their likelihood) or the environment's (init)")
    args = parser.parse_args()
    try:
        rates = [float(x) for x in args.lr.split(",")] if args.lr else [None]
    except ValueError as err:
        parser.error(f"--lr takes comma-separated numbers ({err})")
    if args.lr and config.bad_step_sizes(rates):
        parser.error(f"--lr takes distinct step sizes > 0, got {args.lr}")
    val = methods.to_device(dataset.load_split(args.data, "meta_val"))
    fmt = "{:6.2f}+-{:4.2f}".format
    for run in args.runs:
        method, cfg, params = train.load_params(run, "best")
        if methods.is_conditional(method):
            raise SystemExit(f"{run} is a {method} run; this scores the adapted methods.")
        for n, lr in ((int(x), lr) for x in args.demos.split(",") for lr in rates):
            evd = methods.adapt_and_score(
                method, cfg, params, val, num_demos=n, steps=cfg.adapt_steps,
                lr=cfg.inner_lr if lr is None else lr, test_only=True,
                adapt_start=args.adapt_start)["evd_test_hard"]
            best = evaluate.pick_step(evd)
            rate = f"  lr={lr:g}" if lr is not None else ""
            print(f"{run}  demos={n}{rate}  best step {fmt(*evaluate.mean_ci(evd[:, best]))}"
                  f" @{best:<2}  after {cfg.inner_steps} step(s) "
                  f"{fmt(*evaluate.mean_ci(evd[:, cfg.inner_steps]))}"
                  f"  prior {fmt(*evaluate.mean_ci(evd[:, 0]))}", flush=True)


if __name__ == "__main__":
    main()
