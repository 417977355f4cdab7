"""How much of the goal SpriteWorld's demos show, per split (training environments).

A demo is sampled from the expert, the MaxEnt (soft-optimal) policy of the true cost
over T = 15 steps from a uniform start. Only a demo that reaches the goal can say
which unit it is; the hard-optimal policy's time on the goal is the geometric limit.

    .venv/bin/python experiments/spriteworld/demo_stats.py [--data data/spriteworld]
"""

import argparse

import numpy as np

from jmandril import evaluate
from jmandril.envs.spriteworld import dataset


def hard_steps_on_goal(split: dataset.Split) -> np.ndarray:
    """The hard-optimal policy's expected steps on the goal over t = 0..T-1, [N]."""
    cost = split.cost[:, 0]
    return evaluate.hard_policy_steps(-cost, cost, split.init[:, 0])["goal"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/spriteworld")
    args = parser.parse_args()
    print("split               | demos on goal | 1st demo on goal | steps on goal: demos"
          " | expert (exact) | hard-optimal")
    for name in dataset.SPLITS:
        split = dataset.load_split(args.data, name)
        s = dataset.demo_goal_stats(split)
        seen = s["visits_goal"]
        print(f"{name:<19} | {seen.mean():13.0%} | {seen[:, 0].mean():16.0%}"
              f" | {s['steps_on_goal'].mean():20.2f} | {s['expert_steps_on_goal'].mean():14.2f}"
              f" | {hard_steps_on_goal(split).mean():12.2f}", flush=True)


if __name__ == "__main__":
    main()
