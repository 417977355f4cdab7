"""Why a good MaxEnt likelihood is not a good hard-policy EVD on SpriteWorld.

Scores the goal-agnostic rewards "true terrain costs, every unit at reward -c" in the
test environments of a split: the MaxEnt loss of the expert's exact visitations (what
MandRIL's outer loop minimises; the true reward's loss is its floor) and the EVD of
the hard-optimal policy (the paper's metric). A prior can only be one of these without
the demos, since the image cannot tell which unit is the goal.

    .venv/bin/python experiments/spriteworld/unit_value_sweep.py [--split meta_val]
"""

import argparse

import numpy as np

from jmandril import evaluate, methods
from jmandril.envs.spriteworld import dataset

VALUES = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 8.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--split", default="meta_val", choices=dataset.SPLITS)
    parser.add_argument("--values", default=",".join(str(v) for v in VALUES),
                        help="comma-separated unit costs c >= 0")
    args = parser.parse_args()
    try:
        values = [float(v) for v in args.values.split(",")]
    except ValueError:
        parser.error(f"--values must be comma-separated numbers, got {args.values!r}")
    if any(v < 0 for v in values):
        parser.error(f"--values must be >= 0 (a cost), got {args.values!r}")
    split = dataset.load_split(args.data, args.split)
    out = evaluate.unit_value_sweep(methods.to_device(split), split.unit_cells, values)
    fmt = "{:6.2f} +- {:4.2f}".format
    print(f"{args.split}, test environments, {split.num_tasks} tasks (mean +- 95% CI)")
    print(f"true reward: MaxEnt loss {fmt(*evaluate.mean_ci(out['nll_true']))}, EVD 0")
    print("units at -c | MaxEnt loss     | hard EVD")
    for v, nll, evd in zip(values, out["nll"], out["evd_hard"], strict=True):
        print(f"{v:11.2f} | {fmt(*evaluate.mean_ci(nll))} | {fmt(*evaluate.mean_ci(evd))}")
    best = int(np.argmin(out["nll"].mean(1)))
    print(f"lowest loss at c = {values[best]}: hard EVD {out['evd_hard'][best].mean():.2f}")


if __name__ == "__main__":
    main()
