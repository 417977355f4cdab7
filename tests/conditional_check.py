"""Trains a conditional baseline briefly on a two-colour family where only the demos'
environment says which unit is the goal; prints JSON {conditional, blind}: the share
of held-out tasks (new layouts, new goals) whose goal cell outranks the other unit's,
for the conditional net and for the reward CNN that sees no demos.

Run by tests/test_nets_maml.py in a subprocess: python conditional_check.py KIND.
"""

import json
import sys

import jax
import jax.numpy as jnp
import optax

from jmandril import irl, nets, planning
from jmandril.mdp import grid_mdp

GRID, HORIZON, TASKS, TRAIN = 6, 10, 256, 192


def two_colour_family(key, num_tasks: int, grid: int = GRID, horizon: int = HORIZON):
    """Each task's goal is the red or the blue unit (a coin flip per task); in each of
    its two environments both units stand at random cells, the goal's +1 and the other
    -1. Images [N, 2, 4g, 4g, 3] (one colour block per unit); true rewards [N, 2, S];
    8 demos [N, 8, T+1] of environment 0 (the soft-optimal policy of 5x its reward);
    unit cells [N, 2, 2] (goal, other); the MDP."""
    mdp = grid_mdp(grid, grid, moves=8, horizon=horizon, dtype=jnp.float32)
    s = grid * grid
    k_goal, k_cells, k_demos = jax.random.split(key, 3)
    goal_red = jax.random.bernoulli(k_goal, 0.5, (num_tasks,))
    cells = jax.vmap(lambda k: jax.random.choice(k, s, (2, 2), replace=False))(
        jax.random.split(k_cells, num_tasks))  # [N, E, (red, blue)]
    onehot = jax.nn.one_hot(cells, s, dtype=jnp.float32)
    red, blue = onehot[:, :, 0], onehot[:, :, 1]
    g = goal_red[:, None, None]
    reward = jnp.where(g, red - blue, blue - red)

    def picture(r, b):
        def up(m):
            return jnp.kron(m.reshape(grid, grid), jnp.ones((4, 4), jnp.float32))
        return jnp.stack([up(r), jnp.zeros((4 * grid, 4 * grid), jnp.float32), up(b)], -1)

    images = jax.vmap(jax.vmap(picture))(red, blue)

    def demos(k, r):
        _, log_policy = planning.soft_value_iteration(mdp, 5.0 * r)
        return planning.sample_trajectories(k, mdp, log_policy, 8)[0]

    demo_states = jax.vmap(demos)(jax.random.split(k_demos, num_tasks), reward[:, 0])
    goal_cells = jnp.where(g, cells, cells[..., ::-1])
    return images, reward, demo_states, goal_cells, mdp


def share_ranked(kind: str, steps: int = 400) -> float:
    images, reward, demos, cells, mdp = two_colour_family(jax.random.key(0), TASKS)
    widths = (8, 8, 8, 8)
    if kind == "democond":
        net = nets.DemoConditionalCNN(widths, embedding=8, grid=GRID)
    elif kind == "lstm":
        net = nets.LSTMConditionalCNN(widths, hidden=16, embedding=8, grid=GRID)
    else:  # the reward CNN, blind to the demos
        net = nets.RewardCNN(widths)

    def apply(p, i):
        if kind == "blind":
            return net.apply(p, images[i, 1])
        return net.apply(p, images[i, 1], images[i, 0], demos[i])

    params = (net.init(jax.random.key(1), images[0, 1]) if kind == "blind" else
              net.init(jax.random.key(1), images[0, 1], images[0, 0], demos[0]))

    def expert_counts(r):
        _, log_policy = planning.soft_value_iteration(mdp, 5.0 * r)
        return planning.visitation_counts(mdp, log_policy)

    counts = jax.vmap(expert_counts)(reward[:, 1])

    def loss(p, idx):
        # The experiment's objective: environment 1's MaxEnt loss, the demos of
        # environment 0 (and its image) as the input.
        return jax.vmap(lambda i: irl.maxent_nll_from_visitations(
            mdp, apply(p, i), counts[i]))(idx).mean()

    tx = optax.adam(3e-3)
    state = tx.init(params)

    @jax.jit
    def step(p, st, key):
        g = jax.grad(loss)(p, jax.random.randint(key, (16,), 0, TRAIN))
        upd, st = tx.update(g, st, p)
        return optax.apply_updates(p, upd), st

    for t in range(steps):
        params, state = step(params, state, jax.random.key(100 + t))
    held = jnp.arange(TRAIN, TASKS)
    rewards = jax.vmap(lambda i: apply(params, i))(held)
    goal = jnp.take_along_axis(rewards, cells[held, 1, :1], 1)[:, 0]
    other = jnp.take_along_axis(rewards, cells[held, 1, 1:], 1)[:, 0]
    return float((goal > other).mean())


if __name__ == "__main__":
    kind = sys.argv[1]
    print(json.dumps({"conditional": share_ranked(kind), "blind": share_ranked("blind")}))
