"""Do the conditional models use their demos? (SpriteWorld, meta-val)

For each conditional run given, prints the mean test-environment hard EVD on meta-val
conditioned on 1, 5 and 20 of each task's own demos, on 20 demos of *another* task
(meta-val's demos rolled by one task), and the zero reward's. A model that reads its
demos scores better with its own task's demos than with another's, and better with
more of them:

  .venv/bin/python experiments/findings/cond_demo_use.py RUN [RUN ...] [--data DIR]
"""

import argparse

import numpy as np

from jmandril import train
from jmandril.envs.spriteworld import dataset, methods


def _evd(method, cfg, params, data, n: int) -> float:
    """Mean test-environment hard EVD conditioned on each task's first n demos."""
    return float(methods.adapt_and_score(method, cfg, params, data, num_demos=n, steps=0,
                                         lr=cfg.inner_lr, test_only=True)
                 ["evd_test_hard"].mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", help="run directories of democond or lstm")
    p.add_argument("--data", default="data/spriteworld")
    args = p.parse_args()
    split = dataset.load_split(args.data, "meta_val")
    val = methods.to_device(split)
    rolled = methods.to_device(split.replace(demo_states=np.roll(split.demo_states, 1, 0)))
    zero = methods.reference_evds(val, split.unit_cells)["zero_test"].mean()
    print(f"meta-val ({split.num_tasks} tasks), the zero reward: {zero:.2f}")
    for run in args.runs:
        method, cfg, params = train.load_params(run, "best")
        if not methods.is_conditional(method):
            raise SystemExit(f"{run} is a {method} run; give democond or lstm runs.")

        own = {n: _evd(method, cfg, params, val, n) for n in (1, 5, 20)}
        other = _evd(method, cfg, params, rolled, 20)
        print(f"{run} ({method}): own demos " + ", ".join(f"{n}: {v:.2f}" for n, v in own.items())
              + f"; 20 demos of another task: {other:.2f}", flush=True)


if __name__ == "__main__":
    main()
