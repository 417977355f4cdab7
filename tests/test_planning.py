import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import counts, enumerate_trajectories, reference_soft_vi
from jmandril import planning
from jmandril.mdp import TabularMDP, grid_mdp


def test_soft_value_iteration_matches_a_hand_computed_two_state_case():
    # Two states, two actions: a0 stays, a1 switches. r = [0, 1], T = 1 then T = 2.
    nxt = np.array([[0, 1], [1, 0]])
    r = jnp.array([0.0, 1.0])
    m1 = TabularMDP.from_next_states(nxt, [1.0, 0.0], horizon=1)
    v, lp = planning.soft_value_iteration(m1, r)
    # T = 1: Q_0(s, a) = r(s), so V_0 = r + log 2 and the policy is uniform.
    np.testing.assert_allclose(v, [[np.log(2), 1 + np.log(2)], [0, 0]], rtol=1e-12)
    np.testing.assert_allclose(lp, np.log(0.5))
    m2 = TabularMDP.from_next_states(nxt, [1.0, 0.0], horizon=2, discount=0.5)
    v, lp = planning.soft_value_iteration(m2, r)
    v1 = np.array([np.log(2), 1 + np.log(2)])
    q0 = np.array([[0 + 0.5 * v1[0], 0 + 0.5 * v1[1]], [1 + 0.5 * v1[1], 1 + 0.5 * v1[0]]])
    v0 = np.log(np.exp(q0).sum(1))
    np.testing.assert_allclose(v[0], v0, rtol=1e-12)
    np.testing.assert_allclose(lp[0], q0 - v0[:, None], rtol=1e-12)
    # From state 0 the switch (towards reward 1) is the likelier first action.
    assert float(lp[0, 0, 1]) > float(lp[0, 0, 0])


@pytest.mark.parametrize("discount", [1.0, 0.7])
@pytest.mark.parametrize("state_action_reward", [False, True])
def test_soft_vi_matches_an_independent_loop_implementation(
    tiny_stochastic, discount, state_action_reward
):
    P, init, r = tiny_stochastic
    if state_action_reward:
        r = np.random.default_rng(0).normal(size=P.shape[:2])
    m = TabularMDP.from_transitions(P, init, horizon=3, discount=discount)
    v, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    chex.assert_shape(v, (4, 3))
    chex.assert_shape(lp, (3, 3, 2))
    v_ref, lp_ref = reference_soft_vi(P, r, 3, discount)
    np.testing.assert_allclose(v, v_ref, rtol=1e-10)
    np.testing.assert_allclose(lp, lp_ref, rtol=1e-10, atol=1e-12)


def test_deterministic_gather_equals_the_dense_transition_tensor(tiny_deterministic):
    nxt, init, r = tiny_deterministic
    det = TabularMDP.from_next_states(nxt, init, horizon=3, discount=0.9)
    dense = TabularMDP.from_transitions(det.transition_matrix(), init, horizon=3, discount=0.9)
    for fn in (planning.soft_value_iteration, planning.hard_value_iteration):
        for a, b in zip(fn(det, jnp.asarray(r)), fn(dense, jnp.asarray(r)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-12)


def test_trajectory_probabilities_are_maxent_for_deterministic_dynamics(tiny_deterministic):
    # MaxEnt: P(tau | s0) = exp(sum_t r(s_t)) / exp(V_0(s0)) with V_0 the soft value.
    nxt, init, r = tiny_deterministic
    m = TabularMDP.from_next_states(nxt, init, horizon=3)
    v, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    P = np.asarray(m.transition_matrix())
    trajs = list(enumerate_trajectories(P, init, np.asarray(lp)))
    assert len(trajs) == 3**3  # start fixed, every action sequence
    for p, states, _ in trajs:
        expected = np.exp(r[states[:-1]].sum() - float(v[0, states[0]]))
        np.testing.assert_allclose(p, expected, rtol=1e-10)
    np.testing.assert_allclose(sum(p for p, _, _ in trajs), 1.0, rtol=1e-12)


@pytest.mark.parametrize("discount", [1.0, 0.8])
def test_visitations_match_brute_force_enumeration(tiny_stochastic, discount):
    P, init, r = tiny_stochastic
    m = TabularMDP.from_transitions(P, init, horizon=3, discount=discount)
    _, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    d = planning.state_visitations(m, lp)
    sa = planning.state_action_visitations(m, lp)
    mu = planning.visitation_counts(m, lp)
    chex.assert_shape(d, (4, 3))
    chex.assert_shape(sa, (3, 3, 2))
    d_ref, sa_ref, mu_ref = np.zeros((4, 3)), np.zeros((3, 3, 2)), np.zeros(3)
    for p, states, actions in enumerate_trajectories(P, init, np.asarray(lp)):
        d_ref[np.arange(4), states] += p
        sa_ref[np.arange(3), states[:-1], actions] += p
        mu_ref += p * counts(states, 3, discount)
    np.testing.assert_allclose(d, d_ref, rtol=1e-10)
    np.testing.assert_allclose(sa, sa_ref, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(mu, mu_ref, rtol=1e-10)
    np.testing.assert_allclose(d[0], init)


def test_visitations_equal_the_gradient_of_the_expected_soft_value(tiny_stochastic):
    P, init, r = tiny_stochastic
    m = TabularMDP.from_transitions(P, init, horizon=4, discount=0.9)
    grad = jax.grad(lambda r: m.init @ planning.soft_value_iteration(m, r)[0][0])(jnp.asarray(r))
    _, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    np.testing.assert_allclose(grad, planning.visitation_counts(m, lp), rtol=1e-10)


def test_expected_counts_jacobian_is_the_covariance_of_trajectory_counts(tiny_deterministic):
    # Appendix E: dE[mu]/dr = Cov[mu_tau], here with jax.jacfwd and enumeration.
    nxt, init, r = tiny_deterministic
    m = TabularMDP.from_next_states(nxt, init, horizon=3)

    def expected_counts(r):
        return planning.visitation_counts(m, planning.soft_value_iteration(m, r)[1])

    jac = jax.jacfwd(expected_counts)(jnp.asarray(r))
    chex.assert_shape(jac, (4, 4))
    _, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    P = np.asarray(m.transition_matrix())
    mean, second = np.zeros(4), np.zeros((4, 4))
    for p, states, _ in enumerate_trajectories(P, init, np.asarray(lp)):
        mu = counts(states, 4, 1.0)
        mean += p * mu
        second += p * np.outer(mu, mu)
    np.testing.assert_allclose(jac, second - np.outer(mean, mean), rtol=1e-9, atol=1e-12)


def test_hard_value_iteration_matches_the_best_action_sequence(tiny_deterministic):
    nxt, init, r = tiny_deterministic
    m = TabularMDP.from_next_states(nxt, init, horizon=3, discount=0.9)
    v, lp = planning.hard_value_iteration(m, jnp.asarray(r))
    chex.assert_shape(lp, (3, 4, 3))
    np.testing.assert_allclose(np.exp(lp).sum(-1), 1.0)  # deterministic policy
    uniform = np.full((3, 4, 3), np.log(1 / 3))
    P = np.asarray(m.transition_matrix())
    for s0 in range(4):
        start = np.eye(4)[s0]
        best = max(
            sum(0.9**t * r[st[t]] for t in range(3))
            for _, st, _ in enumerate_trajectories(P, start, uniform)
        )
        np.testing.assert_allclose(float(v[0, s0]), best, rtol=1e-12)
    # The hard policy achieves the optimal value.
    np.testing.assert_allclose(planning.policy_evaluation(m, jnp.asarray(r), lp), v, rtol=1e-12)


def test_policy_evaluation_matches_enumerated_expected_return(tiny_stochastic):
    P, init, r = tiny_stochastic
    m = TabularMDP.from_transitions(P, init, horizon=3, discount=0.8)
    lp = jax.nn.log_softmax(jax.random.normal(jax.random.key(0), (3, 3, 2)), -1)
    v = planning.policy_evaluation(m, jnp.asarray(r), lp)
    chex.assert_shape(v, (4, 3))
    ret = sum(
        p * counts(states, 3, 0.8) @ r
        for p, states, _ in enumerate_trajectories(P, init, np.asarray(lp))
    )
    np.testing.assert_allclose(float(init @ v[0]), ret, rtol=1e-10)


def test_sampled_trajectories_are_valid_and_match_the_visitations():
    m = grid_mdp(4, 4, moves=8, horizon=5)
    r = jax.random.normal(jax.random.key(1), (16,))
    _, lp = planning.soft_value_iteration(m, r)
    states, actions = planning.sample_trajectories(jax.random.key(2), m, lp, 20000)
    chex.assert_shape(states, (20000, 6))
    chex.assert_shape(actions, (20000, 5))
    chex.assert_type([states, actions], int)
    np.testing.assert_array_equal(m.next_state[states[:, :-1], actions], states[:, 1:])
    freq = np.stack([np.bincount(states[:, t], minlength=16) / 20000 for t in range(6)])
    d = planning.state_visitations(m, lp)
    np.testing.assert_allclose(freq, d, atol=0.015)
    # The same key gives the same sample; another key another.
    again, _ = planning.sample_trajectories(jax.random.key(2), m, lp, 20000)
    other, _ = planning.sample_trajectories(jax.random.key(3), m, lp, 20000)
    np.testing.assert_array_equal(states, again)
    assert not np.array_equal(states, other)


def test_stochastic_sampling_follows_the_transition_probabilities(tiny_stochastic):
    P, init, r = tiny_stochastic
    m = TabularMDP.from_transitions(P, init, horizon=2)
    _, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    states, _ = planning.sample_trajectories(jax.random.key(0), m, lp, 40000)
    freq = np.stack([np.bincount(states[:, t], minlength=3) / 40000 for t in range(3)])
    np.testing.assert_allclose(freq, planning.state_visitations(m, lp), atol=0.012)


def _masked_mdp(dtype):
    m = grid_mdp(3, 3, moves=8, horizon=6, off_grid="mask", dtype=dtype)
    return m


@pytest.mark.parametrize("scale", [1.0, 1e4, 1e30])
def test_no_nan_or_inf_with_masked_actions_and_very_negative_rewards(scale):
    m = _masked_mdp(jnp.float32)
    r = -scale * jnp.abs(jax.random.normal(jax.random.key(0), (9,), jnp.float32))
    demo_counts = jnp.full((9,), 6 / 9, jnp.float32)

    def loss(r):
        values, lp = planning.soft_value_iteration(m, r)
        d = planning.state_visitations(m, lp)
        return m.init @ values[0] - r @ demo_counts + jnp.sum(d**2)

    for x in (loss(r), jax.grad(loss)(r), jax.hessian(loss)(r)):
        assert bool(jnp.all(jnp.isfinite(x))), x
    _, lp = planning.soft_value_iteration(m, r)
    assert bool(jnp.all(jnp.isfinite(lp)))
    np.testing.assert_allclose(jnp.exp(lp).sum(-1), 1.0, rtol=1e-5)
    assert float(jnp.exp(lp)[0, 0, 0]) == 0.0  # up-left off the grid is masked


def test_masked_actions_get_zero_probability_and_zero_gradient():
    m = _masked_mdp(jnp.float64)
    r = jax.random.normal(jax.random.key(0), (9, 8))
    g = jax.grad(lambda r: m.init @ planning.soft_value_iteration(m, r)[0][0])(r)
    assert bool(jnp.all(jnp.where(m.action_mask, True, g == 0.0)))
    assert bool(jnp.all(jnp.isfinite(jax.hessian(
        lambda r: m.init @ planning.soft_value_iteration(m, r)[0][0])(r))))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_is_preserved(dtype):
    m = grid_mdp(3, 3, horizon=4, dtype=dtype)
    r = jnp.ones(9, dtype)
    v, lp = planning.soft_value_iteration(m, r)
    chex.assert_type([v, lp, planning.state_visitations(m, lp)], dtype)


def test_float32_is_the_default_without_x64():
    m = grid_mdp(3, 3, horizon=4)
    assert m.init.dtype == jnp.result_type(float)  # float64 here: the tests enable x64


def _solve(mdp, r):
    _, lp = planning.soft_value_iteration(mdp, r)
    return planning.state_visitations(mdp, lp)


def test_batched_equals_looped_and_compiles_once():
    m = grid_mdp(5, 5, horizon=6)
    rewards = jax.random.normal(jax.random.key(0), (3, 7, 25))
    # Two distinct function objects: chex counts traces per function.
    single = jax.jit(chex.assert_max_traces(lambda m, r: _solve(m, r), n=1))
    batched = jax.jit(
        jax.vmap(chex.assert_max_traces(lambda m, r: _solve(m, r), n=1), in_axes=(None, 0))
    )
    for batch in rewards:  # new values, same shapes: no retrace
        out = batched(m, batch)
        chex.assert_shape(out, (7, 7, 25))
        looped = jnp.stack([single(m, r) for r in batch])
        np.testing.assert_allclose(out, looped, rtol=1e-12)


def _vmapped_values_and_visitations(mdp, rewards):
    def one(r):
        values, lp = planning.soft_value_iteration(mdp, r)
        return values, planning.state_visitations(mdp, lp)

    return jax.vmap(one)(rewards)


def _batched_case(name, tiny_stochastic):
    P, init, _ = tiny_stochastic
    key = jax.random.key(5)
    if name == "masked grid, state rewards":
        return _masked_mdp(jnp.float64), jax.random.normal(key, (4, 9))
    if name == "clipped grid, state-action rewards":
        return grid_mdp(3, 4, horizon=5, discount=0.9), jax.random.normal(key, (3, 12, 8))
    return TabularMDP.from_transitions(P, init, horizon=4, discount=0.95), (
        jax.random.normal(key, (5, 3)))


@pytest.mark.parametrize("chunked", [False, True], ids=["whole batch", "padded chunks"])
@pytest.mark.parametrize(
    "name", ["masked grid, state rewards", "clipped grid, state-action rewards", "stochastic"]
)
def test_soft_visitations_batched_equals_vmap_in_values_and_derivatives(
    name, chunked, tiny_stochastic
):
    m, rewards = _batched_case(name, tiny_stochastic)
    batch, num_states = rewards.shape[0], m.num_states
    # A chunk one task short of the batch: two chunks, the last one padded.
    chunk = batch - 1 if chunked else None
    batched = functools.partial(planning.soft_visitations_batched, chunk=chunk)
    values, visits = batched(m, rewards)
    chex.assert_shape([values, visits], (batch, m.horizon + 1, num_states))
    ref_values, ref_visits = _vmapped_values_and_visitations(m, rewards)
    np.testing.assert_allclose(values, ref_values, atol=1e-12)
    np.testing.assert_allclose(visits, ref_visits, atol=1e-12)

    # A scalar that mixes both outputs nonlinearly; first and second order.
    weights = jax.random.normal(jax.random.key(6), (m.horizon + 1, num_states))

    def scalar(fn, r):
        v, d = fn(m, r)
        return jnp.sum(v[:, 0] * m.init) + jnp.sum(jnp.sin(d) * weights)

    def fast(r):
        return scalar(batched, r)

    def slow(r):
        return scalar(_vmapped_values_and_visitations, r)

    np.testing.assert_allclose(jax.grad(fast)(rewards), jax.grad(slow)(rewards), atol=1e-10)
    tangent = jax.random.normal(jax.random.key(7), rewards.shape)
    hvp_fast = jax.jvp(jax.grad(fast), (rewards,), (tangent,))[1]
    hvp_slow = jax.jvp(jax.grad(slow), (rewards,), (tangent,))[1]
    np.testing.assert_allclose(hvp_fast, hvp_slow, atol=1e-9)


def test_soft_visitations_batched_is_finite_and_precise_in_float32():
    m = _masked_mdp(jnp.float32)
    rewards = jnp.stack([
        -1e30 * jnp.abs(jax.random.normal(jax.random.key(0), (9,), jnp.float32)),
        1e4 * jax.random.normal(jax.random.key(1), (9,), jnp.float32),
        jax.random.normal(jax.random.key(2), (9,), jnp.float32),
    ])
    values, visits = planning.soft_visitations_batched(m, rewards)
    chex.assert_type([values, visits], jnp.float32)
    assert bool(jnp.all(jnp.isfinite(values))) and bool(jnp.all(jnp.isfinite(visits)))
    _, ref = _vmapped_values_and_visitations(m, rewards)
    np.testing.assert_allclose(visits, ref, atol=1e-6)
    np.testing.assert_allclose(visits.sum(-1), 1.0, rtol=1e-5)
    g = jax.grad(lambda r: jnp.sum(planning.soft_visitations_batched(m, r)[1] ** 2))(rewards)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_soft_visitations_batched_rejects_wrong_shapes():
    m = grid_mdp(3, 3, horizon=4)
    with pytest.raises(AssertionError):
        planning.soft_visitations_batched(m, jnp.ones((2, 8)))
    with pytest.raises(AssertionError):
        planning.soft_visitations_batched(m, jnp.ones((2, 9, 7)))
    for bad in (0, -3, 2.0, True):
        with pytest.raises(ValueError, match="chunk must be a positive int"):
            planning.soft_visitations_batched(m, jnp.ones((2, 9)), chunk=bad)
    assert planning.batch_chunk(5, 2) == 2 and planning.batch_chunk(5, 64) == 5
    assert planning.batch_chunk(5, np.int64(3)) == 3


def test_vmap_over_a_batch_of_stochastic_mdps(tiny_stochastic):
    P, init, r = tiny_stochastic
    rng = np.random.default_rng(1)
    mdps = [
        TabularMDP.from_transitions(rng.dirichlet(np.ones(3), (3, 2)), init, horizon=3)
        for _ in range(4)
    ]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *mdps)
    out = jax.vmap(lambda m: planning.soft_value_iteration(m, jnp.asarray(r))[0])(batch)
    for i, m in enumerate(mdps):
        np.testing.assert_allclose(out[i], planning.soft_value_iteration(m, jnp.asarray(r))[0])


def test_wrong_reward_and_policy_shapes_are_rejected():
    m = grid_mdp(3, 3, horizon=4)
    with pytest.raises(AssertionError):
        planning.soft_value_iteration(m, jnp.ones(8))
    with pytest.raises(AssertionError):
        planning.state_visitations(m, jnp.zeros((3, 9, 8)))
