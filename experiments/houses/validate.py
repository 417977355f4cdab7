"""Success on the Houses validation environments, by adaptation step: for tuning.

  .venv/bin/python experiments/houses/validate.py RUN [RUN...] [--scratch-steps 30]

Validation = the last `val_tasks` environments of `train`, which training never sees
(`methods_houses.load_val`). For each run (MandRIL or pre-trained IRL) it adapts on the
5 demos with the run's rule (`adapt_steps` plain SGD at `inner_lr`), and beside them
per-task IRL from the Glorot init (SGD + momentum, the first run's config, up to
--scratch-steps), and prints mean success after each step.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from jmandril import config as config_lib
from jmandril import evaluate_houses as E
from jmandril import methods_houses as M
from jmandril import train


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+")
    p.add_argument("--data", default="data/houses-cpu")
    p.add_argument("--scratch-steps", type=int, default=30)
    args = p.parse_args(argv)
    np.set_printoptions(linewidth=250)
    first_cfg = None
    for run in args.runs:
        method, cfg, params = train.load_params(run)
        first_cfg = first_cfg or cfg
        val = M.load_val(args.data, cfg)
        res = E.evaluate_split(cfg, {method: params}, val, key=jax.random.key(0),
                               methods=(method,), desc=run)
        print(f"{run} ({method}): success by step", np.round(res[f"{method}_curve"].mean(0), 2))
    cfg = config_lib.from_dict({**first_cfg.to_json(), "scratch_steps": args.scratch_steps})
    res = E.evaluate_split(cfg, {}, val, key=jax.random.key(0), methods=("scratch",),
                           desc="per-task IRL")
    print("per-task IRL: success by step", np.round(res["scratch_curve"].mean(0), 2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
