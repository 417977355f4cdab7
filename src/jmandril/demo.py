"""A self-contained planner demo: soft and hard planning on a toy 20x20 grid."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jmandril import irl, planning
from jmandril.io import atomic_path, write_json
from jmandril.mdp import grid_mdp


def toy_reward(height: int = 20, width: int = 20) -> np.ndarray:
    """Returns a SpriteWorld-like cost map as a reward [S]: a goal, two obstacles."""
    cost = np.full((height, width), 2.0)
    cost[:, 8:12] = 1.0  # a dirt road
    cost[3:7, 3:7] = 8.0
    cost[12:16, 12:17] = 8.0
    cost[14:18, 2:6] = 0.0  # the goal
    return -cost.ravel()


def planner_demo(*, out: str, seed: int = 0) -> dict:
    """Plans on the toy grid, samples demos, writes summary.json and planner.png."""
    mdp = grid_mdp(20, 20, moves=8, horizon=15)
    reward = jnp.asarray(toy_reward(), jnp.float32)
    t0 = time.perf_counter()
    _, log_policy = jax.jit(planning.soft_value_iteration)(mdp, reward)
    visits = planning.state_visitations(mdp, log_policy)
    states, _ = planning.sample_trajectories(jax.random.key(seed), mdp, log_policy, 5)
    summary = {
        "seed": seed,
        "plan_seconds": time.perf_counter() - t0,
        "evd_true_reward_hard": float(irl.evd_of_reward(mdp, reward, reward)),
        "evd_true_reward_soft": float(irl.evd_of_reward(mdp, reward, reward, soft=True)),
        "evd_zero_reward_hard": float(irl.evd_of_reward(mdp, reward, jnp.zeros_like(reward))),
        "final_mass_on_goal": float(visits[-1].reshape(20, 20)[14:18, 2:6].sum()),
    }
    out_dir = Path(out)
    write_json(out_dir / "summary.json", summary)
    _draw(out_dir / "planner.png", reward, visits, states)
    for k, v in summary.items():
        print(f"{k:>24}: {v:.4g}" if isinstance(v, float) else f"{k:>24}: {v}")
    print(f"wrote {out_dir / 'summary.json'} and {out_dir / 'planner.png'}")
    return summary


def _draw(path: Path, reward, visits, states) -> None:
    from jmandril.plotting import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(8, 4))
    axes[0].imshow(-np.asarray(reward).reshape(20, 20), cmap="magma_r")
    axes[0].set_title("cost (goal = 0)")
    for traj in np.asarray(states):
        ys, xs = np.divmod(traj, 20)
        axes[0].plot(xs, ys, "-o", ms=2, lw=1)
    axes[1].imshow(np.asarray(visits).sum(0).reshape(20, 20), cmap="viridis")
    axes[1].set_title("expected visitations, soft policy")
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
