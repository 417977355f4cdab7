"""Success on the Houses validation environments, by adaptation step: for tuning.

  .venv/bin/python experiments/houses/validate.py RUN [RUN...] [--scratch-steps 30]
      [--adapt-lr 1e-4,3e-4]

Validation = the last `val_tasks` environments of `train`, which training never sees
(`envs.houses.methods.load_val`). For each run (MandRIL or pre-trained IRL) it adapts on the
5 demos with the run's rule (`adapt_steps` plain SGD at `inner_lr`, or at each rate of
--adapt-lr, for trying meta-test rates other than the meta-trained one), and beside them
per-task IRL from the Glorot init (SGD + momentum, the first run's config, up to
--scratch-steps), and prints mean success after each step.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from jmandril import train
from jmandril.envs.houses import methods as M


def curves(runs: list[str], data: str, *, scratch_steps: int,
           adapt_lrs: list[float] | None = None) -> dict[str, np.ndarray]:
    """{label: [steps + 1] mean validation success}, one per (run, meta-test rate), then
    "per-task IRL" (the first run's config, `scratch_steps` steps)."""
    if not runs:
        raise ValueError("give at least one MandRIL or pre-trained IRL run directory.")
    out, first_cfg, val = {}, None, None
    for run in runs:
        method, cfg, params = train.load_params(run)
        first_cfg = first_cfg or cfg
        val = M.load_val(data, cfg)
        for lr in adapt_lrs or [cfg.inner_lr]:
            res = M.adapt(method, cfg, params, val, num_demos=cfg.train_demos, lr=lr,
                          split_index=-1)
            out[f"{run} ({method}, rate {lr:g})"] = res["success"].mean(0)
    cfg = first_cfg.replace(scratch_steps=scratch_steps)
    res = M.adapt("scratch", cfg, None, val, num_demos=cfg.train_demos, lr=cfg.scratch_lr,
                  split_index=-1)
    out["per-task IRL"] = res["success"].mean(0)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--data", default="data/houses-cpu")
    p.add_argument("--scratch-steps", type=int, default=30)
    p.add_argument("--adapt-lr", default="",
                   help="comma-separated meta-test SGD rates (default: each run's inner_lr)")
    args = p.parse_args(argv)
    np.set_printoptions(linewidth=250)
    try:
        rates = [float(r) for r in args.adapt_lr.split(",") if r] or None
    except ValueError:
        p.error(f"--adapt-lr expects comma-separated rates such as 1e-4,3e-4, got "
                f"{args.adapt_lr!r}")
    for label, curve in curves(args.runs, args.data, scratch_steps=args.scratch_steps,
                               adapt_lrs=rates).items():
        print(f"{label}: success by step", np.round(curve, 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
