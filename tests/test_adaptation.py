"""SpriteWorld's meta-test adaptation and its scores
(`envs.spriteworld.methods.adapt_and_score`)."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmandril import config, evaluate, family, irl, planning
from jmandril.envs import spriteworld as sw
from jmandril.envs.spriteworld import methods
from spriteworld_helpers import tiny_cfg


def test_adaptation_records_every_step_and_reference_lines_order(data_dir):
    split = sw.load_split(data_dir, "meta_val")
    data = methods.to_device(split)
    cfg = tiny_cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    out = methods.adapt_and_score("mandril", cfg, params, data, num_demos=2, steps=3, lr=0.05,
                                   keep_rewards=True)
    assert set(out) == set(methods.METRICS) | {"reward_test", "diverged"}
    assert out["evd_test_hard"].shape == (4, 4)
    assert out["reward_test"].shape == (4, 4, data.cost.shape[-1])
    # the kept rewards are the ones scored: their hard EVD is the recorded one
    task_mdp = sw.task.spriteworld_mdp().replace(init=data.init[1, 1])
    np.testing.assert_allclose(
        irl.evd_of_reward(task_mdp, -data.cost[1, 1], out["reward_test"][1, 3]),
        out["evd_test_hard"][1, 3], rtol=1e-4, atol=1e-4)
    assert (out["evd_test_hard"] >= -1e-3).all()
    ref = methods.reference_evds(data, split.unit_cells)
    np.testing.assert_allclose(ref["true_test"], 0.0, atol=1e-3)
    assert ref["goal_unknown_oracle_test"].mean() < ref["zero_test"].mean()
    # The true reward's soft policy is the expert: its EVD is what the expert's cached
    # visitations lose against the hard optimum (reward collected at t = 0 .. T-1).
    for i in range(data.num_tasks):
        task_mdp = sw.task.spriteworld_mdp().replace(init=data.init[i, 1])
        best, _ = planning.hard_value_iteration(task_mdp, -data.cost[i, 1])
        expert = (split.expert_visitations[i, 1, :-1] @ -split.cost[i, 1]).sum()
        np.testing.assert_allclose(ref["true_test_soft"][i],
                                   float(task_mdp.init @ best[0]) - expert, rtol=1e-4)
    assert (ref["true_test_soft"] > 0.1).all()
    with pytest.raises(ValueError, match="num_demos"):
        methods.adapt_and_score("mandril", cfg, params, data, num_demos=3, steps=1, lr=0.1)


def test_a_resumed_adaptation_is_bitwise_a_fresh_one_and_skips_the_steps_it_has(
        data_dir, monkeypatch):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"))
    cfg = tiny_cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    for kw in (dict(params=params, lr=0.05, steps_at=(None, None)),
               dict(params=None, lr=0.01, optimizer="adam", key=jax.random.key(3),
                    steps_at=([0, 1, 3], [0, 1, 3, 5, 6]))):
        kw = dict(kw)
        few, more = kw.pop("steps_at")
        fresh = methods.adapt_and_score("mandril", cfg, data=data, num_demos=2, steps=6,
                                        score_steps=more, **kw)
        resume = {}
        methods.adapt_and_score("mandril", cfg, data=data, num_demos=2, steps=3,
                                score_steps=few, resume=resume, **kw)
        compiled = methods._compiled(methods.MANDRIL.net, False, methods._program_config(cfg),
                                      kw.get("optimizer", "sgd"), "demos")
        step, taken = compiled.step, []
        monkeypatch.setattr(compiled, "step", lambda *a, step=step, taken=taken: (
            taken.append(1) or step(*a)))
        resumed = methods.adapt_and_score("mandril", cfg, data=data, num_demos=2, steps=6,
                                          score_steps=more, resume=resume, **kw)
        monkeypatch.undo()
        assert len(taken) == 3  # steps 4, 5 and 6 only
        assert set(resumed) == set(fresh)
        for k in fresh:
            np.testing.assert_array_equal(resumed[k], fresh[k], err_msg=k)
    # A state left by another rule (here: another step size) is not used.
    resume = {}
    methods.adapt_and_score("mandril", cfg, params, data, num_demos=2, steps=2, lr=0.05,
                            resume=resume)
    other = methods.adapt_and_score("mandril", cfg, params, data, num_demos=2, steps=3,
                                    lr=0.01, resume=resume)
    again = methods.adapt_and_score("mandril", cfg, params, data, num_demos=2, steps=3,
                                    lr=0.01)
    for k in again:
        np.testing.assert_array_equal(other[k], again[k], err_msg=k)


def test_a_diverged_adaptation_scores_nan_and_is_never_the_picked_step(data_dir):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"))
    cfg = tiny_cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    broken = jax.tree_util.tree_map(lambda p: p * jnp.nan, params)
    out = methods.adapt_and_score("mandril", cfg, broken, data, num_demos=1, steps=0, lr=0.1)
    for metric in methods.METRICS:  # argmax over NaN would score action 0 instead
        assert np.isnan(out[metric]).all(), metric
    evd = np.array([[9.0, 3.0, np.nan, 5.0], [9.0, 3.0, 1.0, 4.0]])
    assert evaluate.pick_step(evd) == 1  # step 2 has the lowest finite entry, but diverged
    with pytest.raises(ValueError, match="diverged"):
        evaluate.pick_step(np.full((2, 3), np.nan))
    # Step size and count are picked together; a diverged size is skipped, and a tie
    # (every size shares step 0) goes to the first size given.
    assert evaluate.pick_rate_and_step(
        {0.1: evd, 1.0: np.array([[9.0, 2.0], [9.0, 2.5]]),
         10.0: np.full((2, 2), np.nan)}) == (1.0, 1)
    flat = np.array([[1.0, 2.0], [1.0, 3.0]])
    assert evaluate.pick_rate_and_step({0.3: flat, 0.1: flat + [0, 1]}) == (0.3, 0)
    with pytest.raises(ValueError, match="every step size"):
        evaluate.pick_rate_and_step({0.1: np.full((2, 3), np.nan)})
    # A step size that diverged everywhere is reported as NaN, not an error; a score to
    # maximise (success) is picked at its highest mean.
    assert np.isnan(evaluate._best_mean_ci(np.full((2, 3), np.nan), False)).all()
    assert evaluate._best_mean_ci(evd, False) == evaluate.mean_ci(evd[:, 1])
    success = np.array([[0.0, 0.5, 1.0], [0.0, 1.0, 0.5]])
    assert evaluate._best_mean_ci(success, True) == evaluate.mean_ci(success[:, 1])


def test_a_reward_that_overflows_with_finite_parameters_keeps_its_last_finite_score(
        data_dir, monkeypatch):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"))
    cfg = tiny_cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    # Huge steps leave the parameters finite but overflow the reward (or its planner):
    # the step's own check cannot see it, the scores would be NaN from there on.
    kept = {lr: methods.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=4,
                                        lr=lr) for lr in (1e2, 1e8)}
    monkeypatch.setattr(family, "last_finite", lambda history, metrics: history)
    for lr, out in kept.items():
        raw = methods.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=4, lr=lr)
        assert np.isnan(raw["evd_test_hard"]).any()  # the case exists
        for k in methods.METRICS:
            assert np.isfinite(out[k]).all(), k
            for i, j in zip(*np.nonzero(np.isnan(raw[k])), strict=True):
                assert out[k][i, j] == out[k][i, j - 1]  # its last finite score
                assert out["diverged"][i, j]  # and it counts as diverged
            np.testing.assert_array_equal(out[k][np.isfinite(raw[k])],
                                          raw[k][np.isfinite(raw[k])])


def test_adapt_start_init_takes_the_expected_visitations_over_the_whole_start_distribution(
        data_dir):
    split = sw.load_split(data_dir, "meta_val")
    data = methods.to_device(split, limit=2)
    mdp = sw.task.spriteworld_mdp()
    cfg = tiny_cfg(adapt_steps=1)
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    fn = methods.reward_fn("mandril", cfg)
    image, init, demos = data.image[0, 0], data.init[0, 0], data.demo_states[0, 0, :2]
    reward = fn(params, image)
    # mu_D by hand: one count per demo state s_0..s_{T-1}, averaged over the 2 demos
    mu_d = np.zeros(mdp.num_states)
    for d in np.asarray(demos):
        np.add.at(mu_d, d[:-1], 0.5)

    def expected(start):  # E[mu | s_0 ~ start] of the soft-optimal policy, planned apart
        task = mdp.replace(init=start)
        return planning.visitation_counts(task, planning.soft_value_iteration(task, reward)[1])

    demo_starts = jax.nn.one_hot(demos[:, 0], mdp.num_states).mean(0)
    for adapt_start, start in (("demos", demo_starts), ("init", init)):
        target = methods.adapt_target(mdp, image, init, demos, adapt_start)
        grad = jax.grad(lambda r, t=target: irl.maxent_nll_from_visitations(
            mdp.replace(init=t.start), r, t.counts))(reward)
        np.testing.assert_allclose(grad, expected(start) - mu_d, atol=1e-4)
    assert not np.allclose(demo_starts, init)  # so the two forms are different targets
    a, b = (methods.adapt_and_score("mandril", cfg, params, data, num_demos=2, steps=1,
                                     lr=30 * cfg.inner_lr, adapt_start=s)["evd_test_hard"]
            for s in ("demos", "init"))
    np.testing.assert_allclose(a[:, 0], b[:, 0])  # the same prior
    assert not np.allclose(a[:, 1], b[:, 1])  # adapted by different gradients
    with pytest.raises(ValueError, match="adapt_start must be one of"):
        methods.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=1,
                                 lr=0.1, adapt_start="goal")


def test_an_infinite_step_is_not_taken_and_the_task_is_counted_as_diverged(data_dir):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"), limit=3)
    cfg = tiny_cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    out = methods.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=2,
                                  lr=float("inf"), test_only=True)
    assert out["diverged"].tolist() == [[False, True, True]] * 3
    for step in (1, 2):  # the last finite parameters: the prior, still scored
        np.testing.assert_array_equal(out["evd_test_hard"][:, step], out["evd_test_hard"][:, 0])
    fine = methods.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=2,
                                   lr=cfg.inner_lr, test_only=True)
    assert not fine["diverged"].any()
    assert not np.allclose(fine["evd_test_hard"][:, 2], fine["evd_test_hard"][:, 0])


def test_the_v2_validation_score_is_the_mean_over_its_demo_counts(data_dir):
    val = methods.load_val(str(data_dir), tiny_cfg())
    params = methods.init_params("mandril", tiny_cfg(), jax.random.key(0))
    one = {n: methods.validate("mandril", tiny_cfg(train_demos=n), params, val) for n in (1, 2)}
    both = methods.validate("mandril", tiny_cfg(val_demos=[1, 2]), params, val)
    assert both == pytest.approx((one[1] + one[2]) / 2, rel=1e-6)
    assert one[1] != one[2]  # the counts differ, so the mean is not one of them
    assert methods.val_demo_counts("lstm", tiny_cfg(), 20) == [1, 20]  # v1: cond_demos' ends
    assert methods.val_demo_counts("lstm", tiny_cfg(val_demos=[1, 5, 20]), 10) == [1, 5, 10]
    with pytest.raises(config.ConfigError, match="val_demos must be distinct ints >= 1"):
        tiny_cfg(val_demos=[0, 5])


def test_every_step_size_shares_one_compiled_adaptation(data_dir):
    cfg = tiny_cfg()
    val = methods.load_val(str(data_dir), cfg)
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    methods._compiled.cache_clear()
    a = methods.adapt_and_score("mandril", cfg, params, val, num_demos=1, steps=2, lr=1e-3)
    b = methods.adapt_and_score("mandril", cfg, params, val, num_demos=1, steps=2, lr=3e-2)
    assert methods._compiled.cache_info().currsize == 1  # the rate is an argument
    assert not np.array_equal(a["evd_test_hard"][:, 2:], b["evd_test_hard"][:, 2:]) or \
        not np.array_equal(a["evd_test_soft"][:, 2:], b["evd_test_soft"][:, 2:])
    np.testing.assert_array_equal(a["evd_test_hard"][:, 0], b["evd_test_hard"][:, 0])
    # Methods of one net (MandRIL, pre-training) share its programs, with the same scores.
    c = methods.adapt_and_score(methods.PRETRAIN, cfg, params, val, num_demos=1, steps=2,
                                lr=1e-3)
    assert methods._compiled.cache_info().currsize == 1
    for k in methods.METRICS:
        np.testing.assert_array_equal(a[k], c[k])

