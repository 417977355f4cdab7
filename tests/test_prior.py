"""The Python API for a prior over intent (fit_prior / adapt / maxent_irl) on a small
synthetic family whose goal lives only in the reward."""

import dataclasses
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from jmandril import mdp as mdp_lib
from jmandril import planning
from jmandril import prior as P

SIZE, T, KINDS = 5, 8, 3


def _task(rng, goal: int, key, demos: int = 3) -> P.Task:
    """A 5 x 5 grid with objects of KINDS kinds on random cells; the reward is 1 on the
    cells of kind `goal`. inputs [S, KINDS]: which kind of object a cell holds."""
    S = SIZE * SIZE
    kinds = rng.integers(0, KINDS + 1, S)  # KINDS: an empty cell
    inputs = np.eye(KINDS + 1, dtype=np.float32)[kinds][:, :KINDS]
    reward = (kinds == goal).astype(np.float32)
    mdp = mdp_lib.grid_mdp(SIZE, SIZE, moves=4, horizon=T, stay=True,
                           init=np.full(S, 1.0 / S), dtype=jnp.float32)
    _, log_pi = planning.soft_value_iteration(mdp, 5.0 * reward)
    states, _ = planning.sample_trajectories(key, mdp, log_pi, demos)
    return P.Task(mdp=mdp, inputs=jnp.asarray(inputs), demos=states), reward


class Linear(nn.Module):
    @nn.compact
    def __call__(self, x):
        return nn.Dense(1)(x)[:, 0]


@pytest.fixture(scope="module")
def family():
    rng = np.random.default_rng(0)
    # Training tasks ask for kind 0 or 1; the prior should learn "objects are goals,
    # empty cells are not" and leave which kind to the demo.
    train = [_task(rng, i % 2, jax.random.key(i))[0] for i in range(16)]
    test = [_task(rng, i % 2, jax.random.key(100 + i)) for i in range(8)]
    return train, test


def _gap(r, goal) -> float:
    """The goal's cells above the others: the mean reward gap over the spread."""
    return float((r[goal].mean() - r[~goal].mean()) / (r.std() + 1e-6))


def test_fit_prior_lowers_the_meta_loss_and_adapting_ranks_the_goal_first(family):
    train, test = family
    cfg = P.PriorConfig(meta_steps=60, batch_size=4, inner_steps=2, inner_lr=0.5,
                        outer_lr=0.05, train_demos=1)
    p = P.fit_prior(train, Linear(), cfg, jax.random.key(0), progress=False)
    chex.assert_shape(p.losses, (60,))
    assert p.losses[-10:].mean() < p.losses[:10].mean()
    again = P.fit_prior(train, Linear(), cfg, jax.random.key(0), progress=False)
    chex.assert_trees_all_equal(p.params, again.params)  # same key, same numbers
    adapted, scratch = [], []
    for task, reward in test:
        one = task.demos[:1]
        _, r = P.adapt(p, task, one, steps=2)
        chex.assert_shape(r, (SIZE * SIZE,))
        _, r0 = P.maxent_irl(Linear(), task, one, key=jax.random.key(1), steps=2, lr=0.05)
        adapted.append(_gap(np.asarray(r), reward > 0))
        scratch.append(_gap(np.asarray(r0), reward > 0))
    assert np.mean(adapted) > 0.5
    assert np.mean(adapted) > np.mean(scratch)


def test_validation_keeps_the_best_prior_and_a_callback_can_stop_the_fit(family, tmp_path):
    train, test = family
    val = [task for task, _ in test]
    cfg = P.PriorConfig(meta_steps=12, batch_size=4, inner_steps=1, inner_lr=0.5,
                        outer_lr=0.05)
    seen = []
    p = P.fit_prior(train, Linear(), cfg, jax.random.key(0), progress=False, val_tasks=val,
                    val_every=5, callback=lambda *a: seen.append(a))
    # Validated at steps 5 and 10 and after the last (12); each is the mean meta-loss of
    # the validation tasks at that step's parameters, and the lowest one is kept.
    np.testing.assert_array_equal(p.val_losses[:, 0], [5, 10, 12])
    assert [step for step, _, v in seen if v is not None] == [5, 10, 12]
    assert [step for step, _, _ in seen] == list(range(1, 13))
    np.testing.assert_array_equal([loss for _, loss, _ in seen], p.losses)
    assert p.best_step == int(p.val_losses[np.argmin(p.val_losses[:, 1]), 0])
    at_best = P.fit_prior(train, Linear(), dataclasses.replace(cfg, meta_steps=p.best_step),
                          jax.random.key(0), progress=False)
    chex.assert_trees_all_equal(p.params, at_best.params)
    stack = P._stack(val, 1)
    want = np.mean([float(P.meta_loss(at_best.params, P._reward_fn(Linear()),
                                      jax.tree_util.tree_map(lambda x, i=i: x[i], stack), cfg))
                    for i in range(len(val))])
    np.testing.assert_allclose(p.val_losses[:, 1].min(), want, rtol=1e-5)
    # A saved prior keeps its validations.
    P.save_prior(p, tmp_path / "p.msgpack")
    back = P.load_prior(tmp_path / "p.msgpack", Linear(), val[0].inputs)
    np.testing.assert_array_equal(back.val_losses, p.val_losses)
    assert back.best_step == p.best_step
    # The callback's True stops the fit there.
    stopped = P.fit_prior(train, Linear(), cfg, jax.random.key(0), progress=False,
                          callback=lambda step, loss, v: step == 3)
    chex.assert_shape(stopped.losses, (3,))
    assert stopped.best_step is None and stopped.val_losses.shape == (0, 2)
    with pytest.raises(ValueError, match="val_every must be an int >= 1, got 0"):
        P.fit_prior(train, Linear(), cfg, jax.random.key(0), val_tasks=val, val_every=0)
    with pytest.raises(TypeError, match="callback must be callable"):
        P.fit_prior(train, Linear(), cfg, jax.random.key(0), callback=3)
    odd = val[0].replace(demos=val[0].demos[:, :4])
    with pytest.raises(ValueError, match=r"^val_tasks: task 1's demos must be \[K, T\+1 = 9\] "
                                         r"states .*got shape \(3, 4\)"):
        P.fit_prior(train, Linear(), cfg, jax.random.key(0), val_tasks=[odd, val[1]])


def test_evaluate_scores_the_prior_beside_scratch_and_the_zero_reward(family):
    from jmandril import irl

    train, test = family
    cfg = P.PriorConfig(meta_steps=60, batch_size=4, inner_steps=2, inner_lr=0.5,
                        outer_lr=0.05, train_demos=1)
    p = P.fit_prior(train, Linear(), cfg, jax.random.key(0), progress=False)
    tasks = [task for task, _ in test]
    rewards = np.stack([reward for _, reward in test])
    ev = P.evaluate(p, tasks, rewards, key=jax.random.key(1), demos=(1, 3), scratch_steps=2,
                    scratch_lr=0.05)
    assert ev.demos == (1, 3) and set(ev.evd) == {"mandril", "scratch", "zero"}
    for x in ev.evd.values():
        chex.assert_shape(x, (2, len(tasks)))
        assert (x > -1e-4).all()
    np.testing.assert_array_equal(ev.evd["zero"][0], ev.evd["zero"][1])
    # Task 2 at 3 demos, by hand: the adapted reward's optimal policy, valued under the
    # true reward by policy evaluation, against the true optimum.
    task, reward = test[2]
    _, r = P.adapt(p, task, task.demos[:3])
    _, log_pi = planning.hard_value_iteration(task.mdp, r)
    best, _ = planning.hard_value_iteration(task.mdp, reward)
    got = planning.policy_evaluation(task.mdp, reward, log_pi)
    by_hand = float(task.mdp.init @ best[0] - task.mdp.init @ got[0])
    np.testing.assert_allclose(ev.evd["mandril"][1, 2], by_hand, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ev.evd["zero"][0, 2], float(irl.evd_of_reward(
        task.mdp, reward, np.zeros(SIZE * SIZE), soft=True)), rtol=1e-6)
    # The prior knows that objects are goals: one demo beats the random policy.
    s = ev.summary()
    assert s["mandril"][1][0] < s["zero"][1][0]
    assert s["mandril"][1][1] <= s["mandril"][1][0] <= s["mandril"][1][2]
    assert "mandril" in str(ev) and len(str(ev).splitlines()) == 3
    with pytest.raises(ValueError, match=r"true_rewards must be \[N = 8, S = 25\]"):
        P.evaluate(p, tasks, rewards[:3], key=jax.random.key(1))
    with pytest.raises(ValueError, match="non-finite"):
        P.evaluate(p, tasks, rewards * np.nan, key=jax.random.key(1))
    with pytest.raises(ValueError, match="demos must be demo counts >= 1"):
        P.evaluate(p, tasks, rewards, key=jax.random.key(1), demos=(0,))
    with pytest.raises(ValueError, match="task 0 has 3 demos; evaluating at 5"):
        P.evaluate(p, tasks, rewards, key=jax.random.key(1), demos=(5,))
    with pytest.raises(ValueError, match="lr must be a finite number"):
        P.evaluate(p, tasks, rewards, key=jax.random.key(1), scratch_lr=float("nan"))


def test_task_families_are_checked_with_clear_errors(family):
    train, _ = family
    cfg = P.PriorConfig(meta_steps=1)
    with pytest.raises(ValueError, match="at least 2 tasks"):
        P.fit_prior(train[:1], Linear(), cfg, jax.random.key(0))
    other = train[1].replace(inputs=train[1].inputs[:, :2])
    with pytest.raises(ValueError, match=r"task 1's inputs are \(25, 2\)"):
        P.fit_prior([train[0], other], Linear(), cfg, jax.random.key(0))
    few = train[1].replace(demos=train[1].demos[:1])
    with pytest.raises(ValueError, match=r"task 1's demos are \(1, 9\).*K >= 2"):
        P.fit_prior([train[0], few], Linear(), cfg, jax.random.key(0))
    counted = [t.replace(expert_counts=jnp.ones(SIZE * SIZE)) for t in train[:2]]
    with pytest.raises(ValueError, match=r"task 1's expert_counts are \(3,\); .*S = 25"):
        P.fit_prior([counted[0], counted[1].replace(expert_counts=jnp.ones(3))], Linear(), cfg,
                    jax.random.key(0))
    # With expert counts a task needs no held-out demos: its one demo trains.
    P.fit_prior([c.replace(demos=c.demos[:1]) for c in counted], Linear(), cfg,
                jax.random.key(0), progress=False)
    _, trace = P.maxent_irl(Linear(), train[0], key=jax.random.key(0), steps=3, trace=True)
    _, last = P.maxent_irl(Linear(), train[0], key=jax.random.key(0), steps=3)
    chex.assert_shape(trace, (4, SIZE * SIZE))  # the reward after 0 .. 3 steps
    np.testing.assert_allclose(trace[-1], last, rtol=1e-6)
    short = train[1].replace(inputs=train[1].inputs[:5])
    with pytest.raises(ValueError, match=r"the task's inputs are \(5, 3\); .*S = 25"):
        P.maxent_irl(Linear(), short, key=jax.random.key(0), steps=1)
    with pytest.raises(ValueError, match="PriorConfig.inner_lr must be"):
        P.PriorConfig(inner_lr=0.0)
    with pytest.raises(ValueError, match="PriorConfig.clip_norm must be None or"):
        P.PriorConfig(clip_norm=-1.0)
    with pytest.raises(ValueError, match=r"demos must be \[K, T\+1 = 9\]"):
        P.maxent_irl(Linear(), train[0], train[0].demos[:, :4], key=jax.random.key(0))


def test_the_adapted_net_can_be_read_on_another_environment(family):
    train, _ = family
    a, b = train[0], train[1]  # b: another layout of the same kinds
    params, trace = P.maxent_irl(Linear(), a, key=jax.random.key(0), steps=3, trace=True,
                                 on=b.inputs)
    chex.assert_shape(trace, (4, SIZE * SIZE))
    np.testing.assert_allclose(trace[-1], Linear().apply(params, b.inputs), rtol=1e-6)
    _, here = P.maxent_irl(Linear(), a, key=jax.random.key(0), steps=3)
    assert not np.allclose(trace[-1], here)  # b's cells hold other kinds than a's
    with pytest.raises(ValueError, match=r"`on` inputs are \(25, 2\); they must be \[S', 3\]"):
        P.maxent_irl(Linear(), a, key=jax.random.key(0), steps=1, on=b.inputs[:, :2])


def test_a_family_with_test_environments_is_scored_there(family):
    train, test = family
    # Each task's test environment: another task's layout of the same goal kind.
    paired = [t.replace(test=train[(i + 2) % len(train)]) for i, t in enumerate(train)]
    cfg = P.PriorConfig(meta_steps=60, batch_size=4, inner_steps=2, inner_lr=0.5,
                        outer_lr=0.05, train_demos=1, clip_norm=100.0)
    p = P.fit_prior(paired, Linear(), cfg, jax.random.key(0), progress=False)
    assert p.losses[-10:].mean() < p.losses[:10].mean()
    gaps = [_gap(np.asarray(P.adapt(p, task, task.demos[:1], steps=2)[1]), reward > 0)
            for task, reward in test]
    assert np.mean(gaps) > 0.5
    with pytest.raises(ValueError, match="task 1 has no test environment and task 0 has"):
        P.fit_prior([paired[0], train[1]], Linear(), cfg, jax.random.key(0))
    nested = paired[1].replace(test=paired[2])
    with pytest.raises(ValueError, match="cannot have its own test"):
        P.fit_prior([paired[0], nested], Linear(), cfg, jax.random.key(0))


def test_a_test_environment_is_scored_in_its_own_mdp():
    """The test layout's demos are scored with its dynamics: on a grid whose moves are
    permuted, the first layout's MDP would make them infeasible. The first meta-step's
    loss (all tasks in the batch, init params) equals the loss computed by hand."""
    rng = np.random.default_rng(1)
    tasks = []
    for i in range(3):
        a, _ = _task(rng, 0, jax.random.key(10 + i), demos=2)
        b, _ = _task(rng, 0, jax.random.key(20 + i), demos=2)
        perm = rng.permutation(SIZE * SIZE)  # b's states renamed: other next-state tables
        inv = np.argsort(perm)
        nxt = np.asarray(b.mdp.next_state)
        b = b.replace(mdp=b.mdp.replace(next_state=jnp.asarray(inv[nxt[perm]]),
                                        init=b.mdp.init[perm]),
                      inputs=b.inputs[perm], demos=jnp.asarray(inv[np.asarray(b.demos)]))
        tasks.append(a.replace(test=b))
    cfg = P.PriorConfig(meta_steps=1, batch_size=3, inner_steps=1, inner_lr=0.5,
                        outer_lr=0.05, train_demos=1)
    p = P.fit_prior(tasks, Linear(), cfg, jax.random.key(0), progress=False)
    params = Linear().init(jax.random.split(jax.random.key(0))[0], tasks[0].inputs)
    fn = P._reward_fn(Linear())
    by_hand = np.mean([float(P.meta_loss(params, fn, t, cfg)) for t in tasks])
    np.testing.assert_allclose(p.losses[0], by_hand, rtol=1e-5)
    # Deterministic dynamics: the demos' negative log-likelihood is >= 0 in their own MDP.
    assert all(float(P.meta_loss(params, fn, t, cfg)) >= 0 for t in tasks)
    # Scored in the first layout's MDP instead, the same demos give other losses.
    wrong = [t.replace(test=t.test.replace(mdp=t.mdp)) for t in tasks]
    assert not np.allclose([float(P.meta_loss(params, fn, t, cfg)) for t in wrong],
                           [float(P.meta_loss(params, fn, t, cfg)) for t in tasks])


def test_spriteworld_is_a_prior_task_family(data_dir):
    from jmandril import config, maml, nets
    from jmandril.envs import spriteworld as sw
    from jmandril.envs.spriteworld import methods

    split = sw.load_split(data_dir, "meta_train")
    tasks = methods.prior_tasks(split)
    assert len(tasks) == split.num_tasks and tasks[0].test is not None
    net = nets.RewardCNN((4, 4, 4, 4))
    cfg = P.PriorConfig(meta_steps=2, batch_size=2, inner_lr=1e-3, train_demos=1)
    p = P.fit_prior(tasks, net, cfg, jax.random.key(0), progress=False)
    assert np.isfinite(p.losses).all()
    # The prior's reward is the SpriteWorld method's reward of the same image ...
    fn = P._reward_fn(net)
    sw_cfg = config.from_dict({"spriteworld": {"widths": [4, 4, 4, 4]}})
    np.testing.assert_allclose(fn(p.params, tasks[0].inputs),
                               methods.reward_fn("mandril", sw_cfg)(p.params, split.image[0, 0]),
                               rtol=1e-4, atol=1e-7)  # float32 rounding
    # ... and a task's meta-loss is MandRIL's: adapt on the training environment's demo,
    # score the test environment's demos.
    t = tasks[0]
    by_maml = maml.meta_loss(p.params, t.mdp, fn, maml.MetaTask(
        train=maml.demo_target(t.mdp, t.inputs, t.demos[:1]),
        test=maml.demo_target(t.test.mdp, t.test.inputs, t.test.demos)),
        inner_steps=1, inner_lr=1e-3)
    np.testing.assert_allclose(P.meta_loss(p.params, fn, t, cfg), by_maml, rtol=1e-5)


def test_a_net_compiles_once_however_many_tasks_it_adapts(family):
    train, _ = family
    for net in (Linear(), Listed(widths=[1])):  # hashable by value; a list field is not
        assert P._fns(net) is P._fns(net)
        P.maxent_irl(net, train[0], key=jax.random.key(0), steps=1)
        _, _, grad = P._fns(net)
        before = grad._cache_size()
        P.maxent_irl(net, train[1], key=jax.random.key(0), steps=2)
        assert grad._cache_size() == before  # no new compilation for another task
    assert P._fns(Linear()) is P._fns(Linear())  # equal nets share one compiled set


class Listed(nn.Module):
    widths: list

    @nn.compact
    def __call__(self, x):
        return nn.Dense(self.widths[0])(x)[:, 0]


def test_adapt_takes_demos_in_every_form_and_refuses_bad_ones_by_name(family):
    train, test = family
    cfg = P.PriorConfig(meta_steps=2, batch_size=2, inner_steps=1, inner_lr=0.5)
    p = P.fit_prior(train, Linear(), cfg, jax.random.key(0), progress=False)
    task, _ = test[0]
    demos = np.asarray(task.demos)
    _, r = P.adapt(p, task, demos[:1])
    # The (states, actions) pair of envs.gym.demo_states gives the same reward.
    _, r_pair = P.adapt(p, task, (demos[:1], np.zeros((1, T), np.int32)))
    np.testing.assert_array_equal(r, r_pair)
    S = SIZE * SIZE
    far = demos[:1].copy()
    far[0, 1] = (far[0, 0] + 2 * SIZE) % S  # two rows away: no move does that
    if far[0, 2] != far[0, 1]:
        far[0, 2:] = far[0, 1]
    cases = {
        "demos[0, 3] = 99 is not a state of this MDP (0 .. 24)":
            lambda: P.adapt(p, task, np.where(np.arange(T + 1) == 3, 99, demos[:1])),
        "demos[0, 0] = -3 is not a state": lambda: P.adapt(
            p, task, np.where(np.arange(T + 1) == 0, -3, demos[:1])),
        "demos must hold integer states, got dtype float": lambda: P.adapt(
            p, task, demos[:1].astype(np.float32)),
        "demos[0] moves from state": lambda: P.adapt(p, task, far),
        "demos must be [K, T+1 = 9] states": lambda: P.adapt(p, task, demos[:1, :5]),
        "steps must be an int >= 0, got -1": lambda: P.adapt(p, task, steps=-1),
        "lr must be a finite number > 0, got nan": lambda: P.adapt(p, task, lr=float("nan")),
        "steps must be an int >= 0, got 2.5": lambda: P.maxent_irl(
            Linear(), task, key=jax.random.key(0), steps=2.5),
    }
    for message, call in cases.items():
        with pytest.raises(ValueError, match=re.escape(message)):
            call()
    # A task family whose demos leave the state space is refused before any training.
    broken = [t.replace(demos=jnp.where(jnp.arange(T + 1) == 2, 99, t.demos)) if i == 1 else t
              for i, t in enumerate(train)]
    with pytest.raises(ValueError, match=r"task 1's demos\[0, 2\] = 99 is not a state"):
        P.fit_prior(broken, Linear(), cfg, jax.random.key(0), progress=False)
    import jmandril

    assert jmandril.prior.fit_prior is P.fit_prior and jmandril.envs.__name__ == "jmandril.envs"


def test_a_saved_prior_loads_back_and_a_bad_file_is_refused_by_name(family, tmp_path):
    from jmandril.io import DataError

    train, test = family
    cfg = P.PriorConfig(meta_steps=2, batch_size=2, inner_steps=1, inner_lr=0.5)
    p = P.fit_prior(train, Linear(), cfg, jax.random.key(0), progress=False)
    path = tmp_path / "prior.msgpack"
    P.save_prior(p, path)
    task, _ = test[0]
    back = P.load_prior(path, Linear(), task.inputs)
    chex.assert_trees_all_equal(back.params, p.params)
    assert back.config == p.config
    np.testing.assert_array_equal(back.losses, p.losses)
    np.testing.assert_array_equal(P.adapt(back, task, steps=1)[1], P.adapt(p, task, steps=1)[1])
    (tmp_path / "junk").write_bytes(b"\x00\x01 not msgpack")
    with pytest.raises(DataError, match="junk is not a saved prior"):
        P.load_prior(tmp_path / "junk", Linear(), task.inputs)

    class Wider(nn.Module):
        @nn.compact
        def __call__(self, x):
            return nn.Dense(1)(nn.Dense(4)(x))[:, 0]

    with pytest.raises(DataError, match="parameters of another net than Wider"):
        P.load_prior(path, Wider(), task.inputs)
    with pytest.raises(DataError, match="cannot read it"):
        P.load_prior(tmp_path / "missing", Linear(), task.inputs)
