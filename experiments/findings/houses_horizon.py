"""Is T = 40 tight for the Houses v4 layouts? Shortest paths from the starts to the goal.

  .venv/bin/python experiments/findings/houses_horizon.py [--size 12] [--envs 40] [--seed 5]

Draws houses and one environment each (PICK and NAV in turn, as `dataset.generate`
does) and prints, per kind, the expert's success from the spread-out starts, the zero
reward's (the hard policy of a reward of 0: always forward), and the shortest number of
moves and turns from each start to a success state (mean, 95th percentile, largest 95th
percentile) beside the T - 1 = 39 steps that count.
"""

from __future__ import annotations

import argparse

import jax.numpy as jnp
import numpy as np

from jmandril import planning
from jmandril.envs.houses import layout
from jmandril.envs.houses import task as task_lib


def steps_to_goal(table: np.ndarray, success: np.ndarray) -> np.ndarray:
    """[S] the fewest actions from each state to a success state (inf: unreachable)."""
    d = np.where(success, 0.0, np.inf)
    while True:
        nd = np.minimum(d, 1 + d[table].min(1))
        if (nd == d).all():
            return d
        d = nd


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=12)
    p.add_argument("--envs", type=int, default=40)
    p.add_argument("--seed", type=int, default=5)
    args = p.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    rows = {"PICK": [], "NAV": []}
    rooms, free = [], []
    for i in range(args.envs):
        house = layout.generate_house(rng, args.size)
        rooms.append(len(house.room_types))
        free.append(int(house.free.sum()))
        pick = i % 2 == 0 and bool(task_lib.pickable_in(house))
        try:
            env = task_lib.draw_environment(rng, house, pick=pick)
        except RuntimeError:
            continue  # dataset.generate draws another house
        mdp = task_lib.house_mdp(house, env.init)
        _, zero_pi = planning.hard_value_iteration(mdp, jnp.zeros(mdp.num_states))
        zero = float(task_lib.success_rate(mdp, env.success, zero_pi))
        d = steps_to_goal(task_lib.next_state_table(house), env.success)[env.init > 0]
        rows["PICK" if pick else "NAV"].append(
            (env.expert_success, zero, d.mean(), np.percentile(d, 95)))
    print(f"{args.envs} houses of {args.size} x {args.size}: {np.mean(rooms):.1f} rooms, "
          f"{np.mean(free):.0f} free cells on average; T - 1 = {task_lib.HORIZON - 1}")
    for kind, r in rows.items():
        r = np.asarray(r)
        print(f"  {kind}: {len(r)} environments; expert {100 * r[:, 0].mean():.1f}%, zero reward "
              f"{100 * r[:, 1].mean():.1f}%; steps to the goal: mean {r[:, 2].mean():.1f}, "
              f"95th percentile {r[:, 3].mean():.1f} (largest {r[:, 3].max():.0f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
