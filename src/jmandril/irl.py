"""MaxEnt IRL losses and the expected-value-difference metric, for one task.

Two forms of the MaxEnt loss, both functions of a reward [S] (or [S, A]):

* `maxent_nll(mdp, reward, states, actions)`: the negative log-likelihood of
  demonstrated trajectories under the soft-optimal policy, averaged over demos and
  summed over time. For gamma = 1 and deterministic dynamics its gradient in r is
  exactly E[mu | s_0 of the demos] - mu_D; for stochastic dynamics this holds in
  expectation over the demos' transitions (Ziebart 2010).
* `maxent_nll_from_visitations(mdp, reward, demo_counts)`: E_{s_0~init}[V_0(s_0)] -
  <r, mu_D>. Its gradient is exactly E_pi[mu] - mu_D (appendix Eq. 9), for any
  discount; this is the form used with the cached expert visitations.

mu are discounted visitation counts over t = 0..T-1 (`planning.visitation_counts`).
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jmandril import planning
from jmandril.mdp import TabularMDP


def _check_demos(mdp: TabularMDP, states: jax.Array, actions: jax.Array) -> None:
    T = mdp.horizon
    chex.assert_rank(states, 2, custom_message=f"states must be [N, T+1 = {T + 1}]")
    chex.assert_rank(actions, 2, custom_message=f"actions must be [N, T = {T}]")
    chex.assert_shape(states, (None, T + 1), custom_message=f"states must be [N, T+1 = {T + 1}]")
    chex.assert_shape(actions, (states.shape[0], T),
                      custom_message=f"actions must be [N = {states.shape[0]}, T = {T}]")


def trajectory_log_likelihood(
    log_policy: jax.Array, states: jax.Array, actions: jax.Array
) -> jax.Array:
    """Returns sum_t log pi_t(a_t | s_t) for each trajectory, [N].

    Args:
      log_policy: [T, S, A].
      states: [N, T+1] int.
      actions: [N, T] int.
    """
    t = jnp.arange(log_policy.shape[0])
    return log_policy[t[None], states[:, :-1], actions].sum(-1)


def maxent_nll(
    mdp: TabularMDP, reward: jax.Array, states: jax.Array, actions: jax.Array
) -> jax.Array:
    """Returns the mean over demos of -sum_t log pi_t(a_t | s_t), a scalar.

    Args:
      mdp: the MDP.
      reward: [S] or [S, A].
      states: [N, T+1] int demo states.
      actions: [N, T] int demo actions.
    """
    _check_demos(mdp, states, actions)
    _, log_policy = planning.soft_value_iteration(mdp, reward)
    return -jnp.mean(trajectory_log_likelihood(log_policy, states, actions))


def demo_visitation_counts(mdp: TabularMDP, states: jax.Array,
                           weights: jax.Array | None = None) -> jax.Array:
    """Returns the demos' mean discounted visitation counts mu_D, [S].

    Args:
      mdp: the MDP (for S, T and gamma).
      states: [N, T+1] int; the final state s_T collects no reward and is ignored.
      weights: [N] demo weights summing to 1 (default: uniform, 1/N); zeros mask
        padding demos out.
    """
    T1 = mdp.horizon + 1
    chex.assert_rank(states, 2, custom_message=f"states must be [N, T+1 = {T1}]")
    chex.assert_shape(states, (None, T1), custom_message=f"states must be [N, T+1 = {T1}]")
    discounts = planning.discounts(mdp, mdp.init.dtype)
    onehot = jax.nn.one_hot(states[:, :-1], mdp.num_states, dtype=mdp.init.dtype)
    if weights is None:
        return jnp.einsum("t,nts->s", discounts, onehot) / states.shape[0]
    chex.assert_shape(weights, (states.shape[0],),
                      custom_message=f"weights must be [N = {states.shape[0]}]")
    return jnp.einsum("n,t,nts->s", weights.astype(onehot.dtype), discounts, onehot)


def maxent_nll_from_visitations(
    mdp: TabularMDP, reward: jax.Array, demo_counts: jax.Array
) -> jax.Array:
    """Returns E_init[V_0] - <r, mu_D>, the MaxEnt loss given visitation counts.

    Args:
      mdp: the MDP.
      reward: [S] (then demo_counts is [S]) or [S, A] (then demo_counts is [S, A],
        state-action counts).
      demo_counts: discounted visitation counts of the demonstrations, e.g. from
        `demo_visitation_counts` or the expert's exact `planning.visitation_counts`.

    Returns:
      A scalar whose gradient in `reward` is E_pi[mu] - mu_D.
    """
    chex.assert_equal_shape([reward, demo_counts])
    values, _ = planning.soft_value_iteration(mdp, reward)
    return jnp.dot(mdp.init, values[0]) - jnp.sum(reward * demo_counts)


def expected_return(mdp: TabularMDP, reward: jax.Array, log_policy: jax.Array) -> jax.Array:
    """Returns E_{s_0 ~ init}[V^pi_0(s_0)] under `reward`, a scalar."""
    return jnp.dot(mdp.init, planning.policy_evaluation(mdp, reward, log_policy)[0])


def expected_value_difference(
    mdp: TabularMDP, true_reward: jax.Array, log_policy: jax.Array
) -> jax.Array:
    """Returns EVD = V_true(pi*_true) - V_true(pi) over the start distribution.

    Args:
      mdp: the MDP.
      true_reward: [S] or [S, A], the reward both values are computed under.
      log_policy: [T, S, A], the policy to score, e.g. the hard- or soft-optimal
        policy of a learned reward (see `evd_of_reward`).

    Returns:
      A scalar >= 0 (up to rounding); 0 means pi is optimal for the true reward.
    """
    optimal_values, _ = planning.hard_value_iteration(mdp, true_reward)
    return jnp.dot(mdp.init, optimal_values[0]) - expected_return(mdp, true_reward, log_policy)


def evd_of_reward(
    mdp: TabularMDP, true_reward: jax.Array, learned_reward: jax.Array, *, soft: bool = False
) -> jax.Array:
    """Returns the EVD of the hard- (default) or soft-optimal policy of a learned reward.

    A non-finite learned reward (e.g. a diverged adaptation) has no optimal policy and
    gives NaN: argmax over NaN values would silently pick action 0 and score it.
    """
    planner = planning.soft_value_iteration if soft else planning.hard_value_iteration
    _, log_policy = planner(mdp, learned_reward)
    evd = expected_value_difference(mdp, true_reward, log_policy)
    return jnp.where(jnp.isfinite(learned_reward).all(), evd, jnp.nan)


__all__ = [
    "trajectory_log_likelihood",
    "maxent_nll",
    "demo_visitation_counts",
    "maxent_nll_from_visitations",
    "expected_return",
    "expected_value_difference",
    "evd_of_reward",
]
