"""MandRIL: MAML on the MaxEnt IRL loss (Xu et al. 2019, Eqs. 10-12, appendix E).

Inner loop: k steps of plain SGD, phi = theta - beta * grad L_IRL(theta; D_tr).
Outer loop: L_IRL(phi; D_test), averaged over a batch of tasks, minimised over theta.
The meta-gradient is second order by default: `jax.grad` differentiates through the
inner gradient, and so through the planner's visitations, whose derivative in the
reward is the visitation covariance (appendix E). `first_order=True` stops the
gradient at the inner gradient (FOMAML), for comparison.

The MaxEnt loss of one environment is written as E_{s_0 ~ start}[V_0(s_0)] - <r, mu_D>
(`irl.maxent_nll_from_visitations`), with two sources of (start, mu_D):
  * demos: the empirical start distribution and visitation counts of demos; this is
    exactly the demos' mean negative log-likelihood (deterministic grid, gamma = 1);
  * expert: the task's start distribution and the cached expert's exact counts.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from jmandril import irl, parallel
from jmandril.mdp import TabularMDP


@struct.dataclass
class IRLTarget:
    """What one environment's MaxEnt loss is fitted to.

    Attributes:
      inputs: the reward net's inputs for this environment (e.g. image [80, 80, C]);
        any pytree the `reward_fn` accepts.
      start: [S] start distribution the expected value is taken over.
      counts: [S] visitation counts mu_D over t = 0..T-1.
    """

    inputs: chex.ArrayTree
    start: jax.Array  # [S]
    counts: jax.Array  # [S]


@struct.dataclass
class MetaTask:
    """One meta-learning task: the inner loss on `train`, the outer on `test`."""

    train: IRLTarget
    test: IRLTarget


RewardFn = Callable[[chex.ArrayTree, chex.ArrayTree], jax.Array]  # (params, inputs) -> [S]

def inner_sgd(lr: float) -> optax.GradientTransformation:
    """The inner rule as an optax transform: plain SGD at `lr` (stateless). Meta-test
    adaptation uses it too."""
    return optax.sgd(lr)


def finite_step(tx: optax.GradientTransformation, grads, opt_state, params):
    """One optimiser step, taken only where the gradient and the new parameters are all
    finite; else the parameters and optimiser state stay as they were (the divergence
    rule of every meta-test adaptation, docs/protocol.md rule 8). Returns (params,
    opt_state, taken: a bool scalar)."""
    updates, new_state = tx.update(grads, opt_state, params)
    new = optax.apply_updates(params, updates)
    ok = jnp.all(jnp.array([jnp.isfinite(leaf).all() for leaf in
                            jax.tree_util.tree_leaves((grads, new))]))
    keep = functools.partial(jax.tree_util.tree_map, lambda a, b: jnp.where(ok, a, b))
    return keep(new, params), keep(new_state, opt_state), ok


def demo_target(mdp: TabularMDP, inputs: chex.ArrayTree, states: jax.Array,
                weights: jax.Array | None = None) -> IRLTarget:
    """Builds the target of demos [N, T+1]: their start distribution and counts.

    `weights` [N] (sum 1; default uniform) lets padded demos (weight 0) share one shape
    with every demo count inside `jit`.
    """
    chex.assert_rank(states, 2)
    onehot = jax.nn.one_hot(states[:, 0], mdp.num_states, dtype=mdp.init.dtype)
    if weights is None:
        start = onehot.mean(0)
    else:
        chex.assert_shape(weights, (states.shape[0],))
        start = weights.astype(onehot.dtype) @ onehot
    return IRLTarget(inputs=inputs, start=start,
                     counts=irl.demo_visitation_counts(mdp, states, weights))


def irl_loss(
    params: chex.ArrayTree, mdp: TabularMDP, reward_fn: RewardFn, target: IRLTarget
) -> jax.Array:
    """Returns the MaxEnt loss of one environment at `params`, a scalar."""
    reward = reward_fn(params, target.inputs)
    chex.assert_shape(reward, (mdp.num_states,))
    # replace() skips validation: start is traced here; it is a distribution by build.
    return irl.maxent_nll_from_visitations(mdp.replace(init=target.start), reward, target.counts)


def adapt(
    params: chex.ArrayTree,
    mdp: TabularMDP,
    reward_fn: RewardFn,
    target: IRLTarget,
    *,
    inner_steps: int,
    inner_lr: float,
    first_order: bool = False,
) -> chex.ArrayTree:
    """Runs `inner_steps` of plain SGD on the MaxEnt loss of `target` (Eq. 10).

    With `first_order`, the inner gradients are treated as constants, so a meta-gradient
    through this function is FOMAML's.
    """
    grad_fn = jax.grad(irl_loss)
    tx = inner_sgd(inner_lr)  # stateless: one rule for training and meta-test
    state = tx.init(params)
    for _ in range(inner_steps):  # k is small and static: unrolled
        grads = grad_fn(params, mdp, reward_fn, target)
        if first_order:
            grads = jax.lax.stop_gradient(grads)
        updates, _ = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
    return params


def meta_loss(
    params: chex.ArrayTree,
    mdp: TabularMDP,
    reward_fn: RewardFn,
    task: MetaTask,
    *,
    inner_steps: int,
    inner_lr: float,
    first_order: bool = False,
    test_mdp: TabularMDP | None = None,
) -> jax.Array:
    """Returns L_IRL(phi; D_test) with phi adapted on D_tr (Eq. 11), for one task.

    `test_mdp`: the MDP D_test is scored in, where its environment has dynamics of its
    own (None: `mdp`, as where only the start distribution differs, `target.start`).
    """
    phi = adapt(params, mdp, reward_fn, task.train, inner_steps=inner_steps,
                inner_lr=inner_lr, first_order=first_order)
    return irl_loss(phi, mdp if test_mdp is None else test_mdp, reward_fn, task.test)


def batch_meta_loss(
    params: chex.ArrayTree,
    mdp: TabularMDP,
    reward_fn: RewardFn,
    tasks: MetaTask,
    *,
    inner_steps: int,
    inner_lr: float,
    first_order: bool = False,
    task_map: str = "unroll",
) -> jax.Array:
    """Returns the mean meta-loss over a batch of tasks (leading axis B of `tasks`).

    The reference definition of the meta-objective; training computes its gradient
    slot by slot over devices with `parallel.make_value_and_grad`.

    `task_map` chooses how tasks are batched, which matters for speed only:
      * "vmap": one vmapped computation. The adapted parameters differ per task, so
        their convolutions become grouped convolutions, which XLA:CPU runs slowly.
      * "unroll": a Python loop over the B tasks inside the traced function: every
        task's convolutions are ordinary ones. Fastest on the CPU; compiles B copies.
      * "map": `lax.map`, one task at a time inside one compiled loop. Compiles once,
        but XLA:CPU runs convolutions inside loops far slower.
    """
    def fn(params, task):
        return meta_loss(params, mdp, reward_fn, task, inner_steps=inner_steps,
                         inner_lr=inner_lr, first_order=first_order)

    return jnp.mean(parallel.map_tasks(lambda t: fn(params, t), tasks, task_map))


__all__ = [
    "IRLTarget",
    "MetaTask",
    "demo_target",
    "irl_loss",
    "adapt",
    "inner_sgd",
    "finite_step",
    "meta_loss",
    "batch_meta_loss",
]
