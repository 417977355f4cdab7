"""Scores a run's adaptation at other step sizes: for each rate and demo count, the
step count is picked on meta-val (hard EVD in the held-out environment) and the
meta-test splits are scored at it, rate by rate. (`jmandril evaluate` picks the rate
itself on meta-val from the config's adapt_lrs; this prints every rate's figures.)

    .venv/bin/python experiments/spriteworld/finetune_rate.py RUN --lr 0.01,0.003 --demos 1,5
"""

import argparse

from jmandril import evaluate, methods, train
from jmandril.envs.spriteworld import dataset

SPLITS = ("meta_val", "test_new_positions", "test_new_sprites")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a trained run directory (not a conditional model)")
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--lr", default="0.01", help="comma-separated SGD step sizes")
    parser.add_argument("--demos", default="1,5")
    args = parser.parse_args()
    try:
        rates = [float(x) for x in args.lr.split(",")]
        counts = [int(x) for x in args.demos.split(",")]
    except ValueError as err:
        parser.error(f"--lr and --demos take comma-separated numbers ({err})")
    if not all(lr > 0 for lr in rates) or not all(n >= 1 for n in counts):
        parser.error(f"rates must be > 0 and demo counts >= 1, got {rates} and {counts}")
    method, cfg, params = train.load_params(args.run, "best")
    if methods.is_conditional(method):
        raise SystemExit(f"{args.run} is a {method} run, which does not adapt by gradient steps.")
    data = {s: methods.to_device(dataset.load_split(args.data, s)) for s in SPLITS}

    def score(split, n, lr):
        return evaluate.adapt_and_score(method, cfg, params, data[split], num_demos=n,
                                        steps=cfg.adapt_steps, lr=lr)["evd_test_hard"]

    for lr in rates:
        for n in counts:
            val = score("meta_val", n, lr)
            step = evaluate.pick_step(val)
            line = [f"lr {lr:g}  demos={n}  meta-val {evaluate.mean_ci(val[:, step])[0]:6.2f}"
                    f" @{step:<2}"]
            for split in SPLITS[1:]:
                mean, ci = evaluate.mean_ci(score(split, n, lr)[:, step])
                line.append(f"{split} {mean:6.2f}+-{ci:4.2f}")
            print("  ".join(line), flush=True)


if __name__ == "__main__":
    main()
