"""gymnasium toy-text and MiniGrid environments as TabularMDPs, checked against stepping
the real environments, and trajectories in the ecosystem's formats as demos."""

import chex
import gymnasium
import jax
import numpy as np
import pytest
from minigrid.wrappers import FullyObsWrapper

from jmandril import irl, planning
from jmandril.envs import gym as G

TOY_TEXT = [("FrozenLake-v1", {}), ("FrozenLake-v1", {"is_slippery": False}),
            ("CliffWalking-v1", {}), ("Taxi-v4", {})]


def _live_states(g):
    """States reachable from the start without passing a terminal one."""
    P = np.asarray(g.mdp.transition)
    reach = np.asarray(g.mdp.init) > 0
    while True:
        grown = reach | (P[reach & ~g.terminal].sum((0, 1)) > 0)
        if (grown == reach).all():
            return np.flatnonzero(reach)
        reach = grown


@pytest.mark.parametrize("name,kw", TOY_TEXT)
def test_toy_text_transitions_match_stepping_the_real_environment(name, kw):
    g = G.from_toy_text(name, horizon=10, **kw)
    env = gymnasium.make(name, **kw).unwrapped
    env.reset(seed=0)
    S, A = g.num_states, g.mdp.num_actions
    chex.assert_shape(g.mdp.transition, (S, A, S))
    chex.assert_shape([g.reward], [(S, A)])
    P = np.asarray(g.mdp.transition, np.float64)
    draws = 400 if kw.get("is_slippery", name.startswith("FrozenLake")) else 1
    for s in _live_states(g)[:120]:
        if g.terminal[s]:
            continue
        for a in range(A):
            counts = np.zeros(S)
            rewards = []
            for _ in range(draws):
                env.s = int(s)
                s2, r, terminated, truncated, _ = env.step(a)
                counts[s2] += 1
                rewards.append(r)
                assert terminated == bool(g.terminal[s2]), (s, a, s2)  # ends where it says
                assert not truncated
            freq = counts / draws
            # Deterministic moves exactly; slippery ones within sampling error
            # (400 draws: s.e. <= 0.025, so 0.1 is 4 s.e.).
            np.testing.assert_allclose(freq, P[s, a], atol=0.1 if draws > 1 else 0)
            assert np.mean(rewards) == pytest.approx(g.reward[s, a], abs=0.15 if draws > 1
                                                     else 0)
    # Terminal states absorb with reward 0; the start distribution is the env's.
    for s in np.flatnonzero(g.terminal):
        np.testing.assert_array_equal(P[s, :, s], 1.0)
        assert (g.reward[s] == 0).all()
    starts = np.zeros(S)
    for i in range(300):
        starts[env.reset(seed=i)[0]] += 1
    assert set(np.flatnonzero(starts)) <= set(np.flatnonzero(np.asarray(g.mdp.init)))


MINIGRID = ["MiniGrid-Empty-5x5-v0", "MiniGrid-LavaGapS5-v0", "MiniGrid-DoorKey-5x5-v0",
            "MiniGrid-FourRooms-v0"]


@pytest.mark.parametrize("name", MINIGRID)
def test_minigrid_states_and_moves_match_stepping_the_real_environment(name):
    g = G.from_minigrid(name, horizon=12, seed=3)
    env = FullyObsWrapper(gymnasium.make(name))
    env.reset(seed=3)
    base = env.unwrapped
    table = np.asarray(g.mdp.next_state)
    S = g.num_states
    chex.assert_shape(table, (S, len(G.MINIGRID_ACTIONS)))
    chex.assert_shape(g.inputs, (S, base.width, base.height, 3))
    actions = [getattr(base.actions, a) for a in G.MINIGRID_ACTIONS]
    for i, (x, y, d) in enumerate(g.poses.tolist()):
        base.agent_pos, base.agent_dir = (x, y), d
        # The net's input is what FullyObsWrapper shows in that pose.
        np.testing.assert_array_equal(g.inputs[i], env.observation({})["image"])
        if g.terminal[i]:
            np.testing.assert_array_equal(table[i], i)
            continue
        for k, a in enumerate(actions):
            base.agent_pos, base.agent_dir, base.step_count = (x, y), d, 0
            _, r, terminated, _, _ = base.step(a)
            j = g.state_of(*map(int, base.agent_pos), int(base.agent_dir))
            assert table[i, k] == j, (name, (x, y, d), G.MINIGRID_ACTIONS[k])
            assert terminated == bool(g.terminal[j])
            assert (r > 0) == (g.reward[i, k] > 0)
    assert np.asarray(g.mdp.init).sum() == pytest.approx(1.0)


def _sampled(g, n=4, seed=0):
    _, log_pi = planning.soft_value_iteration(g.mdp, np.asarray(g.reward.max(1), np.float32))
    states, actions = planning.sample_trajectories(jax.random.key(seed), g.mdp, log_pi, n)
    return np.asarray(states), np.asarray(actions)


def test_trajectories_convert_both_ways_and_feed_the_irl_loss():
    g = G.from_toy_text("CliffWalking-v1", horizon=20, dtype=np.float32)
    states, actions = _sampled(g)
    trajs = G.to_trajectories(g, states, actions)
    assert all(isinstance(t, G.Trajectory) and t.obs.size == t.acts.size + 1 for t in trajs)
    back_s, back_a = G.demo_states(g, trajs)
    np.testing.assert_array_equal(back_s, states)
    # Padding after a terminal state is the absorbing state with action 0.
    cut = [t.acts.size for t in trajs]
    for row, n in zip(back_a, cut, strict=True):
        assert (row[n:] == 0).all()
    np.testing.assert_array_equal(np.where(back_a == 0, 0, back_a),
                                  np.where(back_a == 0, 0, actions))
    # Dicts and (obs, acts) pairs, e.g. from a gymnasium rollout, read the same.
    dicts = [{"observations": t.obs.tolist(), "actions": t.acts.tolist()} for t in trajs]
    np.testing.assert_array_equal(G.demo_states(g, dicts)[0], states)
    counts = irl.demo_visitation_counts(g.mdp, back_s)
    chex.assert_shape(counts, (g.num_states,))


def test_a_gymnasium_rollout_is_a_demo():
    env = gymnasium.make("CliffWalking-v1")
    g = G.from_toy_text(env, horizon=30)
    obs, _ = env.reset(seed=0)
    path, acts = [obs], []
    for a in [0] + [1] * 11 + [2]:  # up, right along the top of the cliff, down
        obs, _, terminated, _, _ = env.step(a)
        path.append(obs)
        acts.append(a)
        if terminated:
            break
    assert terminated
    states, actions = G.demo_states(g, [(path, acts)])
    chex.assert_shape([states, actions], [(1, 31), (1, 30)])
    assert (states[0, len(path):] == path[-1]).all()


def test_minigrid_trajectories_take_poses():
    g = G.from_minigrid("MiniGrid-Empty-5x5-v0", horizon=8)
    start = g.poses[int(np.argmax(np.asarray(g.mdp.init)))]
    x, y, d = start.tolist()  # (1, 1) facing east in Empty-5x5
    obs = [(x, y, d), (x + 1, y, d), (x + 2, y, d), (x + 2, y, (d + 1) % 4),
           (x + 2, y + 1, (d + 1) % 4), (x + 2, y + 2, (d + 1) % 4)]
    acts = [2, 2, 1, 2, 2]  # forward, forward, right, forward, forward: onto the goal
    states, _ = G.demo_states(g, [G.Trajectory(np.array(obs), np.array(acts))])
    assert g.terminal[states[0, 5]] and (states[0, 5:] == states[0, 5]).all()


@pytest.mark.parametrize("traj,match", [
    (([0, 99], [0]), r"trajectory 0, step 1: state 99 is not in \[0, 48\)"),
    (([36, 24], [7]), r"trajectory 0, step 0: action 7 is not an action"),
    (([36, 24, 30], [0, 0]), r"trajectory 0, step 1: action 0 cannot take state 24 to state 30"),
    (([36] * 32, [0] * 31), r"trajectory 0 has 31 actions, beyond the horizon T = 30"),
    (([36, 24], [0]), r"trajectory 0 ends after 1 of T = 30 steps in state 24, which is not"),
    (([36, 24], [0, 0]), r"trajectory 0: obs must hold one more entry than acts"),
    ((["a", "b"], [0]), r"trajectory 0: observation 'a' is not a state index"),
    ({"o": [1]}, r"needs 'obs' and 'acts'"),
])
def test_bad_trajectories_are_rejected_with_the_step_named(traj, match):
    g = G.from_toy_text("CliffWalking-v1", horizon=30)
    with pytest.raises(G.TrajectoryError, match=match):
        G.demo_states(g, [traj])


def test_demos_out_of_range_are_refused_on_the_way_back():
    g = G.from_toy_text("CliffWalking-v1", horizon=3)
    with pytest.raises(G.TrajectoryError, match=r"demo 0, step 2: state 48 is not in"):
        G.to_trajectories(g, np.array([[36, 24, 48, 48]]), np.zeros((1, 3), int))
    with pytest.raises(G.TrajectoryError, match=r"states must be \[N, T\+1\]"):
        G.to_trajectories(g, np.array([[36, 24]]), np.zeros((1, 1), int))


def test_environments_that_cannot_be_tabular_say_why():
    with pytest.raises(ValueError, match="no transition table `P`"):
        G.from_toy_text("CartPole-v1", horizon=5)
    with pytest.raises(ValueError, match="is not a MiniGrid environment"):
        G.from_minigrid("CliffWalking-v1", horizon=5)
    with pytest.raises(ValueError, match="init must be"):
        G.from_minigrid("MiniGrid-Empty-5x5-v0", horizon=5, init="anywhere")


def test_a_minigrid_observation_dict_gets_a_short_error_that_says_what_to_record():
    g = G.from_minigrid("MiniGrid-Empty-5x5-v0", horizon=5)
    obs = {"image": np.zeros((7, 7, 3), np.uint8), "direction": 0, "mission": "get to the goal"}
    with pytest.raises(G.TrajectoryError) as info:
        G.demo_states(g, [([obs, obs], [0])])
    message = str(info.value)
    assert "holds no agent pose" in message and "agent_pos" in message and len(message) < 300
    with pytest.raises(G.TrajectoryError, match=r"observation \[\[0\.0, 0\.0, .*\.\.\. is "
                                                 r"not a state index"):
        G.demo_states(G.from_toy_text("CliffWalking-v1", horizon=30),
                      [([np.zeros((10, 10)), 1], [0])])


def test_the_reward_comes_in_the_mdps_dtype():
    for g in (G.from_toy_text("FrozenLake-v1", horizon=5),
              G.from_minigrid("MiniGrid-Empty-5x5-v0", horizon=5)):
        assert g.reward.dtype == g.mdp.init.dtype  # float32 unless x64 is on (as in tests)


def test_a_rewards_policy_predicts_in_the_real_environment_and_bad_inputs_are_named():
    # The true reward's hard-optimal policy walks CliffWalking to its goal along the cliff.
    env = gymnasium.make("CliffWalking-v1")
    g = G.from_toy_text(env, horizon=20)
    pi = G.policy(g, g.reward, soft=False)
    obs, _ = env.reset(seed=0)
    state, total, steps = None, 0.0, 0
    for _ in range(20):
        action, state = pi.predict(obs, state, deterministic=True)
        obs, r, terminated, _, _ = env.step(action)
        total, steps = total + r, steps + 1
        if terminated:
            break
    assert terminated and steps == 13 and total == -13.0 and state == 13
    assert g.current_state(env) == obs  # toy-text's own state, through the wrappers
    # Soft: sampled, seeded, and the probabilities are the planner's.
    soft = G.policy(g, g.reward, seed=3)
    _, log_pi = planning.soft_value_iteration(g.mdp, g.reward)
    np.testing.assert_allclose(soft.probabilities(36, 2), np.exp(log_pi[2, 36]), rtol=1e-6)
    np.testing.assert_allclose(soft.probabilities(36, 99), np.exp(log_pi[-1, 36]), rtol=1e-6)
    draws = [G.policy(g, g.reward, seed=3).predict(36)[0] for _ in range(2)]
    assert draws[0] == draws[1]
    # MiniGrid: observations are dicts, so the state is read from the environment.
    mg = FullyObsWrapper(gymnasium.make("MiniGrid-Empty-5x5-v0"))
    gm = G.from_minigrid(mg, horizon=8)
    obs, _ = mg.reset(seed=0)
    pim = G.policy(gm, gm.reward, soft=False, obs_to_state=lambda o: gm.current_state(mg))
    state, reward = None, 0.0
    for _ in range(8):
        action, state = pim.predict(obs, state, deterministic=True)
        obs, reward, terminated, _, _ = mg.step(action)
        if terminated:
            break
    assert terminated and reward > 0
    with pytest.raises(ValueError, match=r"reward must be \[S = 48\] or \[S, A = 48, 4\]"):
        G.policy(g, np.zeros(5))
    with pytest.raises(ValueError, match="non-finite"):
        G.policy(g, np.full(48, np.nan))
    with pytest.raises(ValueError, match="obs 99 is state 99, not one of this policy's 48 states"):
        pi.predict(99)
    with pytest.raises(TypeError, match="no agent_pos / agent_dir"):
        gm.current_state(env)
    with pytest.raises(TypeError, match="no current state `s`"):
        g.current_state(mg)


def test_a_terminal_state_can_allow_one_action_so_soft_planning_credits_it_nothing():
    for build in (lambda k: G.from_toy_text("FrozenLake-v1", horizon=6, terminal_actions=k),
                  lambda k: G.from_minigrid("MiniGrid-Empty-5x5-v0", horizon=6,
                                            terminal_actions=k)):
        every, one = build("all"), build("one")
        A = every.mdp.num_actions
        ends = np.flatnonzero(one.terminal)
        values_all, _ = planning.soft_value_iteration(every.mdp, every.reward)
        values_one, log_pi = planning.soft_value_iteration(one.mdp, one.reward)
        t = np.arange(7)[:, None]
        # An absorbing state earns log|A| a remaining step with every action, 0 with one.
        np.testing.assert_allclose(values_all[:, ends], (6 - t) * np.log(A) + 0 * ends,
                                   rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(values_one[:, ends], 0.0, atol=1e-6)
        np.testing.assert_allclose(np.exp(log_pi[:, ends, 0]), 1.0, atol=1e-6)
        live = np.flatnonzero(~one.terminal)
        np.testing.assert_array_equal(np.asarray(one.mdp.action_mask)[live], True)
    # A demo that acts in a terminal state with another action is refused there.
    g = G.from_toy_text("FrozenLake-v1", horizon=6, is_slippery=False, terminal_actions="one")
    hole = int(np.flatnonzero(g.terminal)[0])
    with pytest.raises(G.TrajectoryError, match=r"step 0: action 2 is not allowed in "
                                                 rf"terminal state {hole}"):
        G.demo_states(g, [([hole, hole], [2])])
    with pytest.raises(ValueError, match=r"terminal_actions must be one of \('all', 'one'\)"):
        G.from_toy_text("FrozenLake-v1", horizon=6, terminal_actions="none")
