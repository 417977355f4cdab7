"""Behavioural cloning and DAgger on one Houses environment (appendix D's baselines): a
policy net (Table 3's trunk, 5 logits per state) fitted by Adam to the demos' actions
from the Glorot init, its greedy policy scored; DAgger then rolls the policy out once a
round and labels its states with the expert's actions."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jmandril import nets, planning
from jmandril.envs.houses import task as task_lib
from jmandril.envs.houses.split import (
    HouseSplit,
    dummy_code,
    env_mdp,
    expert,
    finite_or_old,
    finite_scores,
    unless_diverged,
    wanted_steps,
)


def policy_net() -> nets.PanoramaNet:
    return nets.PanoramaNet(task_lib.NUM_HELD, outputs=5)


def _greedy(logits: jax.Array) -> jax.Array:
    """[T, S, A] log of the (stationary) greedy policy of logits [S, A]."""
    onehot = jax.nn.one_hot(jnp.argmax(logits, -1), logits.shape[-1])
    return jnp.broadcast_to(jnp.log(onehot), (task_lib.HORIZON,) + logits.shape)


@jax.jit
def policy_success(row: HouseSplit, logits: jax.Array) -> jax.Array:
    """Success rate of the greedy policy of logits [S, A] (NaN for non-finite logits)."""
    mdp = env_mdp(row)
    return unless_diverged(logits, task_lib.success_rate(mdp, row.success, _greedy(logits)))


@functools.cache
def _adam(lr: float) -> optax.GradientTransformation:
    return optax.adam(lr)


def _bc_loss(params, states, actions, weight, code):
    logits = policy_net().apply(params, code)[states]  # [M, A]
    nll = -jnp.take_along_axis(jax.nn.log_softmax(logits), actions[:, None], 1)[:, 0]
    return jnp.sum(weight * nll) / jnp.maximum(jnp.sum(weight), 1.0)


@jax.jit
def _bc_step(params, opt_state, states, actions, weight, code, lr):
    tx = optax.adam(lr)  # the rate an argument, as `_irl_step`'s
    grads = jax.grad(_bc_loss)(params, states, actions, weight, code)
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


@jax.jit
def _rollout_labels(key, params, row):
    """One greedy rollout from the start; its states [T] and the expert's actions [T]."""
    mdp = env_mdp(row)
    logits = policy_net().apply(params, row.code)
    states, _ = planning.sample_trajectories(key, mdp, _greedy(logits), 1)
    expert_log_pi, _ = expert(row.next_state, row.init, row.success)
    t = jnp.arange(task_lib.HORIZON)
    labels = jnp.argmax(expert_log_pi[t, states[0, :-1]], -1)
    return states[0, :-1], labels


@jax.jit
def _policy_success_of(params, row):
    return policy_success(row, policy_net().apply(params, row.code))


def clone(key: jax.Array, row: HouseSplit, *, num_demos: int, steps: int, lr: float,
          dagger_rounds: int = 0, dagger_steps: int = 0,
          score_steps=None) -> tuple[np.ndarray, np.ndarray]:
    """BC (dagger_rounds = 0) or DAgger on one environment: the greedy policy's success
    after 0 .. steps + dagger_rounds * dagger_steps Adam steps, [total + 1], or after
    each of `score_steps` only (the same values; the others are not computed), and
    whether it has diverged by then (as `adapt_irl`'s).

    The data set is fixed-size (demos, then one rollout per round, masked until
    filled) so that every update runs one compiled step. DAgger's rounds follow the
    BC steps, each rolling out the policy of that moment.
    """
    T = task_lib.HORIZON
    states = np.zeros((num_demos + dagger_rounds) * T, np.int32)
    actions = np.zeros_like(states)
    weight = np.zeros(states.size, np.float32)
    states[:num_demos * T] = np.asarray(row.demo_states[:num_demos, :-1]).ravel()
    actions[:num_demos * T] = np.asarray(row.demo_actions[:num_demos]).ravel()
    weight[:num_demos * T] = 1.0
    key_init, key_roll = jax.random.split(key)
    params = policy_net().init(key_init, dummy_code())
    tx = _adam(lr)
    opt_state = tx.init(params)
    wanted = wanted_steps(score_steps, steps + dagger_rounds * dagger_steps)
    scored = {}  # step -> success, at the wanted steps only (each costs a forward pass)
    taken = {}  # step -> whether it was taken (`_finite_or_old`)
    done = 0

    def score(params, k):
        if k in wanted:
            scored[k] = _policy_success_of(params, row)

    score(params, 0)

    def fit(params, opt_state, n):
        nonlocal done
        s, a, w = jnp.asarray(states), jnp.asarray(actions), jnp.asarray(weight)
        for _ in range(n):
            new = _bc_step(params, opt_state, s, a, w, row.code, jnp.float32(lr))
            (params, opt_state), taken[done + 1] = finite_or_old(new, (params, opt_state))
            done += 1
            score(params, done)
        return params, opt_state

    params, opt_state = fit(params, opt_state, steps)
    for r in range(dagger_rounds):
        visited, labels = _rollout_labels(jax.random.fold_in(key_roll, r), params, row)
        lo = (num_demos + r) * T
        states[lo:lo + T], actions[lo:lo + T], weight[lo:lo + T] = visited, labels, 1.0
        params, opt_state = fit(params, opt_state, dagger_steps)
    return finite_scores(scored, taken, wanted)
