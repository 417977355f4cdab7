"""Which units a reward of the image alone ranks above dirt, by the unit's size.

The reward of the image alone: MandRIL's prior (no demos), or pre-training's net.
The hard-optimal policy parks on the best cell it can reach, so a prior that ranks
some cell of an obstacle above the dirt around it costs the full obstacle cost on the
steps it parks there unless the demos pull that unit down. This prints, per split and
per footprint size (cells), the share of (task, unit) pairs whose best cell the prior
(no demos) ranks above the mean dirt cell of the same image, for the goal and the
obstacles alike (the prior cannot tell them apart), and the units that are most often
above dirt. A diagnosis: it uses the true labels of the cells and chooses nothing.

    .venv/bin/python experiments/spriteworld/prior_by_size.py runs/spriteworld-cpu/mandril
"""

import argparse
import collections
from pathlib import Path

import jax
import numpy as np

from jmandril import evaluate, methods, report, train
from jmandril.envs.spriteworld import dataset, show

SPLITS = ("meta_train", "meta_val", *report.TEST_SPLITS)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a MandRIL or pre-training run directory (its best checkpoint)")
    parser.add_argument("--data", default="data/spriteworld")
    parser.add_argument("--out", help="also draw meta-train's small units (at most 6 "
                        "cells) most and least often above dirt into this PNG")
    parser.add_argument("--env", type=int, default=0, choices=(0, 1),
                        help="0: each task's training environment, 1: its test environment")
    args = parser.parse_args()
    if args.out and Path(args.out).is_dir():
        parser.error(f"--out must be a PNG file's path, and {args.out} is a directory")
    try:
        method, cfg, params = train.load_params(args.run, "best")
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    if method not in ("mandril", "pretrain"):
        raise SystemExit(f"error: {args.run} is a {method} run; this looks at the reward of "
                         "an image alone (MandRIL's prior, or pre-training's net).")
    fn = jax.jit(jax.vmap(lambda image: methods.reward_fn(method, cfg)(params, image)))
    print(f"{args.run}: share of units whose best cell the prior ranks above dirt "
          f"(environment {args.env}), by footprint size in cells")
    for name in SPLITS:
        try:
            split = dataset.load_split(args.data, name)
        except (OSError, ValueError) as err:
            raise SystemExit(f"error: {err}") from None
        images = methods.to_device(split).image[:, args.env]
        reward = np.concatenate([np.asarray(fn(images[i : i + 100]))
                                 for i in range(0, images.shape[0], 100)])
        cells = np.asarray(split.unit_cells[:, args.env])  # [N, 3, S]
        above = evaluate.units_above_dirt(reward, np.asarray(split.cost[:, args.env]), cells)
        size = cells.sum(-1)  # [N, 3]
        ok = ~np.isnan(above)
        groups = {"4": size <= 4, "5-6": (size > 4) & (size <= 6),
                  "7-9": (size > 6) & (size <= 9), "10+": size > 9}
        parts = [f"{g}: {np.nanmean(np.where(m & ok, above, np.nan)):.0%} of {(m & ok).sum()}"
                 for g, m in groups.items() if (m & ok).any()]
        obstacle_task = np.nansum(above[:, 1:], 1) > 0
        counts, totals = collections.Counter(), collections.Counter()
        for unit, a in zip(split.units.ravel(), above.ravel(), strict=True):
            if not np.isnan(a):
                totals[int(unit)] += 1
                counts[int(unit)] += int(a)
        worst = sorted(totals, key=lambda u: (-counts[u] / totals[u], -totals[u]))[:5]
        if name == "meta_train" and args.out:
            unit_size = {int(u): int(n) for u, n in zip(split.units.ravel(), size.ravel(),
                                                        strict=True)}
            small = [u for u in sorted(totals, key=lambda u: -counts[u] / totals[u])
                     if unit_size[u] <= 6]
            caption = {u: f"{counts[u]}/{totals[u]} above dirt" for u in small}
            show.show_units(args.out, {
                "most often\nabove dirt": [(u, caption[u]) for u in small[:8]],
                "least often\nabove dirt": [(u, caption[u]) for u in small[::-1][:8]]})
            print(f"wrote {args.out}")
        print(f"  {name:>18}: {'; '.join(parts)}; tasks with an obstacle above dirt "
              f"{obstacle_task.sum()}/{len(above)}; most often above dirt (unit: times/seen) "
              + ", ".join(f"{u}: {counts[u]}/{totals[u]}" for u in worst if counts[u]))


if __name__ == "__main__":
    main()
