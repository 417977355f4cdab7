import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmandril import mdp as mdp_lib
from jmandril.mdp import TabularMDP, grid_mdp, oriented_grid_mdp


def test_grid_mdp_has_spriteworld_shapes_and_clips_at_the_border():
    m = grid_mdp(20, 20, moves=8, horizon=15)
    chex.assert_shape(m.next_state, (400, 8))
    chex.assert_shape(m.init, (400,))
    assert m.num_states == 400 and m.num_actions == 8 and m.horizon == 15
    np.testing.assert_allclose(m.init, 1 / 400)
    # From the top-left corner, up-left stays put and up-right slides right.
    assert int(m.next_state[0, mdp_lib.KING_MOVES.index((-1, -1))]) == 0
    assert int(m.next_state[0, mdp_lib.KING_MOVES.index((-1, 1))]) == 1
    assert int(m.next_state[0, mdp_lib.KING_MOVES.index((1, 1))]) == 21
    # An interior cell reaches its 8 distinct neighbours.
    s = 5 * 20 + 7
    assert sorted(np.asarray(m.next_state[s]).tolist()) == sorted(
        (5 + dy) * 20 + 7 + dx for dy, dx in mdp_lib.KING_MOVES
    )


def test_grid_mdp_mask_rule_forbids_off_grid_moves_and_stay_adds_an_action():
    m = grid_mdp(3, 4, moves=4, horizon=2, off_grid="mask", stay=True)
    chex.assert_shape(m.action_mask, (12, 5))
    assert m.action_mask[0].tolist() == [False, False, True, True, True]  # up, left off
    assert bool(m.action_mask[5].all())
    assert np.asarray(m.next_state[:, -1]).tolist() == list(range(12))


def test_oriented_grid_moves_forward_turns_and_respects_walls():
    free = np.ones((3, 3), bool)
    free[1, 2] = False
    m = oriented_grid_mdp(free, horizon=4)
    chex.assert_shape(m.next_state, (36, 3))

    def s(y, x, o):
        return (y * 3 + x) * 4 + "NESW".index(o)

    assert int(m.next_state[s(1, 1, "N"), mdp_lib.FORWARD]) == s(0, 1, "N")
    assert int(m.next_state[s(1, 1, "E"), mdp_lib.FORWARD]) == s(1, 1, "E")  # wall
    assert int(m.next_state[s(0, 0, "W"), mdp_lib.FORWARD]) == s(0, 0, "W")  # edge
    assert int(m.next_state[s(1, 1, "N"), mdp_lib.TURN_LEFT]) == s(1, 1, "W")
    assert int(m.next_state[s(1, 1, "W"), mdp_lib.TURN_RIGHT]) == s(1, 1, "N")
    assert float(m.init[s(1, 2, "N")]) == 0.0
    np.testing.assert_allclose(float(m.init.sum()), 1.0)


def test_mdp_is_a_pytree_with_static_horizon_and_discount():
    m = grid_mdp(2, 2, horizon=3, discount=0.9)
    leaves, treedef = jax.tree_util.tree_flatten(m)
    assert len(leaves) == 2  # init and next_state; horizon and discount are static
    rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
    assert rebuilt.horizon == 3 and rebuilt.discount == 0.9
    out = jax.jit(lambda m: m.init * m.horizon)(m)
    np.testing.assert_allclose(out, 0.75)


def test_from_transitions_accepts_a_valid_stochastic_mdp(tiny_stochastic):
    P, init, _ = tiny_stochastic
    m = TabularMDP.from_transitions(P, init, horizon=3, discount=0.5)
    assert not m.is_deterministic and m.num_actions == 2 and m.num_states == 3
    np.testing.assert_allclose(m.transition_matrix(), P)


_P = np.full((2, 1, 2), 0.5)
_INIT = np.array([0.5, 0.5])


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: TabularMDP.from_transitions(_P[0], _INIT, 2), "shape \\[S, A, S\\]"),
        (lambda: TabularMDP.from_transitions(_P, _INIT[:1], 2), "shape \\[S, A, S\\]"),
        (lambda: TabularMDP.from_transitions(_P, _INIT[None], 2), "init must have shape"),
        (
            lambda: TabularMDP.from_transitions(np.array([[[1.5, -0.5]]] * 2), _INIT, 2),
            "non-negative",
        ),
        (
            lambda: TabularMDP.from_transitions(np.full((2, 1, 2), 0.4), _INIT, 2),
            "rows must sum to 1",
        ),
        (lambda: TabularMDP.from_transitions(_P, [0.5, 0.6], 2), "init must sum to 1"),
        (lambda: TabularMDP.from_transitions(_P, [1.5, -0.5], 2), "negative"),
        (lambda: TabularMDP.from_transitions(_P, _INIT, 0), "horizon must be >= 1"),
        (lambda: TabularMDP.from_transitions(_P, _INIT, 2.0), "horizon must be a Python int"),
        (lambda: TabularMDP.from_transitions(_P, _INIT, 2, 1.5), "discount must lie in"),
        (lambda: TabularMDP.from_transitions(_P, _INIT, 2, -0.1), "discount must lie in"),
        (lambda: TabularMDP.from_next_states([[0], [2]], _INIT, 2), "indices must lie in"),
        (lambda: TabularMDP.from_next_states([[0], [-1]], _INIT, 2), "indices must lie in"),
        (lambda: TabularMDP.from_next_states([0, 1], _INIT, 2), "next_state must have shape"),
        (lambda: TabularMDP.from_next_states([[0.0], [1.0]], _INIT, 2), "integer"),
        (
            lambda: TabularMDP.from_next_states(
                [[0, 1], [1, 0]], _INIT, 2, action_mask=[[True, False], [False, False]]
            ),
            "at least one allowed action",
        ),
        (
            lambda: TabularMDP.from_next_states(
                [[0, 1], [1, 0]], _INIT, 2, action_mask=[True, True]
            ),
            "action_mask must have shape",
        ),
        (lambda: grid_mdp(0, 3, horizon=2), "grid size"),
        (lambda: grid_mdp(3, 3, moves=6, horizon=2), "moves must be"),
        (lambda: grid_mdp(3, 3, horizon=2, off_grid="wrap"), "off_grid"),
    ],
)
def test_bad_input_raises_a_value_error_naming_the_problem(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_validation_is_skipped_inside_jit_without_raising():
    # Values cannot be checked on tracers; building inside jit must still work.
    @jax.jit
    def build(init):
        m = TabularMDP.from_next_states(jnp.array([[0, 1], [1, 0]]), init, 2)
        return m.init.sum()

    assert float(build(jnp.array([0.5, 0.5]))) == 1.0
