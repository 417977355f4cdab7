"""The Houses reward net (Table 3 on unique patches), its methods and the experiment."""

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jmandril import config, evaluate, maml, nets, report, train
from jmandril.envs.houses import classes as C
from jmandril.envs.houses import cloning, dataset, layout, patches, render
from jmandril.envs.houses import methods as M
from jmandril.envs.houses import task as task_lib

_DN = ("NHWC", "HWIO", "NHWC")


@pytest.fixture(scope="module")
def house():
    h = layout.generate_house(np.random.default_rng(5), 9)
    pano = render.panoramas(render.render_views(h))
    code = patches.encode_house(pano, h.free, task_lib.NUM_HELD, int(h.free.sum()) + 2)
    return h, pano, jax.tree_util.tree_map(jnp.asarray, code)


def _dense_trunk(p, images):
    """The reference: dense 'same' convolutions of one-hot images [N, 24, 32]."""
    x = jax.nn.one_hot(images, C.NUM_CLASSES, dtype=p["conv1_kernel"].dtype)
    x = jax.nn.relu(lax.conv_general_dilated(x, p["conv1_kernel"], (1, 1), ((2, 2), (2, 2)),
                                             dimension_numbers=_DN) + p["conv1_bias"])
    x = jax.nn.relu(lax.conv_general_dilated(x, p["conv2_kernel"], (1, 1), ((1, 1), (1, 1)),
                                             dimension_numbers=_DN) + p["conv2_bias"])
    return x.reshape(x.shape[0], -1)


def _random_params(net, code, seed=0):
    params = net.init(jax.random.key(seed), code)
    # Non-zero biases, so that padding and masking mistakes would show.
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.key(seed + 1), len(leaves))
    noisy = [x + 0.1 * jax.random.normal(k, x.shape, x.dtype)
             for x, k in zip(leaves, keys, strict=True)]
    return jax.tree_util.tree_unflatten(tree, noisy)


def test_patch_codes_compress_and_the_trunk_equals_dense_convolutions(house):
    h, pano, code = house
    cells = np.flatnonzero(h.free.ravel())
    views = pano[cells * 4].reshape(-1, 24, 32)
    assert code.sub.shape[0] < views.size / 5  # far fewer distinct patches than pixels
    trunk = nets.PanoramaTrunk()
    params = trunk.init(jax.random.key(0), code.pixel, code.sub, code.classes5)
    p = jax.tree_util.tree_map(lambda x: x + 0.1, params["params"])
    mine = trunk.apply({"params": p}, code.pixel, code.sub, code.classes5)[:views.shape[0]]
    ref = _dense_trunk(p, views)
    chex.assert_shape(mine, (views.shape[0], 24 * 32 * 32))
    np.testing.assert_allclose(mine, ref, atol=1e-5 * float(np.abs(ref).max()))


def test_each_state_sees_its_own_panorama_and_what_it_holds(house):
    h, pano, code = house
    net = nets.PanoramaNet(task_lib.NUM_HELD)
    params = _random_params(net, code)
    rewards = net.apply(params, code)
    S = task_lib.num_states(h)
    chex.assert_shape(rewards, (S,))
    # Reference: Table 3 literally, on the panorama of a few states.
    p = params["params"]
    rng = np.random.default_rng(0)
    free_poses = np.flatnonzero(np.repeat(h.free.ravel(), 4))
    for _ in range(6):
        held, pose = int(rng.integers(task_lib.NUM_HELD)), int(rng.choice(free_poses))
        feats = _dense_trunk(p["PanoramaTrunk_0"], pano[pose]).reshape(-1)  # [4 * 24576]
        x = jnp.concatenate([feats, jax.nn.one_hot(held, task_lib.NUM_HELD)])
        hidden = jax.nn.relu(x @ p["mlp_kernel"] + p["mlp_bias"])
        want = float((hidden @ p["head_kernel"][held])[0])
        got = float(rewards[held * 4 * h.free.size + pose])
        assert got == pytest.approx(want, rel=1e-4, abs=1e-5)
    blocked = ~np.repeat(h.free.ravel(), 4)
    np.testing.assert_array_equal(np.asarray(rewards).reshape(task_lib.NUM_HELD, -1)[:, blocked],
                                  0.0)


def test_the_houses_meta_gradient_matches_finite_differences(house):
    h, _, code = house
    code64 = code  # int leaves; the parameters below are float64
    table = task_lib.next_state_table(h)
    rng = np.random.default_rng(1)
    env = task_lib.draw_environment(rng, h)
    mdp = M.env_mdp(M.HouseSplit(
        code=code64, next_state=jnp.asarray(table), init=jnp.asarray(env.init, jnp.float64),
        success=None, expert_counts=None, demo_states=None, demo_actions=None, kind=None))
    states, _ = task_lib.sample_demos(jax.random.key(0), task_lib.house_mdp(h, env.init),
                                      env.log_policy, 3)
    train_t = maml.demo_target(mdp, code64, jnp.asarray(states))
    _, counts = M.expert(jnp.asarray(table), jnp.asarray(env.init, jnp.float64),
                          jnp.asarray(env.success, jnp.float64))
    test_t = maml.IRLTarget(code64, mdp.init, counts)
    task = maml.MetaTask(train_t, test_t)
    params = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64),
                                    M.init_params("mandril", None, jax.random.key(2)))

    def loss(p):
        return maml.meta_loss(p, mdp, M.reward_fn, task, inner_steps=2, inner_lr=3e-4)

    grads = jax.jit(jax.grad(loss))(params)
    direction = jax.tree_util.tree_map(
        lambda x: jax.random.normal(jax.random.key(3), x.shape, x.dtype), params)
    analytic = sum(float(jnp.vdot(g, d)) for g, d in zip(
        jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(direction), strict=True))
    f = jax.jit(lambda t: loss(jax.tree_util.tree_map(lambda p, d: p + t * d, params,
                                                      direction)))
    # ReLU kinks of the 3M-parameter net lie ~1e-8 away along a random direction, so
    # the step is tiny; float64 keeps the central difference accurate there.
    eps = 1e-9
    numeric = (float(f(eps)) - float(f(-eps))) / (2 * eps)
    assert analytic == pytest.approx(numeric, rel=1e-4)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("houses") / "tiny"
    dataset.generate(root, seed=1, preset="tiny", progress=False)
    return str(root)


def _cfg(**kw):
    base = config.load("houses_cpu").to_json()
    base.update(dict(batch_size=2, meta_steps=2, eval_every=2, checkpoint_every=1,
                     val_tasks=2, task_chunk=2, adapt_steps=2, scratch_steps=2))
    houses = {**base["houses"], "bc_steps": 2, "dagger_steps": 1}
    houses.update({k: kw.pop(k) for k in list(kw) if k in houses})
    base.update(kw, houses=houses)
    return config.from_dict(base)


@pytest.mark.slow  # a whole training run: kept out of make test's 10 minutes
def test_houses_training_validates_checkpoints_and_resumes(tiny_data, tmp_path):
    cfg = _cfg()
    out = tmp_path / "run"
    train.train("mandril", cfg, data_dir=tiny_data, out=str(out), progress=False,
                stop_after=1)
    summary = train.train("mandril", cfg, data_dir=tiny_data, out=str(out), resume=True,
                          progress=False)
    assert 0.0 <= summary["best_val_failure_rate"] <= 1.0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2]
    assert 0.0 <= rows[-1][M.VAL_KEY] <= 1.0
    # (That a resumed run equals an uninterrupted one is tested on SpriteWorld: the same
    # loop. Here: the Houses family's data, validation and checkpoints plug into it.)
    method, run_cfg, params = train.load_params(str(out), "latest")
    assert method == "mandril" and run_cfg.env == "houses"
    chex.assert_trees_all_equal_shapes(params, M.init_params("mandril", cfg, jax.random.key(0)))
    with pytest.raises(dataset.DataError, match="config env 'spriteworld' needs a spriteworld"):
        train.train("mandril", config.load("cpu"), data_dir=tiny_data, out=str(tmp_path / "y"),
                    progress=False)
    with pytest.raises(ValueError, match="unknown method 'lstm' for env 'houses'"):
        train.train("lstm", cfg, data_dir=tiny_data, out=str(tmp_path / "x"), progress=False)


def test_validation_environments_lie_in_their_own_houses_and_training_never_sees_them(
        tiny_data):
    houses = dataset.load_houses(tiny_data)
    house = dataset.load_split(tiny_data, "train").house
    train_rows, val_rows = M._train_rows(tiny_data, _cfg(val_tasks=2))
    assert houses["val"][house[val_rows]].all() and not houses["val"][house[train_rows]].any()
    # Fewer validation tasks than validation environments: training still skips them all.
    train_rows, val_rows = M._train_rows(tiny_data, _cfg(val_tasks=1))
    assert val_rows.size == 1 and not houses["val"][house[train_rows]].any()
    with pytest.raises(ValueError, match="exceeds the 2 validation environments"):
        M._train_rows(tiny_data, _cfg(val_tasks=3))


@pytest.mark.slow
def test_every_method_gives_a_success_rate_and_the_table_has_table5_layout(tiny_data):
    cfg = _cfg()
    data = M.load_eval(tiny_data, "test", cfg)
    prior = M.init_params("mandril", cfg, jax.random.key(0))
    res = {m: M.adapt(m, cfg, prior if m in M.TRAIN_METHODS else None, data, num_demos=5,
                      lr=(M.SCORING.rates(m, cfg) or [None])[0], seed=1)["success"]
           for m in M.METHODS}
    for m in M.METHODS:
        assert np.all((res[m] >= -1e-6) & (res[m] <= 1 + 1e-6)), m
    chex.assert_shape(res["mandril"], (data.num_envs, cfg.adapt_steps + 1))
    hs = cfg.houses
    chex.assert_shape(res["bc"], (data.num_envs, hs.bc_steps + 1))
    chex.assert_shape(res["dagger"], (data.num_envs, hs.bc_steps + 5 * hs.dagger_steps + 1))
    # DAgger is BC (same init, same demos) until its first round.
    np.testing.assert_array_equal(res["dagger"][:, :hs.bc_steps + 1], res["bc"])
    refs = M.references(tiny_data, "test", data)
    assert np.all(refs["expert"] >= task_lib.MIN_EXPERT_SUCCESS - 1e-6)
    # The same seed gives the same numbers; score_steps reads the curve's columns.
    again = M.adapt("scratch", cfg, None, data, num_demos=5, lr=cfg.scratch_lr, seed=1,
                    score_steps=[0, 2])["success"]
    np.testing.assert_array_equal(again, res["scratch"][:, [0, 2]])
    np.testing.assert_array_equal(
        M.adapt("bc", cfg, None, data, num_demos=5, lr=hs.bc_lrs[0], seed=1)["success"],
        res["bc"])
    # BC and DAgger compute only the steps asked for (meta-test's picked ones): the same
    # values, DAgger's rollouts included.
    last = hs.bc_steps + 5 * hs.dagger_steps
    some = [0, hs.bc_steps + 1, last]
    np.testing.assert_array_equal(
        M.adapt("dagger", cfg, None, data, num_demos=5, lr=hs.bc_lrs[0], seed=1,
                score_steps=some)["success"], res["dagger"][:, some])
    with pytest.raises(ValueError, match="score_steps must lie in"):
        M.adapt("bc", cfg, None, data, num_demos=5, lr=hs.bc_lrs[0], score_steps=[last])
    # The table: one seed's generic results, grouped as Table 5.
    fam = M.FAMILY
    entries = [evaluate.Entry("mandril", "mandril", cfg, prior), evaluate.Entry("bc", "bc", cfg)]
    results = evaluate.evaluate_entries(fam, entries, data_dir=tiny_data, demos=[5], seed=1,
                                        progress=False)
    tab = report.houses_table([results], ["mandril", "bc", "expert"])
    test = np.asarray(results["methods"]["mandril"]["splits"]["test"]["5"]["tasks_success"])
    per = results["methods"]["mandril"]
    step, lr = per["chosen_steps"]["5"], per["chosen_lr"]["5"]
    curve = M.adapt("mandril", cfg, prior, data, num_demos=5, lr=lr, seed=1)["success"]
    np.testing.assert_allclose(test, curve[:, step])
    assert tab["mandril"]["test"]["TOTAL"]["mean"] == pytest.approx(100 * test.mean())
    pick = np.asarray(data.kind) == task_lib.PICK_TO_ROOM
    if pick.any():
        assert tab["mandril"]["test"]["PICK"]["mean"] == pytest.approx(100 * test[pick].mean())
    bc = results["methods"]["bc"]
    curve = M.adapt("bc", cfg, None, data, num_demos=5, lr=bc["chosen_lr"]["5"], seed=1)
    np.testing.assert_allclose(bc["splits"]["test"]["5"]["tasks_success"],
                               curve["success"][:, bc["chosen_steps"]["5"]])
    assert tab["expert"]["test"]["TOTAL"]["mean"] == pytest.approx(100 * refs["expert"].mean())
    md = report.houses_markdown(tab)
    assert "TEST PICK" in md and "UNSEEN HOUSES TOTAL" in md


def test_a_doubled_irl_cap_continues_from_the_last_one_with_the_same_numbers(
        tiny_data, monkeypatch):
    cfg = _cfg()
    data = M.load_eval(tiny_data, "test", cfg, limit=2)
    prior = M.init_params("mandril", cfg, jax.random.key(0))
    for method, params, lr in (("mandril", prior, 0.1), ("scratch", None, cfg.scratch_lr)):
        fresh = M.adapt(method, M.SCORING.with_step_cap(method, cfg, 4), params, data, num_demos=2,
                        lr=lr, seed=1)["success"]
        resume = {}
        M.adapt(method, cfg, params, data, num_demos=2, lr=lr, seed=1, resume=resume)
        step, taken = M._irl_step, []
        monkeypatch.setattr(M, "_irl_step", lambda *a, step=step, taken=taken, **k: (
            taken.append(1) or step(*a, **k)))
        resumed = M.adapt(method, M.SCORING.with_step_cap(method, cfg, 4), params, data,
                          num_demos=2, lr=lr, seed=1, resume=resume)["success"]
        monkeypatch.undo()
        assert len(taken) == 2 * data.num_envs, method  # steps 3 and 4 of each
        np.testing.assert_array_equal(resumed, fresh, err_msg=method)
    # Another step size's state is not used.
    other = M.adapt("mandril", M.SCORING.with_step_cap("mandril", cfg, 4), prior, data, num_demos=2,
                    lr=0.03, seed=1, resume=resume)["success"]
    np.testing.assert_array_equal(other, M.adapt(
        "mandril", M.SCORING.with_step_cap("mandril", cfg, 4), prior, data, num_demos=2, lr=0.03,
        seed=1)["success"])


def test_a_diverged_adaptation_keeps_its_last_finite_score_and_counts_as_diverged(tiny_data):
    data = M.to_device(M.load_fields(tiny_data, "test"))
    row = jax.tree_util.tree_map(lambda x: x[0], data)
    goal = row.success.astype(jnp.float32)  # the true reward: the goal is worth 1
    assert float(M.reward_success(row, goal)) > 0.5
    # A non-finite reward or logits has no optimal policy (argmax over NaN would take
    # action 0 and score it): NaN, which the adaptation replaces by its last finite score.
    assert np.isnan(float(M.reward_success(row, goal.at[0].set(jnp.nan))))
    logits = jnp.zeros(row.next_state.shape)  # [S, A]
    assert np.isnan(float(cloning.policy_success(row, logits.at[0, 0].set(jnp.inf))))
    cfg = M.SCORING.with_step_cap("mandril", _cfg(), 4)
    two = M.load_eval(tiny_data, "test", cfg, limit=2)
    params = M.init_params("mandril", cfg, jax.random.key(0))
    for method, lr in (("mandril", 1e12), ("bc", 1e12)):
        out = M.adapt(method, M.SCORING.with_step_cap(method, cfg, 4), params, two, num_demos=2,
                      lr=lr, seed=0)
        success, diverged = out["success"], out["diverged"]
        assert np.isfinite(success).all() and diverged.any(), method  # the case exists
        for s, d in zip(success, diverged, strict=True):
            if d.any():  # from its first diverged step on, the last finite score
                first = int(np.argmax(d))
                assert first >= 1 and (s[first:] == s[first - 1]).all(), (method, s, d)
                assert d[first:].all()
    calm = M.adapt("mandril", cfg, params, two, num_demos=2, lr=1e-3, seed=0)
    assert not calm["diverged"].any()


def test_dagger_labels_its_rollouts_with_the_expert(tiny_data):
    data = M.to_device(M.load_fields(tiny_data, "test"))
    row = jax.tree_util.tree_map(lambda x: x[0], data)
    params = M.init_params("dagger", None, jax.random.key(0))
    states, labels = cloning._rollout_labels(jax.random.key(1), params, row)
    chex.assert_shape([states, labels], [(task_lib.HORIZON,)] * 2)
    log_pi, _ = M.expert(row.next_state, row.init, row.success)
    t = np.arange(task_lib.HORIZON)
    np.testing.assert_array_equal(labels, np.argmax(np.asarray(log_pi)[t, states], -1))
    assert float(row.init[states[0]]) > 0  # it starts from the randomised start


def test_houses_is_a_prior_task_family(tiny_data):
    from jmandril import prior as P

    data = M.to_device(M.load_fields(tiny_data, "train"))
    tasks = M.prior_tasks(data)
    assert len(tasks) == data.num_envs and tasks[0].expert_counts is not None
    K = data.demo_states.shape[1]
    cfg = P.PriorConfig(meta_steps=2, batch_size=2, inner_lr=0.1, train_demos=K)
    p = P.fit_prior(tasks, M.reward_net(), cfg, jax.random.key(0), progress=False)
    assert np.isfinite(p.losses).all()  # every demo goes to D_tr: D_test is the expert's
    fn = P._reward_fn(M.reward_net())
    row = jax.tree_util.tree_map(lambda x: x[1], data)
    np.testing.assert_array_equal(fn(p.params, tasks[1].inputs), M.reward_fn(p.params, row.code))
    # A task's meta-loss is the Houses method's: SGD on the demos, then the MaxEnt loss of
    # the expert's exact visitations.
    by_method = maml.meta_loss(p.params, M.env_mdp(row), M.reward_fn, maml.MetaTask(
        train=M.demo_target(row, K), test=M.expert_target(row)), inner_steps=1, inner_lr=0.1)
    np.testing.assert_allclose(P.meta_loss(p.params, fn, tasks[1], cfg), by_method, rtol=1e-5)
    # Without the counts it is scored on demos, which all went to D_tr: refused.
    with pytest.raises(ValueError, match=f"K >= {K + 1}"):
        P.fit_prior([t.replace(expert_counts=None) for t in tasks], M.reward_net(), cfg,
                    jax.random.key(0), progress=False)
    with pytest.raises(ValueError, match="expert_counts"):
        P.fit_prior([tasks[0].replace(expert_counts=None), *tasks[1:]], M.reward_net(), cfg,
                    jax.random.key(0), progress=False)
    # Adapting a prior reads the patch pytree too; another house's code is read with `on`.
    _, r = P.adapt(p, tasks[0], steps=1, on=tasks[1].inputs)
    chex.assert_shape(r, (tasks[1].mdp.num_states,))
    with pytest.raises(ValueError, match="same kind of pytree"):
        P.adapt(p, tasks[0], steps=1, on={"pixel": tasks[1].inputs.pixel})


def test_houses_config_errors_are_clear():
    with pytest.raises(ValueError, match="env must be"):
        _cfg(env="sprites")
    with pytest.raises(ValueError, match="houses.momentum must be in"):
        _cfg(momentum=1.5)
    with pytest.raises(ValueError, match="eval_envs must be >= 0"):
        M.load_eval("data/houses-cpu", "test", _cfg(), -1)


def test_the_reproduce_command_refuses_a_bad_only_before_any_work(tmp_path):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "houses" / "reproduce.py"
    spec = importlib.util.spec_from_file_location("houses_reproduce_only", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    where = ["--out", str(tmp_path / "out"), "--data", str(tmp_path / "data")]
    (tmp_path / "bad.json").write_text("[1")
    cases = {("--only", "bc"): "--only keeps its part of each seed in --keep DIR",
             ("--versus", str(tmp_path / "bad.json")): "--versus puts a table on the results "
                                                         "page: give --page too.",
             ("--versus", str(tmp_path / "bad.json"), "--page", str(tmp_path / "p.md")):
                 "--versus .*bad.json: is not readable JSON.",
             ("--only", "bc,bcx", "--keep", str(tmp_path / "k")):
                 "--only takes methods among mandril, pretrain, scratch, bc, dagger, got "
                 "'bc,bcx'."}
    for argv, message in cases.items():
        with pytest.raises(SystemExit, match=message):
            mod.main([*argv, *where])
    assert list(tmp_path.iterdir()) == [tmp_path / "bad.json"]  # no data, nothing written


@pytest.mark.slow
def test_the_reproduce_command_runs_end_to_end_and_resumes(tiny_data, tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "houses" / "reproduce.py"
    spec = importlib.util.spec_from_file_location("houses_reproduce", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "repro"
    argv = ["--data", tiny_data, "--out", str(out), "--seeds", "0", "--eval-envs", "2",
            "--set", "meta_steps=2", "--set", "batch_size=2", "--set", "val_tasks=2",
            "--set", "eval_every=2", "--set", "adapt_steps=1", "--set", "scratch_steps=1",
            "--set", "houses.bc_steps=1", "--set", "houses.dagger_steps=1",
            "--set", "task_chunk=2"]
    assert mod.main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    for m in M.METHODS:
        for sp in report.HOUSES_SPLITS:
            assert "TOTAL" in results["table"][m][sp]
            assert set(results["table"][m][sp]) <= set(report.GROUPS)
    assert (out / "houses_success.png").stat().st_size > 0
    assert (out / "houses_adaptation.png").stat().st_size > 0
    # Every method's step count is chosen on validation (BC's and DAgger's too, under
    # their caps), and the table reads the curves there.
    steps = results["chosen_steps"]["0"]
    assert set(steps) == set(M.METHODS)
    assert 0 <= steps["mandril"] <= 1 and 0 <= steps["scratch"] <= 1
    assert 0 <= steps["bc"] <= 1 and 0 <= steps["dagger"] <= 1 + 5
    seed0 = json.loads((out / "seed0" / "eval" / "results.json").read_text())
    # The rates picked among: the grid, widened on validation where a pick sits at an
    # edge (protocol.md's amendment; BC goes below 1e-3 on this tiny data set).
    for m in M.METHODS:
        tried = seed0["methods"][m]["rates_validated"]["5"]
        assert results["chosen_lr"]["0"][m] in tried
        assert set(seed0["methods"][m]["rates_tried"]) <= set(tried)
        assert set(seed0["methods"][m]["meta_val"]["5"]) == {f"{r:g}" for r in tried}
    for m, k in steps.items():
        cell = seed0["methods"][m]["splits"]["test"]["5"]
        if m in M.IRL_METHODS:  # BC and DAgger are scored at their picked step only
            assert cell["curve_success"][k] == pytest.approx(cell["success"][0])
        else:
            assert "curve_success" not in cell
        assert results["table"][m]["test"]["TOTAL"]["mean"] == pytest.approx(
            100 * np.mean(cell["tasks_success"]))
    first = (out / "results.csv").read_text()
    # A rerun finds the trained runs and the saved evaluation and gives the same table,
    # and writes the results page with the command at its top.
    page = tmp_path / "docs" / "houses.md"
    assert mod.main(argv + ["--page", str(page), "--keep", str(tmp_path / "keep")]) == 0
    assert (out / "results.csv").read_text() == first
    assert (tmp_path / "keep" / "seed0.json").is_file()  # kept, for a later part
    assert "[1, 2] still to run" in page.read_text()  # the config's seeds are 0, 1, 2
    measured = seed0["measured"]  # when, where and with which code
    assert f"Measured {measured['date']} on {measured['machine']}" in page.read_text()
    assert f"jmandril {seed0['code_version']}" in page.read_text()
    # A baseline evaluated alone, elsewhere, and kept for the seed: the same numbers.
    keep2 = tmp_path / "keep2"
    assert mod.main([*argv[:2], "--out", str(tmp_path / "elsewhere"), *argv[4:],
                     "--only", "bc", "--keep", str(keep2)]) == 0
    alone = json.loads((keep2 / "seed0-parts" / "bc.json").read_text())["per"]
    assert alone["splits"] == seed0["methods"]["bc"]["splits"]
    assert sorted(p.name for p in keep2.iterdir()) == ["seed0-parts"]  # no seed is whole
    headline = tmp_path / "docs" / "houses.json"
    assert mod.main(argv + ["--json", str(headline)]) == 0
    assert json.loads(headline.read_text()) == results["headline"]
    text = page.read_text()
    assert "Regenerate this page: `" in text and "--page" in text
    lr, steps = results["chosen_lr"]["0"]["dagger"], results["chosen_steps"]["0"]["dagger"]
    assert f"| DAgger | {lr:.3g}, {steps} steps |" in text  # the picks, a row per method
    assert results["table"]["mandril"]["test"]["TOTAL"]["mean"] is not None
    assert "| MandRIL (ours) |" in text and "TOTAL success against adaptation steps" in text
    assert "MandRIL minus each method" in text
    assert (page.parent / "houses_success.png").stat().st_size > 0
    assert "training" not in capsys.readouterr().out.split("paper (Table 5)")[-1]
    # `jmandril evaluate` on Houses runs gives the same numbers for that seed.
    from jmandril import cli

    runs = [str(out / "seed0" / m) for m in M.TRAIN_METHODS]
    assert cli.main(["evaluate", *runs, "--data", tiny_data, "--out", str(tmp_path / "ev"),
                     "--eval-envs", "2", "--seed", "0"]) == 0
    ev = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert ev["methods"]["mandril"]["splits"] == seed0["methods"]["mandril"]["splits"]
    assert (tmp_path / "ev" / "results.md").read_text().startswith("| method | TEST PICK")


@pytest.mark.slow
def test_the_v2_reproduce_command_keeps_seeds_and_writes_its_page_twice_alike(tiny_data,
                                                                             tmp_path):
    """Houses under protocol v2 end to end at a tiny size, two seeds: every pick says
    what it tried and under which cap, the seeds' curves (of different caps) are pooled,
    and a rerun reuses the kept seeds and writes the same page, JSON and figures."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "houses" / "reproduce.py"
    spec = importlib.util.spec_from_file_location("houses_reproduce_v2", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "out"
    argv = ["--config", "houses_cpu_v2", "--data", tiny_data, "--out", str(out),
            "--seeds", "0,1", "--eval-envs", "2", "--keep", str(tmp_path / "keep"),
            "--page", str(tmp_path / "page.md"), "--json", str(tmp_path / "h.json"),
            "--versus", str(Path(__file__).resolve().parents[1] / "docs" / "results" /
                            "houses.json")]
    for item in ("meta_steps=2", "batch_size=2", "val_tasks=2", "eval_every=2",
                 "checkpoint_every=2", "adapt_steps=1", "scratch_steps=1",
                 "houses.bc_steps=1", "houses.dagger_steps=1", "task_chunk=2"):
        argv += ["--set", item]
    assert mod.main(argv) == 0
    head = json.loads((tmp_path / "h.json").read_text())
    named = report.HOUSES_JSON_NAMES  # the JSON's names (scratch: per_task_irl)
    assert {(p["method"], p["seed"]) for p in head["picks"]} == {
        (named.get(m, m), s) for m in M.METHODS for s in (0, 1)}
    assert all(p["steps"] <= p["steps_cap"] and p["lr"] in p["lrs_tried"]
               for p in head["picks"])
    assert {(c["method"], c["seed"]) for c in head["training"]} == {
        (named.get(m, m), s) for m in M.TRAIN_METHODS for s in (0, 1)}
    text = (tmp_path / "page.md").read_text()
    assert "[2] still to run" in text and "(houses_training.png)" in text
    assert "Protocol v1 beside v2: TOTAL success" in text and "| MandRIL (ours) | " in text
    assert (tmp_path / "houses_training.png").stat().st_size > 10_000
    written = ("page.md", "h.json", "houses_success.png", "houses_adaptation.png",
               "houses_training.png")
    before = {name: (tmp_path / name).read_bytes() for name in written}
    assert mod.main(argv) == 0
    assert {name: (tmp_path / name).read_bytes() for name in written} == before
