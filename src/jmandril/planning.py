"""Finite-horizon planning on tabular MDPs: soft and hard value iteration,
visitations, policy evaluation and trajectory sampling.

Every function here is written for one MDP; batch over tasks with `jax.vmap` at the
call site (e.g. `jax.vmap(soft_value_iteration, in_axes=(None, 0))` for one shared
dynamics and a batch of rewards). Shape letters are defined in `jmandril.mdp`.

None is jitted: each traces into its caller's `jit`, `grad` or `vmap`, which is how the
library uses them. Called eagerly, every operation of the T-step scan dispatches on its
own, which is slow; for repeated calls from Python wrap them once, e.g.
`jax.jit(soft_value_iteration)` or `jax.jit(sample_trajectories, static_argnames="num")`
(`envs.gym.policy` and `prior` do).

Conventions (the same as `imitation`'s `mce_partition_fh` / `mce_occupancy_measures`):
  * values [T+1, S]: V_t for t = 0..T, with V_T = 0.
  * Q_t(s, a) = r(s, a) + gamma * E_{s'}[V_{t+1}(s')], for t = 0..T-1.
  * log_policy [T, S, A]: log pi_t(a | s).
  * state visitations [T+1, S]: row 0 is the initial distribution, row t+1 is row t
    pushed through pi_t and the dynamics.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jmandril.mdp import TabularMDP

# The log-probability written for masked actions. Finite on purpose: exp() of it is
# exactly 0, while sums such as pi * log pi stay 0 instead of 0 * -inf = NaN.
LOG_ZERO = -1e30


def _as_state_action(mdp: TabularMDP, reward: jax.Array) -> jax.Array:
    """Broadcasts a reward [S] or [S, A] to [S, A]."""
    num_states, num_actions = mdp.num_states, mdp.num_actions
    where = f"reward must be [S = {num_states}] or [S, A = {num_actions}]"
    if reward.ndim == 1:
        chex.assert_shape(reward, (num_states,), custom_message=where)
        return jnp.broadcast_to(reward[:, None], (num_states, num_actions))
    chex.assert_shape(reward, (num_states, num_actions), custom_message=where)
    return reward


def expected_next(mdp: TabularMDP, values: jax.Array) -> jax.Array:
    """Returns E_{s' ~ P(.|s, a)}[values(s')] as [S, A] for values [S].

    Deterministic dynamics use a gather; only stochastic ones touch [S, A, S].
    """
    if mdp.next_state is not None:
        return values[mdp.next_state]
    return jnp.einsum("sap,p->sa", mdp.transition, values)


def push_forward(mdp: TabularMDP, state_action: jax.Array) -> jax.Array:
    """Returns the next-state distribution [S] of a state-action measure [S, A]."""
    if mdp.next_state is not None:
        return jnp.zeros(mdp.num_states, state_action.dtype).at[mdp.next_state].add(state_action)
    return jnp.einsum("sa,sap->p", state_action, mdp.transition)


def _masked(mdp: TabularMDP, q: jax.Array) -> jax.Array:
    # -inf, not a large finite number, so that a very negative reward can never make a
    # masked action look as good as an allowed one. Every state keeps one allowed
    # action (checked when the MDP is built), so logsumexp never sees an all--inf row.
    if mdp.action_mask is None:
        return q
    return jnp.where(mdp.action_mask, q, -jnp.inf)


def _log_policy_from_q(mdp: TabularMDP, q: jax.Array) -> jax.Array:
    # log_softmax shifts by the row max before subtracting, which keeps float32
    # precise when |Q| is large (q - logsumexp(q) would cancel catastrophically).
    log_pi = jax.nn.log_softmax(q, axis=-1)
    if mdp.action_mask is None:
        return log_pi
    # The masked branch has a zero cotangent and the other branch is finite, so this
    # `where` cannot leak NaN into gradients of any order.
    return jnp.where(mdp.action_mask, log_pi, LOG_ZERO)


def soft_value_iteration(mdp: TabularMDP, reward: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Runs finite-horizon soft (MaxEnt) value iteration.

    V_t(s) = logsumexp_a Q_t(s, a), pi_t(a|s) = exp(Q_t(s, a) - V_t(s)).

    Args:
      mdp: the MDP.
      reward: [S] or [S, A] float.

    Returns:
      values: [T+1, S], with values[T] = 0.
      log_policy: [T, S, A].
    """
    r = _as_state_action(mdp, reward)
    v_end = jnp.zeros(mdp.num_states, r.dtype)

    def _backup(v_next, _):
        q = _masked(mdp, r + mdp.discount * expected_next(mdp, v_next))
        v = jax.nn.logsumexp(q, axis=-1)
        return v, (v, _log_policy_from_q(mdp, q))

    _, (values, log_policy) = jax.lax.scan(_backup, v_end, None, length=mdp.horizon, reverse=True)
    return jnp.concatenate([values, v_end[None]]), log_policy


def hard_value_iteration(mdp: TabularMDP, reward: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Runs finite-horizon optimal (max) value iteration.

    Args:
      mdp: the MDP.
      reward: [S] or [S, A] float.

    Returns:
      values: [T+1, S] optimal values, values[T] = 0.
      log_policy: [T, S, A] of a deterministic optimal policy: 0 at the first
        maximising action, LOG_ZERO elsewhere.
    """
    r = _as_state_action(mdp, reward)
    v_end = jnp.zeros(mdp.num_states, r.dtype)

    def _backup(v_next, _):
        q = _masked(mdp, r + mdp.discount * expected_next(mdp, v_next))
        best = jnp.argmax(q, axis=-1)
        log_pi = jnp.where(jax.nn.one_hot(best, mdp.num_actions, dtype=bool), 0.0, LOG_ZERO)
        return jnp.max(q, axis=-1), (jnp.max(q, axis=-1), log_pi.astype(r.dtype))

    _, (values, log_policy) = jax.lax.scan(_backup, v_end, None, length=mdp.horizon, reverse=True)
    return jnp.concatenate([values, v_end[None]]), log_policy


def _check_policy(mdp: TabularMDP, log_policy: jax.Array) -> None:
    chex.assert_shape(log_policy, (mdp.horizon, mdp.num_states, mdp.num_actions))


def state_visitations(mdp: TabularMDP, log_policy: jax.Array) -> jax.Array:
    """Returns the state distribution at every step, [T+1, S].

    Row 0 is `mdp.init`; row t+1 is row t pushed through pi_t and the dynamics. Rows
    are undiscounted probabilities; see `visitation_counts` for the discounted sum.
    """
    _check_policy(mdp, log_policy)

    def _push(d, log_pi_t):
        d_next = push_forward(mdp, d[:, None] * jnp.exp(log_pi_t))
        return d_next, d_next

    _, rows = jax.lax.scan(_push, mdp.init.astype(log_policy.dtype), log_policy)
    return jnp.concatenate([mdp.init[None].astype(log_policy.dtype), rows])


def state_action_visitations(mdp: TabularMDP, log_policy: jax.Array) -> jax.Array:
    """Returns P(s_t = s, a_t = a) for t = 0..T-1, [T, S, A]."""
    d = state_visitations(mdp, log_policy)
    return d[:-1, :, None] * jnp.exp(log_policy)


def visitation_counts(mdp: TabularMDP, log_policy: jax.Array) -> jax.Array:
    """Returns the expected discounted visitation counts E[mu_tau], [S].

    mu_tau(s) = sum_{t=0}^{T-1} gamma^t [s_t = s]: the T states at which reward is
    collected (the final state s_T collects none). This is the vector whose difference
    with the demonstrations' counts is the MaxEnt gradient (appendix Eq. 9).
    """
    d = state_visitations(mdp, log_policy)[:-1]
    return jnp.einsum("t,ts->s", discounts(mdp, d.dtype), d)


def discounts(mdp: TabularMDP, dtype=jnp.float32) -> jax.Array:
    """Returns gamma^t for t = 0..T-1, [T]."""
    return mdp.discount ** jnp.arange(mdp.horizon, dtype=dtype)


def policy_evaluation(mdp: TabularMDP, reward: jax.Array, log_policy: jax.Array) -> jax.Array:
    """Evaluates a time-varying policy under a reward.

    V^pi_t(s) = sum_a pi_t(a|s) [r(s, a) + gamma E V^pi_{t+1}(s')].

    Args:
      mdp: the MDP.
      reward: [S] or [S, A].
      log_policy: [T, S, A].

    Returns:
      values: [T+1, S], values[T] = 0.
    """
    _check_policy(mdp, log_policy)
    r = _as_state_action(mdp, reward)
    v_end = jnp.zeros(mdp.num_states, jnp.result_type(r, log_policy))

    def _backup(v_next, log_pi_t):
        q = r + mdp.discount * expected_next(mdp, v_next)
        v = jnp.sum(jnp.exp(log_pi_t) * q, axis=-1)
        return v, v

    _, values = jax.lax.scan(_backup, v_end, log_policy, reverse=True)
    return jnp.concatenate([values, v_end[None]])


def sample_trajectory(
    key: jax.Array, mdp: TabularMDP, log_policy: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Samples one trajectory from pi and the dynamics.

    Args:
      key: PRNG key, consumed.
      mdp: the MDP.
      log_policy: [T, S, A].

    Returns:
      states: [T+1] int32.
      actions: [T] int32.
    """
    _check_policy(mdp, log_policy)
    key_init, key_steps = jax.random.split(key)
    s0 = jax.random.categorical(key_init, jnp.log(mdp.init)).astype(jnp.int32)

    def _step(s, inputs):
        key_t, log_pi_t = inputs
        key_a, key_s = jax.random.split(key_t)
        a = jax.random.categorical(key_a, log_pi_t[s]).astype(jnp.int32)
        if mdp.next_state is not None:
            s_next = mdp.next_state[s, a]
        else:
            s_next = jax.random.categorical(key_s, jnp.log(mdp.transition[s, a]))
        return s_next.astype(jnp.int32), (s, a)

    keys = jax.random.split(key_steps, mdp.horizon)
    s_last, (states, actions) = jax.lax.scan(_step, s0, (keys, log_policy))
    return jnp.concatenate([states, s_last[None]]), actions


def sample_trajectories(
    key: jax.Array, mdp: TabularMDP, log_policy: jax.Array, num: int
) -> tuple[jax.Array, jax.Array]:
    """Samples `num` independent trajectories: states [N, T+1], actions [N, T]."""
    keys = jax.random.split(key, num)
    return jax.vmap(sample_trajectory, in_axes=(0, None, None))(keys, mdp, log_policy)


# --- Many rewards on one shared dynamics -----------------------------------------
#
# `jax.vmap` of the functions above puts the batch first, so the gather V[next_state]
# and the visitation scatter touch B strided elements per index on XLA:CPU, which is
# what dominates their cost. The function below is the same computation written with
# the batch as the trailing, contiguous axis, so each index moves one contiguous row
# of B floats. It is plain jnp (differentiable to any order) and is tested equal to
# the vmapped composition. It also never materialises the [B, T, S, A] policy: it
# keeps each step's row max and log-normaliser and recomputes the policy in the
# forward pass, which is exact to rounding (the same as `log_softmax`).


def _expected_next_batch_last(mdp: TabularMDP, values: jax.Array) -> jax.Array:
    """E[V(s')] as [S, A, B] for values [S, B]."""
    if mdp.next_state is not None:
        return values[mdp.next_state]
    return jnp.einsum("sap,pb->sab", mdp.transition, values)


def _push_forward_batch_last(mdp: TabularMDP, state_action: jax.Array) -> jax.Array:
    """Next-state measure [S, B] of a state-action measure [S, A, B]."""
    if mdp.next_state is not None:
        flat = state_action.reshape(-1, state_action.shape[-1])
        zeros = jnp.zeros((mdp.num_states, flat.shape[-1]), flat.dtype)
        return zeros.at[mdp.next_state.reshape(-1)].add(flat)
    return jnp.einsum("sab,sap->pb", state_action, mdp.transition)


# Chunking: one [S, A, B] array per step is 12.8 kB per task at S = 400, A = 8 in float32,
# so a batch of 1000 streams 13 MB through memory on every step of both scans. Taking the
# batch in chunks keeps each step's arrays in cache (128 tasks: 1.6 MB, against a 16 MB
# L3 and 0.5 MB of L2 per core here; 128 was the fastest of 64, 128, 256 and the whole
# batch on XLA:CPU at 1000 tasks, docs/benchmarks.md). A GPU wants the whole batch at
# once, so the default chunks on the CPU backend only.
CPU_CHUNK = 128


def batch_chunk(batch: int, chunk: int | None = None) -> int:
    """The chunk `soft_visitations_batched` takes a batch of `batch` tasks in: `chunk`
    (a positive int) if given, else `CPU_CHUNK` on the CPU backend and the whole batch
    elsewhere; never more than the batch."""
    if chunk is None:
        chunk = CPU_CHUNK if jax.default_backend() == "cpu" else batch
    if isinstance(chunk, bool) or not hasattr(chunk, "__index__") or chunk < 1:
        raise ValueError(f"chunk must be a positive int, got {chunk!r}.")  # ints, numpy's too
    return min(chunk.__index__(), batch)


def soft_visitations_batched(
    mdp: TabularMDP, rewards: jax.Array, *, chunk: int | None = None
) -> tuple[jax.Array, jax.Array]:
    """Soft value iteration and state visitations for many rewards on one MDP.

    Equal (to rounding) to `jax.vmap` of `soft_value_iteration` followed by
    `state_visitations`, but several times faster on CPU; see the note above.

    Args:
      mdp: the MDP shared by every task (not batched).
      rewards: [B, S] or [B, S, A] float.
      chunk: tasks solved together (a `lax.map` over chunks of the batch, padded);
        by default `CPU_CHUNK` on the CPU backend and the whole batch elsewhere.

    Returns:
      values: [B, T+1, S], with values[:, T] = 0.
      visitations: [B, T+1, S], row 0 the initial distribution.
    """
    num_states, num_actions = mdp.num_states, mdp.num_actions
    if rewards.ndim == 2:
        chex.assert_shape(rewards, (None, num_states))
        r = rewards.T[:, None, :]  # [S, 1, B]
    else:
        chex.assert_shape(rewards, (None, num_states, num_actions))
        r = rewards.transpose(1, 2, 0)  # [S, A, B]
    batch = rewards.shape[0]
    chunk = batch_chunk(batch, chunk)
    if chunk == batch:
        values, visitations = _soft_visitations_batch_last(mdp, r)
        return values.transpose(2, 0, 1), visitations.transpose(2, 0, 1)
    pad = (-batch) % chunk
    r = jnp.pad(r, ((0, 0), (0, 0), (0, pad)))  # zero rewards: finite, sliced off below
    chunks = r.reshape(*r.shape[:2], -1, chunk).transpose(2, 0, 1, 3)  # [N, S, A', c]
    values, visitations = jax.lax.map(lambda x: _soft_visitations_batch_last(mdp, x), chunks)

    def _tasks_first(x):  # [N, T+1, S, c] -> [B, T+1, S]
        return x.transpose(0, 3, 1, 2).reshape(-1, *x.shape[1:3])[:batch]

    return _tasks_first(values), _tasks_first(visitations)


def _soft_visitations_batch_last(mdp: TabularMDP, r: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`soft_visitations_batched` on rewards r [S, 1 or A, B]: values, visitations [T+1, S, B]."""
    num_states, batch = mdp.num_states, r.shape[-1]
    mask = None if mdp.action_mask is None else mdp.action_mask[:, :, None]

    def _q(v_next):
        q = r + mdp.discount * _expected_next_batch_last(mdp, v_next)  # [S, A, B]
        return q if mask is None else jnp.where(mask, q, -jnp.inf)

    def _backup(v_next, _):
        q = _q(v_next)
        top = jax.lax.stop_gradient(jnp.max(q, axis=1))  # [S, B]
        log_norm = jnp.log(jnp.sum(jnp.exp(q - top[:, None]), axis=1))  # [S, B]
        v = top + log_norm
        return v, (v, top, log_norm)

    v_end = jnp.zeros((num_states, batch), r.dtype)
    _, (values, tops, log_norms) = jax.lax.scan(
        _backup, v_end, None, length=mdp.horizon, reverse=True
    )
    values = jnp.concatenate([values, v_end[None]])  # [T+1, S, B]

    def _push(d, inputs):
        v_next, top, log_norm = inputs
        log_pi = _q(v_next) - top[:, None] - log_norm[:, None]
        d_next = _push_forward_batch_last(mdp, d[:, None] * jnp.exp(log_pi))
        return d_next, d_next

    d0 = jnp.broadcast_to(mdp.init.astype(r.dtype)[:, None], (num_states, batch))
    _, rows = jax.lax.scan(_push, d0, (values[1:], tops, log_norms))
    return values, jnp.concatenate([d0[None], rows])


__all__ = [
    "LOG_ZERO",
    "soft_value_iteration",
    "hard_value_iteration",
    "state_visitations",
    "state_action_visitations",
    "visitation_counts",
    "discounts",
    "policy_evaluation",
    "expected_next",
    "push_forward",
    "sample_trajectory",
    "sample_trajectories",
    "soft_visitations_batched",
    "batch_chunk",
    "CPU_CHUNK",
]
