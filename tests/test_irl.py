import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from conftest import counts, enumerate_trajectories
from jmandril import irl, planning
from jmandril.mdp import TabularMDP, grid_mdp


def _demos(m, r, key, num):
    _, lp = planning.soft_value_iteration(m, r)
    return planning.sample_trajectories(key, m, lp, num)


def test_nll_gradient_is_expected_minus_demo_counts(tiny_deterministic):
    # Eq. 9 with a fixed start: grad_r NLL = E_pi[mu] - mu_D, exactly.
    nxt, init, r = tiny_deterministic
    m = TabularMDP.from_next_states(nxt, init, horizon=3)
    other = jax.random.normal(jax.random.key(5), (4,))
    states, actions = _demos(m, other, jax.random.key(0), 9)
    grad = jax.grad(irl.maxent_nll, argnums=1)(m, jnp.asarray(r), states, actions)
    _, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    expected = sum(
        p * counts(st, 4, 1.0)
        for p, st, _ in enumerate_trajectories(np.asarray(m.transition_matrix()), init, lp)
    )
    demo = np.mean([counts(s, 4, 1.0) for s in np.asarray(states)], 0)
    np.testing.assert_allclose(grad, expected - demo, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(irl.demo_visitation_counts(m, states), demo, rtol=1e-12)


def test_nll_gradient_on_stochastic_dynamics_holds_in_expectation_over_demos(tiny_stochastic):
    # Weight every trajectory of a demonstrator policy by its probability: the
    # expected gradient is E_pi[mu] - E_demo[mu] (causal MaxEnt, Ziebart 2010).
    P, init, r = tiny_stochastic
    m = TabularMDP.from_transitions(P, init, horizon=3)
    demo_lp = np.asarray(jax.nn.log_softmax(jax.random.normal(jax.random.key(1), (3, 3, 2))))
    trajs = list(enumerate_trajectories(P, init, demo_lp))
    grad_fn = jax.jit(jax.grad(irl.maxent_nll, argnums=1))
    mean_grad = sum(
        p * grad_fn(m, jnp.asarray(r), jnp.asarray(s[None]), jnp.asarray(a[None]))
        for p, s, a in trajs
    )
    _, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    demo_mu = sum(p * counts(s, 3, 1.0) for p, s, _ in trajs)
    np.testing.assert_allclose(
        mean_grad, planning.visitation_counts(m, lp) - demo_mu, rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize("discount", [1.0, 0.9])
def test_visitation_loss_gradient_is_exactly_expected_minus_demo_counts(tiny_stochastic, discount):
    P, init, r = tiny_stochastic
    m = TabularMDP.from_transitions(P, init, horizon=4, discount=discount)
    demo = jnp.array([1.0, 2.5, 0.5]) * (1 + discount) / 2
    grad = jax.grad(irl.maxent_nll_from_visitations, argnums=1)(m, jnp.asarray(r), demo)
    _, lp = planning.soft_value_iteration(m, jnp.asarray(r))
    expected = sum(
        p * counts(s, 3, discount) for p, s, _ in enumerate_trajectories(P, init, np.asarray(lp))
    )
    np.testing.assert_allclose(grad, expected - demo, rtol=1e-10)


def test_visitation_loss_and_nll_agree_up_to_a_constant_for_fixed_starts(tiny_deterministic):
    nxt, init, r = tiny_deterministic
    m = TabularMDP.from_next_states(nxt, init, horizon=3)
    states, actions = _demos(m, jnp.zeros(4), jax.random.key(0), 5)
    mu_d = irl.demo_visitation_counts(m, states)
    for r_i in (jnp.asarray(r), jnp.asarray(r) * 3.0 - 1.0):
        np.testing.assert_allclose(
            irl.maxent_nll(m, r_i, states, actions),
            irl.maxent_nll_from_visitations(m, r_i, mu_d),
            rtol=1e-10,
        )


def test_demo_shapes_are_checked():
    m = grid_mdp(3, 3, horizon=4)
    with pytest.raises(AssertionError):
        irl.maxent_nll(m, jnp.zeros(9), jnp.zeros((2, 4), int), jnp.zeros((2, 4), int))
    with pytest.raises(AssertionError):
        irl.maxent_nll_from_visitations(m, jnp.zeros(9), jnp.zeros(8))


def test_evd_is_zero_for_the_true_reward_and_matches_enumeration(tiny_deterministic):
    nxt, init, r = tiny_deterministic
    init = np.full(4, 0.25)
    m = TabularMDP.from_next_states(nxt, init, horizon=3, discount=0.9)
    r = jnp.asarray(r)
    assert abs(float(irl.evd_of_reward(m, r, r))) < 1e-12
    learned = -r
    evd = irl.evd_of_reward(m, r, learned)
    soft_evd = irl.evd_of_reward(m, r, learned, soft=True)
    assert float(evd) > 0 and float(soft_evd) > 0
    # Brute force: best return minus the return of the learned hard policy.
    _, lp = planning.hard_value_iteration(m, learned)
    P = np.asarray(m.transition_matrix())
    uniform = np.full((3, 4, 3), np.log(1 / 3))
    best = sum(
        0.25 * max(
            counts(st, 4, 0.9) @ np.asarray(r)
            for _, st, _ in enumerate_trajectories(P, np.eye(4)[s0], uniform)
        )
        for s0 in range(4)
    )
    got = sum(p * counts(st, 4, 0.9) @ np.asarray(r)
              for p, st, _ in enumerate_trajectories(P, init, np.asarray(lp)))
    np.testing.assert_allclose(float(evd), best - got, rtol=1e-10)


def test_evd_is_nonnegative_for_random_rewards_and_batches_under_vmap():
    m = grid_mdp(6, 6, horizon=8)
    true = jax.random.normal(jax.random.key(0), (36,))
    learned = jax.random.normal(jax.random.key(1), (16, 36))
    evd = jax.vmap(irl.evd_of_reward, in_axes=(None, None, 0))(m, true, learned)
    chex.assert_shape(evd, (16,))
    assert bool(jnp.all(evd >= -1e-9))


def test_evd_of_a_non_finite_reward_is_nan_not_the_score_of_action_0():
    m = grid_mdp(4, 4, horizon=5)
    true = -jnp.ones(16)  # every policy is optimal: action 0 would score EVD 0
    for bad in (jnp.full(16, jnp.nan), jnp.zeros(16).at[3].set(jnp.inf)):
        for soft in (False, True):
            assert bool(jnp.isnan(irl.evd_of_reward(m, true, bad, soft=soft)))


def _features(key):
    return jax.random.normal(key, (9, 4))


def _reward_model(theta, feats):
    # A small nonlinear reward model, so the second-order term is not trivial.
    hidden = jnp.tanh(feats @ theta["w1"])
    return hidden @ theta["w2"]


def test_second_order_derivative_through_one_inner_step_matches_finite_differences():
    m = grid_mdp(3, 3, moves=8, horizon=4, discount=0.95)
    feats = _features(jax.random.key(0))
    k1, k2, k3 = jax.random.split(jax.random.key(1), 3)
    theta = {"w1": 0.5 * jax.random.normal(k1, (4, 3)), "w2": jax.random.normal(k2, (3,))}
    tr_s, tr_a = _demos(m, feats[:, 0], k3, 3)
    te_s, te_a = _demos(m, feats[:, 0], jax.random.fold_in(k3, 1), 3)
    beta = 0.3

    def meta_loss(theta):
        inner = jax.grad(lambda th: irl.maxent_nll(m, _reward_model(th, feats), tr_s, tr_a))
        phi = jax.tree_util.tree_map(lambda p, g: p - beta * g, theta, inner(theta))
        return irl.maxent_nll(m, _reward_model(phi, feats), te_s, te_a)

    grad = jax.grad(meta_loss)(theta)
    flat, unravel = ravel_pytree(theta)
    eps = 1e-6
    loss = jax.jit(meta_loss)  # one compile for the 2 x 15 evaluations
    fd = np.array([
        (loss(unravel(flat + eps * e)) - loss(unravel(flat - eps * e))) / (2 * eps)
        for e in np.eye(flat.size)
    ])
    np.testing.assert_allclose(ravel_pytree(grad)[0], fd, rtol=1e-6, atol=1e-8)

    # The first-order approximation differs: the second-order term matters here.
    def first_order(theta):
        inner = jax.grad(lambda th: irl.maxent_nll(m, _reward_model(th, feats), tr_s, tr_a))
        g = jax.lax.stop_gradient(inner(theta))
        phi = jax.tree_util.tree_map(lambda p, g: p - beta * g, theta, g)
        return irl.maxent_nll(m, _reward_model(phi, feats), te_s, te_a)

    fo = ravel_pytree(jax.grad(first_order)(theta))[0]
    assert float(jnp.abs(fo - fd).max()) > 1e-3


def test_shape_errors_name_the_argument_and_its_shape():
    mdp = grid_mdp(3, 3, moves=4, horizon=8)
    with pytest.raises(AssertionError, match=r"states must be \[N, T\+1 = 9\]"):
        irl.maxent_nll(mdp, jnp.zeros(9), jnp.zeros((2, 8), jnp.int32),
                       jnp.zeros((2, 8), jnp.int32))
    with pytest.raises(AssertionError, match=r"actions must be \[N = 2, T = 8\]"):
        irl.maxent_nll(mdp, jnp.zeros(9), jnp.zeros((2, 9), jnp.int32),
                       jnp.zeros((2, 7), jnp.int32))
    with pytest.raises(AssertionError, match=r"reward must be \[S = 9\] or \[S, A = 4\]"):
        planning.soft_value_iteration(mdp, jnp.zeros(7))
