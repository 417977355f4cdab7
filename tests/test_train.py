import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jmandril import config, evaluate, irl, methods, planning, train
from jmandril.envs import spriteworld as sw

TINY = dict(widths=(4, 4, 4, 4), batch_size=4, meta_steps=6, eval_every=3,
            checkpoint_every=2, val_tasks=4, inner_lr=0.05, outer_lr=0.01)


def _cfg(**kw):
    return config.from_dict({**TINY, **kw})


def _leaves(params):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]


def test_configs_in_the_repo_load_and_bad_configs_are_rejected(tmp_path):
    assert {"cpu", "paper"} <= set(config.available())
    assert config.load("paper").widths == (256, 128, 64, 64)
    assert config.load("cpu", meta_steps=5).meta_steps == 5
    with pytest.raises(ValueError, match="unknown config"):
        config.load("nope")
    with pytest.raises(ValueError, match="unknown keys"):
        config.from_dict({"inner_lr": 0.1, "innr_steps": 2})
    with pytest.raises(ValueError, match="d_tr must be"):
        config.from_dict({"d_tr": "videos"})
    with pytest.raises(ValueError, match="outer_schedule must be"):
        config.from_dict({"outer_schedule": "linear"})
    with pytest.raises(ValueError, match="augment must be"):
        config.from_dict({"augment": "rotate"})
    with pytest.raises(ValueError, match=r"param_ema must be in \[0, 1\)"):
        config.from_dict({"param_ema": 1.0})
    with pytest.raises(ValueError, match="for SpriteWorld's square grid"):
        config.from_dict({"augment": "flip", "env": "houses"})
    with pytest.raises(ValueError, match="layer_scales must be true or false"):
        config.from_dict({"layer_scales": 1})
    with pytest.raises(ValueError, match="layer_scales is for SpriteWorld"):
        config.from_dict({"layer_scales": True, "env": "houses"})
    with pytest.raises(ValueError, match="layer_scale_lr must be >= 0"):
        config.from_dict({"layer_scales": True, "layer_scale_lr": -1e-3})
    with pytest.raises(ValueError, match="set layer_scales to true"):
        config.from_dict({"layer_scale_lr": 1e-2})
    with pytest.raises(ValueError, match="input_norm must be one of 'unit', 'terrain'"):
        config.from_dict({"input_norm": "imagenet"})
    with pytest.raises(ValueError, match="is for SpriteWorld's images"):
        config.from_dict({"input_norm": "terrain", "env": "houses"})
    with pytest.raises(ValueError, match="equivariant must be true or false"):
        config.from_dict({"equivariant": "yes"})
    with pytest.raises(ValueError, match="equivariant is for SpriteWorld"):
        config.from_dict({"equivariant": True, "env": "houses"})
    assert config.from_dict({"adapt_lrs": [0.01, 0.1]}).adapt_lrs == (0.01, 0.1)
    for bad_rates in ([0.01, 0.01], [0.0], [True]):
        with pytest.raises(ValueError, match="scratch_lrs must be distinct step sizes"):
            config.from_dict({"scratch_lrs": bad_rates})
    with pytest.raises(ValueError, match="must be a list of step sizes"):
        config.from_dict({"adapt_lrs": 0.01})
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        config.load(str(bad))


@pytest.mark.parametrize("method", ["mandril", "pretrain", "democond", "lstm"])
def test_every_method_trains_checkpoints_and_logs(method, data_dir, tmp_path):
    out = tmp_path / method
    summary = train.train(method, _cfg(meta_steps=3), data_dir=str(data_dir), out=str(out),
                          progress=False)
    assert summary["finished_step"] == 3
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert "val_evd_test_hard" in rows[-1] and np.isfinite(rows[-1]["val_evd_test_hard"])
    assert list((out / "tb").iterdir())
    m, cfg, params = train.load_params(str(out), "best")
    assert m == method and cfg.widths == (4, 4, 4, 4)
    assert all(np.isfinite(x).all() for x in _leaves(params))


@pytest.mark.slow
def test_the_paper_config_trains_unchanged_on_a_cpu(tmp_path):
    # The GPU config's code path (Table 2 widths, task_map vmap, no task chunks, batch
    # 16) must build and step here too; only the step counts are shortened.
    sizes = {"meta_train": 16, "meta_val": 4, "test_new_positions": 4, "test_new_sprites": 4}
    sw.generate(tmp_path / "data", seed=11, sizes=sizes, num_demos=4, progress=False)
    cfg = config.load("paper", meta_steps=1, eval_every=1, checkpoint_every=1)
    assert (cfg.widths, cfg.batch_size, cfg.task_map) == ((256, 128, 64, 64), 16, "vmap")
    summary = train.train("mandril", cfg, data_dir=str(tmp_path / "data"),
                          out=str(tmp_path / "run"), progress=False)
    assert summary["finished_step"] == 1 and np.isfinite(summary["best_val_evd_test_hard"])


def test_a_resumed_run_equals_an_uninterrupted_one(data_dir, tmp_path):
    cfg = _cfg()
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "a"), progress=False)
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "b"), progress=False,
                stop_after=3)
    # A kill can cut the metrics file mid-line and log steps past the checkpoint.
    with open(tmp_path / "b" / "metrics.jsonl", "a") as f:
        f.write('{"step": 4, "loss": 1.0}\n{"step": 5, "lo')
    with pytest.raises(train.TrainingError, match="--resume"):
        train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "b"),
                    progress=False)
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "b"), progress=False,
                resume=True)
    for which in ("latest", "best"):
        _, _, pa = train.load_params(str(tmp_path / "a"), which)
        _, _, pb = train.load_params(str(tmp_path / "b"), which)
        for x, y in zip(_leaves(pa), _leaves(pb), strict=True):
            np.testing.assert_array_equal(x, y)
    rows = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    rows_a = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    la = [json.loads(r)["loss"] for r in rows_a]
    lb = [json.loads(r)["loss"] for r in rows]
    np.testing.assert_allclose(la, lb, rtol=0, atol=0)


def test_bad_runs_get_clear_errors_and_leave_no_run_directory(data_dir, tmp_path):
    with pytest.raises(ValueError, match="unknown method"):
        train.train("bc", _cfg(), data_dir=str(data_dir), out=str(tmp_path / "x"))
    with pytest.raises(sw.DataError, match="no manifest"):
        train.train("mandril", _cfg(), data_dir=str(tmp_path), out=str(tmp_path / "y"))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    train.train("pretrain", _cfg(meta_steps=1), data_dir=str(data_dir), out=str(tmp_path / "z"),
                progress=False)
    with pytest.raises(train.TrainingError, match="another run .method: 'pretrain' vs 'mandril'"):
        train.train("mandril", _cfg(meta_steps=1), data_dir=str(data_dir),
                    out=str(tmp_path / "z"), resume=True)
    with pytest.raises(train.TrainingError, match="outer_lr: 0.01 vs 0.02"):
        train.train("pretrain", _cfg(meta_steps=1, outer_lr=0.02), data_dir=str(data_dir),
                    out=str(tmp_path / "z"), resume=True)
    # A run started before a config key existed resumes: the key counts as its default.
    run_file = tmp_path / "z" / "run.json"
    meta = json.loads(run_file.read_text())
    del meta["config"]["clip_norm"]
    meta["config"]["description"] = "prose edited since"  # not a difference either
    run_file.write_text(json.dumps(meta))
    # Evaluation-only keys (meta-test step-size grids) change no training either.
    summary = train.train("pretrain", _cfg(meta_steps=1, adapt_lrs=[0.5, 0.1]),
                          data_dir=str(data_dir), out=str(tmp_path / "z"), resume=True,
                          progress=False)
    # It was finished: the stored summary comes back and nothing is trained again.
    assert summary == json.loads((tmp_path / "z" / "summary.json").read_text())
    with pytest.raises(ValueError, match="batch_size"):
        train.train("mandril", _cfg(batch_size=64), data_dir=str(data_dir),
                    out=str(tmp_path / "w"))


def test_a_nan_stops_the_run_naming_the_step_and_keeps_the_checkpoint(data_dir, tmp_path):
    with pytest.raises(train.TrainingError, match="non-finite .* at step 1"):
        train.train("mandril", _cfg(inner_lr=1e30, outer_lr=1e30), data_dir=str(data_dir),
                    out=str(tmp_path / "nan"), progress=False)
    assert not (tmp_path / "nan" / "checkpoints" / "latest").exists() or not list(
        (tmp_path / "nan" / "checkpoints" / "latest").iterdir())


def test_a_run_whose_every_validation_diverged_says_so_when_asked_for_best(
        data_dir, tmp_path, monkeypatch, capsys):
    # A validation task's adaptation diverging (NaN EVD) is not a training failure; the
    # run finishes, but no step can become "best", and loading it must say why.
    monkeypatch.setattr(train, "_validation", lambda *args: float("nan"))
    out = tmp_path / "diverged"
    train.train("mandril", _cfg(), data_dir=str(data_dir), out=str(out))
    captured = capsys.readouterr()
    assert "not a best-checkpoint candidate" in captured.out + captured.err
    with pytest.raises(ValueError, match="no best checkpoint yet. Every one of its 2 "
                                         "validations was non-finite"):
        train.load_params(str(out), "best")
    assert train.load_params(str(out), "latest")[0] == "mandril"
    # The explanation is only given where it is true.
    (tmp_path / "ok").mkdir()
    (tmp_path / "ok" / "metrics.jsonl").write_text(
        '{"step": 3, "loss": 1.0, "val_evd_test_hard": NaN}\n'
        '{"step": 6, "loss": 1.0, "val_evd_test_hard": 4.5}\n')
    assert train._why_no_best(tmp_path / "ok") == ""
    assert train._why_no_best(tmp_path / "nothing") == ""


def test_a_short_run_under_debug_nans_stays_finite(data_dir, tmp_path):
    with jax.debug_nans(True):
        summary = train.train("mandril", _cfg(meta_steps=2, eval_every=2), data_dir=str(data_dir),
                              out=str(tmp_path / "dn"), progress=False)
    assert np.isfinite(summary["best_val_evd_test_hard"])


def test_adaptation_records_every_step_and_reference_lines_order(data_dir):
    split = sw.load_split(data_dir, "meta_val")
    data = methods.to_device(split)
    cfg = _cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    out = evaluate.adapt_and_score("mandril", cfg, params, data, num_demos=2, steps=3, lr=0.05,
                                   keep_rewards=True)
    assert set(out) == set(evaluate.METRICS) | {"reward_test"}
    assert out["evd_test_hard"].shape == (4, 4)
    assert out["reward_test"].shape == (4, 4, data.cost.shape[-1])
    # the kept rewards are the ones scored: their hard EVD is the recorded one
    task_mdp = sw.task.spriteworld_mdp().replace(init=data.init[1, 1])
    np.testing.assert_allclose(
        irl.evd_of_reward(task_mdp, -data.cost[1, 1], out["reward_test"][1, 3]),
        out["evd_test_hard"][1, 3], rtol=1e-4, atol=1e-4)
    assert (out["evd_test_hard"] >= -1e-3).all()
    ref = evaluate.reference_evds(data, split.unit_cells)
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
        evaluate.adapt_and_score("mandril", cfg, params, data, num_demos=3, steps=1, lr=0.1)


def test_a_diverged_adaptation_scores_nan_and_is_never_the_picked_step(data_dir):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"))
    cfg = _cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    broken = jax.tree_util.tree_map(lambda p: p * jnp.nan, params)
    out = evaluate.adapt_and_score("mandril", cfg, broken, data, num_demos=1, steps=0, lr=0.1)
    for metric in evaluate.METRICS:  # argmax over NaN would score action 0 instead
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
    # A step size that diverged everywhere is reported as NaN, not an error.
    from jmandril import report

    assert np.isnan(report._best_mean_ci(np.full((2, 3), np.nan))).all()
    assert report._best_mean_ci(evd) == evaluate.mean_ci(evd[:, 1])


def test_reward_gaps_of_the_true_reward_and_a_parked_obstacle():
    cost = np.array([[0.0, 1.0, 1.0, 2.0, 8.0, 8.0]])
    g = evaluate.reward_gaps(-cost, cost)
    np.testing.assert_allclose([g["goal"][0], g["obstacle"][0], g["grass"][0]], [1, -7, -1])
    assert not g["obstacle_above_dirt"][0]
    g = evaluate.reward_gaps(np.array([[2.0, 0.0, 1.0, -1.0, -3.0, 0.7]]), cost)
    np.testing.assert_allclose([g["goal"][0], g["obstacle"][0], g["grass"][0]],
                               [1.5, -1.65, -1.5])
    assert g["obstacle_above_dirt"][0]  # 0.7 > dirt's mean 0.5
    with pytest.raises(ValueError, match=r"\[N, S\]"):
        evaluate.reward_gaps(cost[0], cost[0])


def test_units_above_dirt_compares_each_units_best_cell_with_the_mean_dirt_cell():
    # Cells: goal, goal, dirt, dirt, obstacle A, obstacle B, grass; dirt's mean is 0.5.
    cost = np.array([[0.0, 0.0, 1.0, 1.0, 8.0, 8.0, 2.0],
                     [0.0, 2.0, 2.0, 2.0, 8.0, 8.0, 2.0]])  # the second has no dirt
    reward = np.array([[0.2, 0.9, 0.0, 1.0, 0.5, 0.6, 5.0], [1.0] * 7])
    cells = np.zeros((2, 3, 7), bool)
    cells[:, 0, :2], cells[:, 1, 4], cells[:, 2, 5] = True, True, True
    above = evaluate.units_above_dirt(reward, cost, cells)
    np.testing.assert_array_equal(above[0], [1.0, 0.0, 1.0])  # a tie (0.5) is not above
    np.testing.assert_allclose(evaluate.unit_margins(reward, cost, cells)[0], [0.4, 0.0, 0.1])
    assert np.isnan(above[1]).all()
    with pytest.raises(ValueError, match=r"unit_cells \[N, 3, S\]"):
        evaluate.units_above_dirt(reward, cost, cells[:, :2])


def test_hard_policy_steps_add_up_to_the_horizon_and_to_the_hard_evd(data_dir):
    split = sw.load_split(data_dir, "meta_val")
    cost, init = split.cost[:, 1], split.init[:, 1]
    n = len(cost)
    rng = np.random.default_rng(0)
    rewards = np.concatenate([-cost, rng.normal(size=cost.shape), np.full_like(cost, np.nan)])
    steps = evaluate.hard_policy_steps(rewards, np.tile(cost, (3, 1)), np.tile(init, (3, 1)))
    total = sum(steps.values())
    np.testing.assert_allclose(total[: 2 * n], sw.task.HORIZON, rtol=1e-5)
    assert np.isnan(total[2 * n:]).all()
    # The steps' true cost minus the true reward's is the hard EVD (from values instead).
    spent = sum(steps[k] * c for k, c in (("goal", 0.0), ("obstacle", 8.0), ("grass", 2.0),
                                          ("dirt", 1.0)))
    mdp = sw.task.spriteworld_mdp()
    for i in range(n):
        evd = irl.evd_of_reward(mdp.replace(init=init[i]), -cost[i], rewards[n + i])
        np.testing.assert_allclose(spent[n + i] - spent[i], evd, rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"\[N, S\]"):
        evaluate.hard_policy_steps(cost[0], cost[0], init[0])


def test_capping_obstacles_removes_a_parked_obstacle_and_leaves_the_true_reward(data_dir):
    split = sw.load_split(data_dir, "meta_val")
    cost, init = split.cost[:, 1], split.init[:, 1]
    obstacle = np.isclose(cost, 8.0)
    np.testing.assert_allclose(evaluate.evd_obstacles_capped(-cost, cost, init), 0.0,
                               atol=1e-4)  # obstacles already lowest: unchanged
    parked = np.where(obstacle, 5.0, -cost)  # the hard policy parks on an obstacle
    mdp = sw.task.spriteworld_mdp()
    evd = lambda r: np.array([irl.evd_of_reward(mdp.replace(init=init[i]), -cost[i], r[i])  # noqa: E731
                              for i in range(len(cost))])
    capped = evaluate.evd_obstacles_capped(parked, cost, init)
    # by hand: obstacles one unit below grass's -2
    np.testing.assert_allclose(capped, evd(np.where(obstacle, -3.0, -cost)), atol=1e-4)
    assert (capped < evd(parked) - 1.0).all()


def test_meta_val_scores_are_json_and_match_their_curve(data_dir):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"))
    cfg = _cfg(adapt_steps=2)
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    r = evaluate.meta_val_scores("mandril", cfg, params, data, 1)
    json.dumps(r)  # compare_d_test.py writes it as JSON
    curve = evaluate.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=2,
                                     lr=cfg.inner_lr)["evd_test_hard"]
    assert r["best_step"] == evaluate.pick_step(curve)
    best = curve[:, r["best_step"]]
    assert r["evd_best_step_median"] == pytest.approx(float(np.median(best)))
    assert r["evd_best_step_max"] == pytest.approx(float(best.max()))
    assert r["tail_best_step"] == pytest.approx(float((best > evaluate.TAIL_EVD).mean()))
    np.testing.assert_allclose(r["per_task"]["evd_best_step"], best)
    np.testing.assert_allclose(r["per_task"]["evd_prior"], curve[:, 0])
    # the demo's states on the goal, counted by hand from the goal footprints
    goal = np.asarray(data.cost[:, 0]) == 0
    demo = np.asarray(data.demo_states[:, 0, 0])
    assert r["per_task"]["demo_goal_steps"] == [int(goal[i, demo[i]].sum())
                                                for i in range(data.num_tasks)]
    np.testing.assert_allclose(r["evd_best_step"], evaluate.mean_ci(curve[:, r["best_step"]]))
    assert set(r["gaps_prior"]) == {"goal", "obstacle", "grass", "obstacle_above_dirt"}
    assert sum(r["steps_best_step"].values()) == pytest.approx(sw.task.HORIZON, rel=1e-5)
    assert np.isfinite(r["evd_best_step_obstacles_capped"][0])


def test_meta_val_scores_adapt_at_the_given_step_size(data_dir):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"), limit=4)
    cfg = _cfg(adapt_steps=2)
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    lr = 30 * cfg.inner_lr
    r = evaluate.meta_val_scores("mandril", cfg, params, data, 1, lr)
    curve = evaluate.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=2,
                                     lr=lr)["evd_test_hard"]
    np.testing.assert_allclose(r["per_task"]["evd_best_step"], curve[:, r["best_step"]])
    np.testing.assert_allclose(r["evd_inner_steps"], evaluate.mean_ci(curve[:, 1]))
    default = evaluate.meta_val_scores("mandril", cfg, params, data, 1)
    assert default["evd_inner_steps"] != r["evd_inner_steps"]  # the rate was used


def test_adapt_start_init_takes_the_expected_visitations_over_the_whole_start_distribution(
        data_dir):
    split = sw.load_split(data_dir, "meta_val")
    data = methods.to_device(split, limit=2)
    mdp = sw.task.spriteworld_mdp()
    cfg = _cfg(adapt_steps=1)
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
        target = evaluate.adapt_target(mdp, image, init, demos, adapt_start)
        grad = jax.grad(lambda r, t=target: irl.maxent_nll_from_visitations(
            mdp.replace(init=t.start), r, t.counts))(reward)
        np.testing.assert_allclose(grad, expected(start) - mu_d, atol=1e-4)
    assert not np.allclose(demo_starts, init)  # so the two forms are different targets
    a, b = (evaluate.adapt_and_score("mandril", cfg, params, data, num_demos=2, steps=1,
                                     lr=30 * cfg.inner_lr, adapt_start=s)["evd_test_hard"]
            for s in ("demos", "init"))
    np.testing.assert_allclose(a[:, 0], b[:, 0])  # the same prior
    assert not np.allclose(a[:, 1], b[:, 1])  # adapted by different gradients
    with pytest.raises(ValueError, match="adapt_start must be one of"):
        evaluate.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=1,
                                 lr=0.1, adapt_start="goal")


def test_unit_value_sweep_floors_at_the_true_reward_and_ends_at_the_oracle(data_dir):
    split = sw.load_split(data_dir, "meta_val")
    data = methods.to_device(split)
    out = evaluate.unit_value_sweep(data, split.unit_cells, [0.0, 1.5, 8.0])
    n = data.num_tasks
    assert out["nll"].shape == out["evd_hard"].shape == (3, n)
    assert out["nll_true"].shape == (n,)
    # The expert is the soft-optimal policy of the true reward, so its exact
    # visitations are most likely under it (the MaxEnt loss is convex in r).
    assert (out["nll"] >= out["nll_true"][None] - 1e-4).all()
    ref = evaluate.reference_evds(data, split.unit_cells)
    np.testing.assert_allclose(out["evd_hard"][2], ref["goal_unknown_oracle_test"], atol=1e-4)


@pytest.mark.slow
def test_evaluate_runs_writes_results_tables_and_plots(data_dir, tmp_path, capsys):
    from jmandril import report

    cfg = _cfg(meta_steps=1, adapt_steps=2, scratch_steps=2)
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "m"), progress=False)
    rates = [cfg.inner_lr, 30 * cfg.inner_lr]
    results = report.evaluate_runs([str(tmp_path / "m")], data_dir=str(data_dir), demos=[2],
                                   out=str(tmp_path / "eval"), adapt_lrs=rates,
                                   scratch_lrs=[cfg.scratch_lr, 3 * cfg.scratch_lr],
                                   progress=False)
    assert set(results["methods"]) == {"mandril", "scratch"}
    cell = results["methods"]["mandril"]["splits"]["test_new_sprites"]["2"]
    # The step size and count are the meta-val picks, recomputed here by hand, and the
    # test figure is the adaptation at that size scored at that count.
    _, _, params = train.load_params(str(tmp_path / "m"), "best")
    split = {s: methods.to_device(sw.load_split(data_dir, s))
             for s in ("meta_val", "test_new_sprites")}
    val = {lr: evaluate.adapt_and_score("mandril", cfg, params, split["meta_val"], num_demos=2,
                                        steps=2, lr=lr)["evd_test_hard"] for lr in rates}
    lr, step = evaluate.pick_rate_and_step(val)
    per = results["methods"]["mandril"]
    assert (per["chosen_lr"]["2"], per["chosen_steps"]["2"]) == (lr, step)
    assert per["rates_tried"] == rates and set(per["meta_val"]["2"]) == {f"{r:g}" for r in rates}
    test = evaluate.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
                                    num_demos=2, steps=2, lr=lr)["evd_test_hard"]
    np.testing.assert_allclose(cell["tasks_evd_test_hard"], test[:, step], rtol=1e-5, atol=1e-5)
    full = evaluate.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
                                    num_demos=2, steps=2, lr=lr)
    some = evaluate.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
                                    num_demos=2, steps=2, lr=lr, score_steps=[0, 2])
    for k in evaluate.METRICS:
        np.testing.assert_allclose(some[k], full[k][:, [0, 2]], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="score_steps must be increasing"):
        evaluate.adapt_and_score("mandril", cfg, params, split["meta_val"], num_demos=2,
                                 steps=2, lr=lr, score_steps=[2, 0])
    assert results["methods"]["scratch"]["chosen_lr"]["2"] in (cfg.scratch_lr,
                                                               3 * cfg.scratch_lr)
    assert f"{lr:g}@{step} |" in report.picks(results).splitlines()[2]
    best = per["meta_val"]["2"][f"{lr:g}"]["hard"][0]
    assert best == pytest.approx(val[lr][:, step].mean())
    assert f"{lr:g} {best:.2f}" in report.picks(results)
    with pytest.raises(ValueError, match="adapt_lrs must be distinct"):
        report.evaluate_runs([str(tmp_path / "m")], data_dir=str(data_dir), demos=[2],
                             out=str(tmp_path / "x"), adapt_lrs=[], progress=False)
    mean, ci = cell["evd_test_hard"]
    assert mean >= -1e-3 and ci >= 0
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert saved["data_seed"] == 11 and saved["demos"] == [2]
    rows = (tmp_path / "eval" / "results.csv").read_text().splitlines()
    assert rows[0] == "method,split,demos,metric,mean,ci95" and len(rows) > 2 * 2 * 4
    assert sum(",evd_soft," in r for r in rows) == sum(",evd_hard," in r for r in rows) == 12
    text = report.table(results)
    assert "mandril" in text and "ref: goal_unknown_oracle" in text and "MandRIL prior" in text
    # The soft table carries the soft references (the true reward's is the expert's own,
    # above 0) and the prior's soft EVD, not the hard ones.
    soft = report.table(results, "evd_test_soft")
    refs = results["references"]["test_new_positions"]
    assert f"{refs['true_test_soft'][0]:6.2f}" in soft and refs["true_test_soft"][0] > 0
    prior = cell["prior_evd_test_soft"][0]
    # Each policy's figures are at the step size and count picked on meta-val for that
    # policy, and the prior's are before the first step.
    for kind in ("hard", "soft"):
        suffix = "_soft" if kind == "soft" else ""
        lr, picked = per["chosen_lr" + suffix]["2"], per["chosen_steps" + suffix]["2"]
        curve = evaluate.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
                                         num_demos=2, steps=2, lr=lr)[f"evd_test_{kind}"]
        assert cell[f"evd_test_{kind}"][0] == pytest.approx(curve[:, picked].mean(), rel=1e-5)
        assert cell[f"prior_evd_test_{kind}"][0] == pytest.approx(curve[:, 0].mean(), rel=1e-5)
        assert np.mean(cell[f"tasks_evd_test_{kind}"]) == pytest.approx(
            cell[f"evd_test_{kind}"][0])
    # Paired differences, checked by hand on one cell; a method against itself is 0.
    paired = report.paired_table(results)
    other = results["methods"]["scratch"]["splits"]["test_new_sprites"]["2"]
    diff = np.subtract(other["tasks_evd_test_hard"], cell["tasks_evd_test_hard"])
    mean, ci = diff.mean(), 1.96 * diff.std(ddof=1) / np.sqrt(len(diff))
    assert f"{mean:+6.2f}+-{ci:4.2f}{'*' if abs(mean) > ci else ' '}" in \
        paired.splitlines()[-1].split(" | ")[2]
    # The markdown tables (the README's) carry the same figures, the lowest method
    # mean of each column in bold.
    md = report.paired_table(results, markdown=True).splitlines()
    assert md[-1].startswith("| scratch |") and f"{mean:+.2f}±{ci:.2f}" in md[-1].split(" | ")[2]
    md = report.table(results, markdown=True).splitlines()
    assert md[1] == "| method | new positions: 2 | new sprites: 2 |" and len(md) == 3 + 2 + 4
    means = {n: results["methods"][n]["splits"]["test_new_sprites"]["2"]["evd_test_hard"][0]
             for n in ("mandril", "scratch")}
    low = min(means, key=means.get)
    row = next(r for r in md if r.startswith(f"| {report.LABELS[low]} |"))
    assert f"**{means[low]:.2f}±" in row
    with pytest.raises(ValueError, match="no method 'lstm'"):
        report.paired_table(results, against="lstm")
    np.testing.assert_array_equal(report.per_task(results, "mandril", "test_new_sprites", 2),
                                  cell["tasks_evd_test_hard"])
    with pytest.raises(ValueError, match="no 5-demo results"):
        report.per_task(results, "mandril", "test_new_sprites", 5)
    with pytest.raises(ValueError, match="unknown split"):
        report.per_task(results, "mandril", "meta_val", 2)
    assert report._prior(results, "test_new_sprites", "test", "soft") == pytest.approx(prior)
    with pytest.raises(ValueError, match="unknown metric"):
        report.table(results, "evd_test")
    # Results written before the soft references existed still print, and say so.
    old = json.loads(json.dumps(results))
    for per_split in old["references"].values():
        for k in [k for k in per_split if k.endswith("_soft")]:
            del per_split[k]
    assert "no soft-policy references" in report.table(old, "evd_test_soft")
    # A task whose adaptation diverged makes the mean NaN; the table says how many did.
    broken = json.loads(json.dumps(results))
    c = broken["methods"]["scratch"]["splits"]["test_new_sprites"]["2"]
    c["tasks_evd_test_hard"][0] = float("nan")
    c["evd_test_hard"] = evaluate.mean_ci(c["tasks_evd_test_hard"])
    assert f"NaN (1/{len(c['tasks_evd_test_hard'])})" in report.table(broken)
    assert f"NaN (1/{len(c['tasks_evd_test_hard'])})" in report.paired_table(broken)
    # Results written before session 9 kept the prior as the step curve's first entry.
    for c in old["methods"]["mandril"]["splits"]["test_new_sprites"].values():
        c["curve_evd_test_soft"] = [c.pop("prior_evd_test_soft")[0], 99.0]
    assert report._prior(old, "test_new_sprites", "test", "soft") == pytest.approx(prior)
    for per_method in old["methods"].values():
        for cells in per_method["splits"].values():
            for c in cells.values():
                for k in [k for k in c if k.startswith("tasks_")]:
                    del c[k]
    with pytest.raises(ValueError, match="no per-task EVDs"):
        report.paired_table(old)
    assert "no soft-policy references" not in report.table(old)
    for kind in ("hard", "soft"):
        report.plot(results, str(tmp_path / "eval" / f"plot_{kind}.png"), kind=kind)
        assert (tmp_path / "eval" / f"plot_{kind}.png").read_bytes()[:4] == b"\x89PNG"
    report.plot(old, str(tmp_path / "eval" / "plot_old.png"), kind="soft")
    # `jmandril table` reads the saved file; bad files get one clear line.
    from jmandril import cli

    assert cli.main(["table", str(tmp_path / "eval"), "--metric",
                     "evd_test_hard,evd_test_soft", "--paired"]) == 0
    (tmp_path / "bad.json").write_text('{"methods": {}')
    assert cli.main(["table", str(tmp_path / "bad.json")]) == 2
    assert cli.main(["table", str(tmp_path / "none.json")]) == 2
    with pytest.raises(ValueError, match="not a SpriteWorld results file"):
        (tmp_path / "h.json").write_text('{"methods": {}}')
        report.load_results(tmp_path / "h.json")
    (tmp_path / "r.json").write_text('{"methods": {}, "demos": [1], "references": {}}')
    with pytest.raises(ValueError, match="no references for test_new_positions"):
        report.load_results(tmp_path / "r.json")
    # Two runs of one method (e.g. two seeds) are kept apart, not overwritten; a copy
    # of a run scores exactly what the run scores.
    shutil.copytree(tmp_path / "m", tmp_path / "m2")
    runs = [str(tmp_path / "m"), str(tmp_path / "m2")]
    both = report.evaluate_runs(runs, data_dir=str(data_dir), demos=[2], scratch=False,
                                adapt_lrs=rates, out=str(tmp_path / "eval2"), progress=False)
    assert set(both["methods"]) == {f"mandril:{r}" for r in runs}
    first, second = (both["methods"][f"mandril:{r}"]["splits"] for r in runs)
    assert first == second == results["methods"]["mandril"]["splits"]
    assert report._prior(both, "test_new_sprites", "test") is not None
    self_paired = report.paired_table(both, against=f"mandril:{runs[0]}").splitlines()[-1]
    assert self_paired.count("+0.00+-0.00 ") == 2 and "*" not in self_paired
    # The command line pairs against the first MandRIL run when there are several, and
    # rejects step sizes it cannot read with one line.
    capsys.readouterr()
    assert cli.main(["evaluate", *runs, "--data", str(data_dir), "--demos", "2",
                     "--no-scratch", "--adapt-lrs", f"{rates[0]},{rates[1]}",
                     "--out", str(tmp_path / "eval3")]) == 0
    assert f"method minus mandril:{runs[0]}" in capsys.readouterr().out
    assert cli.main(["evaluate", *runs, "--data", str(data_dir), "--adapt-lrs", "1e-3,x",
                     "--out", str(tmp_path / "eval4")]) == 2
    assert "--adapt-lrs takes comma-separated step sizes" in capsys.readouterr().err
    with pytest.raises(ValueError, match="more than once"):
        report.evaluate_runs(runs[:1] * 2, data_dir=str(data_dir), demos=[2], out=str(tmp_path))


def test_the_cosine_outer_schedule_decays_alpha_to_zero_over_the_run():
    params = {"w": jnp.ones(3)}
    grads = {"w": jnp.array([1.0, -2.0, 0.5])}
    for schedule, last_is_zero in (("constant", False), ("cosine", True)):
        tx = train.make_optimizer(_cfg(outer_schedule=schedule, meta_steps=4, outer_lr=0.1))
        state = tx.init(params)
        sizes = []
        for _ in range(5):
            updates, state = tx.update(grads, state, params)
            sizes.append(float(jnp.abs(updates["w"]).max()))
        # Adam's first step moves each weight by alpha; cosine's alpha is 0 at step 4.
        assert sizes[0] == pytest.approx(0.1, rel=1e-4)
        assert (sizes[4] == 0.0) is last_is_zero
        if schedule == "cosine":
            assert sizes[0] > sizes[1] > sizes[2] > sizes[3] > sizes[4]


def test_param_ema_tracks_the_average_of_the_parameters_by_hand():
    tx = optax.chain(optax.sgd(0.5), train.track_param_ema(0.9))
    params, grads = {"w": jnp.array([1.0, 2.0])}, {"w": jnp.array([1.0, -2.0])}
    state = tx.init(params)
    emas = []
    for _ in range(2):
        updates, state = tx.update(grads, state, params)
        params = optax.apply_updates(params, updates)
        emas.append(np.asarray(state[-1].ema["w"]))
    # w: 1 -> 0.5 -> 0; ema: 0.9 * 1 + 0.1 * 0.5 = 0.95, then 0.9 * 0.95 + 0.1 * 0 = 0.855.
    # w: 2 -> 3 -> 4;   ema: 0.9 * 2 + 0.1 * 3 = 2.1,    then 0.9 * 2.1 + 0.1 * 4 = 2.29.
    np.testing.assert_allclose(emas, [[0.95, 2.1], [0.855, 2.29]], rtol=1e-6)
    np.testing.assert_allclose(params["w"], [0.0, 4.0])
    with pytest.raises(ValueError, match="needs the params"):
        tx.update(grads, state)


@pytest.mark.slow  # a whole training run (session 18: keeps make test under 10 min)
def test_a_param_ema_run_validates_and_keeps_the_average_and_trains_the_same(
        data_dir, tmp_path):
    plain, ema = _cfg(meta_steps=3), _cfg(meta_steps=3, param_ema=0.5)
    for name, cfg in (("plain", plain), ("ema", ema)):
        train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / name),
                    progress=False)
    # The average is only watched: the raw parameters follow the same path.
    _, _, raw_plain = train.load_params(str(tmp_path / "plain"), "latest")
    _, _, latest = train.load_state(str(tmp_path / "ema"), "latest")
    for x, y in zip(_leaves(raw_plain), _leaves(latest["params"]), strict=True):
        np.testing.assert_array_equal(x, y)
    # "best" (step 3, the only validation) holds the average, which is what was scored.
    _, _, best = train.load_params(str(tmp_path / "ema"), "best")
    average = train.scored_params(ema, latest["params"], latest["opt_state"])
    for x, y in zip(_leaves(best), _leaves(average), strict=True):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(
        _leaves(best), _leaves(latest["params"]), strict=True))
    val = methods.to_device(sw.load_split(data_dir, "meta_val"), ema.val_tasks)
    logged = json.loads((tmp_path / "ema" / "metrics.jsonl").read_text().splitlines()[-1])
    assert logged["val_evd_test_hard"] == pytest.approx(
        train._validation("mandril", ema, best, val), rel=1e-5)


def test_augmentation_draws_a_symmetry_of_the_same_task_and_demos(data_dir):
    # Same key: the same task and demos as without augmentation (whose keys it keeps),
    # moved by one D4 element, the same one in both environments.
    from jmandril.envs.spriteworld import symmetry

    split = methods.to_device(sw.load_split(data_dir, "meta_train"))
    plain_cfg, kinds = _cfg(), {"flip": {0, 4}, "dihedral": set(range(8))}
    drawn = {kind: set() for kind in kinds}
    for seed in range(24):
        key = jax.random.key(seed)
        plain, plain_states = methods.sample_slot(key, split, plain_cfg)
        for kind in kinds:
            task, states = methods.sample_slot(key, split, _cfg(augment=kind))
            matches = []
            for k in range(8):
                moved = [symmetry.transform(jnp.int32(k), t.inputs,
                                            jnp.stack([t.start, t.counts]), plain_states)
                         for t in (plain.train, plain.test)]
                if all(np.array_equal(m[0], t.inputs)
                       and np.allclose(m[1], jnp.stack([t.start, t.counts]))
                       for m, t in zip(moved, (task.train, task.test), strict=True)):
                    matches.append(k)
                    np.testing.assert_array_equal(states, moved[0][2])
            assert matches, f"seed {seed}, {kind}: not a symmetry of the plain task"
            drawn[kind].update(matches)
    for kind, allowed in kinds.items():
        assert drawn[kind] <= allowed and len(drawn[kind]) >= 2
    assert len(drawn["dihedral"]) >= 6  # 24 draws reach (nearly) all 8 elements


def test_expert_starts_target_is_the_demos_in_expectation(data_dir):
    # Visitations are linear in the start distribution: from every free cell at once
    # (the data's own start distribution) they must be the cached expert counts, which
    # the data generator computed on its own.
    split = methods.to_device(sw.load_split(data_dir, "meta_train"))
    mdp = sw.spriteworld_mdp()
    sample = jax.jit(methods.sample_slot, static_argnums=2)
    for i in range(3):
        free = jnp.flatnonzero(split.init[i, 0] > 0)
        target = methods.expert_target_from_starts(
            mdp, split.image[i, 0], split.cost[i, 0], free)
        np.testing.assert_allclose(target.start, split.init[i, 0], atol=1e-7)
        np.testing.assert_allclose(target.counts, split.expert_counts[i, 0], atol=1e-5)
    # In a drawn slot: the sampled demo's start, the expert's counts from it; the same
    # task and demo as with d_tr "demos" (same key), and the test target unchanged.
    for seed in range(4):
        key = jax.random.key(seed)
        task, states = sample(key, split, _cfg(d_tr="expert_starts"))
        plain, plain_states = sample(key, split, _cfg(d_tr="demos"))
        np.testing.assert_array_equal(states, plain_states)
        np.testing.assert_array_equal(task.train.start, plain.train.start)
        np.testing.assert_array_equal(task.test.counts, plain.test.counts)
        assert float(task.train.counts.sum()) == pytest.approx(mdp.horizon, abs=1e-4)
        assert not np.allclose(task.train.counts, plain.train.counts)  # expectation, not the demo
    # Augmented, the cost moves with the image: the target is the plain one, moved.
    from jmandril.envs.spriteworld import symmetry

    moved_any = False
    for seed in range(8):
        key = jax.random.key(seed)
        plain, _ = sample(key, split, _cfg(d_tr="expert_starts"))
        task, _ = sample(key, split, _cfg(d_tr="expert_starts", augment="dihedral"))
        maps = jnp.stack([plain.train.start, plain.train.counts])
        ok = [k for k in range(8)
              if np.allclose(symmetry.transform(jnp.int32(k), plain.train.inputs, maps,
                                                jnp.zeros(1, jnp.int32))[1],
                             jnp.stack([task.train.start, task.train.counts]), atol=1e-5)]
        assert ok, f"seed {seed}: the augmented target is not a symmetry of the plain one"
        moved_any |= 0 not in ok
    assert moved_any


@pytest.mark.slow  # a whole training run (session 18: keeps make test under 10 min)
def test_a_layer_scales_run_moves_its_log_scales_at_their_own_rate(data_dir, tmp_path):
    # Adam's first step moves every leaf whose gradient is nonzero by its rate exactly:
    # the kernels by outer_lr at most, the log-scales by layer_scale_lr.
    cfg = _cfg(meta_steps=1, eval_every=1, checkpoint_every=1, layer_scales=True,
               layer_scale_lr=0.1)
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "run"),
                progress=False)
    _, _, params = train.load_params(str(tmp_path / "run"), "latest")
    init = methods.init_params("mandril", cfg, jax.random.fold_in(jax.random.key(cfg.seed), 0))
    for name, layer in params["params"].items():
        np.testing.assert_allclose(abs(float(layer["log_scale"])), 0.1, rtol=1e-4)
        step = np.abs(np.asarray(layer["kernel"]) - np.asarray(init["params"][name]["kernel"]))
        assert step.max() <= cfg.outer_lr * (1 + 1e-4) and step.max() > 0.5 * cfg.outer_lr
