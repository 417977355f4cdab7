"""What one Houses meta-test evaluation costs, piece by piece (houses_cpu config).

    .venv/bin/python experiments/bench/houses_eval_cost.py [--data data/houses-cpu]

Times the jitted pieces every environment's adaptation runs, on the first TEST
environment: a BC / DAgger Adam step and the greedy policy's success, an IRL SGD step and
the reward's success (ms, median of 10 after a warm-up call), then the whole evaluation
they add up to under the config's grids (validation environments x rates, scored after
every step; every test environment, BC and DAgger scored at their picked step, the IRL
methods after every step for the curves). Each figure is a range: the grid alone, and
the grid with the rates the edge rule may add (`M.SCORING.extend_edges`, one side: a
pick at the low edge widens the grid downward only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jmandril import config
from jmandril.bench import median_seconds
from jmandril.envs.houses import cloning, dataset
from jmandril.envs.houses import methods as M


def _ms(fn) -> float:
    return 1e3 * median_seconds(fn, repeats=10)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="data/houses-cpu")
    args = p.parse_args()
    if not (Path(args.data) / "manifest.json").is_file():
        sys.exit(f"houses_eval_cost: error: no Houses data set in {args.data} (make one with "
                 "experiments/houses/reproduce.py, which generates it, or --data DIR).")
    cfg = config.load("houses_cpu")
    row = M.env_row(M.load_eval(args.data, "test", cfg, limit=1), 0)
    k = cfg.train_demos
    states = jnp.asarray(np.asarray(row.demo_states[:k, :-1]).ravel())
    actions = jnp.asarray(np.asarray(row.demo_actions[:k]).ravel())
    weight = jnp.ones(states.shape)
    bc = M.init_params("bc", None, jax.random.key(0))
    adam = cloning._adam(cfg.houses.bc_lr)
    bc_state = adam.init(bc)
    irl = M.init_params("mandril", cfg, jax.random.key(0))
    sgd = M.Rule(1, cfg.inner_lr).optimizer()
    irl_state = sgd.init(irl)
    t = {
        "bc_step": _ms(lambda: cloning._bc_step(bc, bc_state, states, actions, weight, row.code,
                                          jnp.float32(cfg.houses.bc_lr))),
        "policy_success": _ms(lambda: cloning._policy_success_of(bc, row)),
        "irl_step": _ms(lambda: M._irl_step(irl, irl_state, row, jnp.float32(cfg.inner_lr),
                                            num_demos=k, momentum=0.0)),
        "reward_success": _ms(lambda: M._reward_success_of(irl, row)),
    }
    for name, ms in t.items():
        print(f"{name:>15}: {ms:7.1f} ms")
    splits = dataset.read_manifest(args.data)["splits"]
    test_envs = sum(splits[s]["num_envs"] for s in M.TEST_SPLITS)
    extra = M.SCORING.extend_edges

    def minutes(val_runs, test_runs, steps, step_ms, score_ms, test_score):
        ms = steps * (val_runs * (step_ms + score_ms) + test_runs * (step_ms + test_score))
        return ms / 6e4

    per_env = {"BC": cfg.houses.bc_steps,
               "DAgger": cfg.houses.bc_steps + k * cfg.houses.dagger_steps}
    grid = len(cfg.houses.bc_lrs)
    for name, steps in per_env.items():  # validation scores every step, a test run once
        lo, hi = (minutes(cfg.val_tasks * r, test_envs, steps, t["bc_step"],
                          t["policy_success"], 0.0) for r in (grid, grid + extra))
        print(f"{name:>15}: {steps} steps x {cfg.val_tasks} validation environments x "
              f"{grid}-{grid + extra} rates + {test_envs} test runs ~ {lo:.0f}-{hi:.0f} min")
    grid = len(cfg.adapt_lrs)
    lo, hi = (minutes(cfg.val_tasks * r, test_envs, cfg.adapt_steps, t["irl_step"],
                      t["reward_success"], t["reward_success"]) for r in (grid, grid + extra))
    print(f"{'an IRL method':>15}: {cfg.adapt_steps} steps x ({cfg.val_tasks} x {grid}-"
          f"{grid + extra} rates + {test_envs}) runs ~ {lo:.0f}-{hi:.0f} min")


if __name__ == "__main__":
    main()
