import dataclasses
import datetime
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmandril import config, evaluate, irl, maml, planning, plotting, report, train
from jmandril.envs import spriteworld as sw
from jmandril.envs.spriteworld import methods

TINY = dict(batch_size=4, meta_steps=6, eval_every=3, checkpoint_every=2, val_tasks=4,
            inner_lr=0.05, outer_lr=0.01, spriteworld={"widths": [4, 4, 4, 4]})
SECTION = tuple(f.name for f in dataclasses.fields(config.SpriteWorldConfig))


def _cfg(**kw):
    """The tiny config; SpriteWorld's own keys go to its section."""
    sw = {**TINY["spriteworld"], **{k: kw.pop(k) for k in list(kw) if k in SECTION}}
    return config.from_dict({**TINY, **kw, "spriteworld": sw})


def _leaves(params):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(params)]


def test_shipped_configs_load_and_bad_configs_are_rejected_by_key(tmp_path):
    assert {"cpu", "paper", "houses_cpu", "houses_paper"} <= set(config.available())
    assert config.load("paper").spriteworld.widths == (256, 128, 64, 64)
    assert config.load("cpu", meta_steps=5).meta_steps == 5
    assert config.load("cpu", spriteworld={"d_tr": "demos"}).spriteworld.d_tr == "demos"
    assert config.load("cpu", spriteworld={"d_tr": "demos"}).spriteworld.widths == (64, 64, 32, 32)
    for name in config.available():  # a description says what it is for, briefly
        assert 0 < len(config.load(name).description) < 600
    cases = {
        "unknown config": lambda: config.load("nope"),
        r"unknown keys \['innr_steps'\]": lambda: config.from_dict({"innr_steps": 2}),
        r"section keys are written \['spriteworld.widths'\]":
            lambda: config.from_dict({"widths": [4, 4, 4, 4], "spriteworld": {}}),
        r"unknown keys \['spriteworld.width'\]":
            lambda: config.from_dict({"spriteworld": {"width": 4}}),
        "spriteworld.d_tr must be one of": lambda: config.from_dict({"spriteworld": {"d_tr": "x"}}),
        "section 'spriteworld' is for env 'spriteworld'":
            lambda: config.from_dict({"env": "houses", "spriteworld": {}}),
        "batch_size must be an int, got '8'": lambda: config.from_dict({"batch_size": "8"}),
        "batch_size must be an int, got 8.5": lambda: config.from_dict({"batch_size": 8.5}),
        "first_order must be true or false, got 'no'":
            lambda: config.from_dict({"first_order": "no"}),
        "inner_lr must be a finite number > 0, got inf":
            lambda: config.from_dict({"inner_lr": float("inf")}),
        r"spriteworld.widths must be a list of 4 ints":
            lambda: config.from_dict({"spriteworld": {"widths": [4, 4]}}),
        "houses must be a section": lambda: config.from_dict({"env": "houses", "houses": 3}),
        "a config is a JSON object": lambda: config.from_dict([1, 2]),
        r"sets \['param_ema'\], removed from jmandril":
            lambda: config.from_dict({"param_ema": 0.9, "widths": [4, 4, 4, 4]}),
        "adapt_lrs must be a list of numbers": lambda: config.from_dict({"adapt_lrs": 0.01}),
        r"seeds must be distinct ints >= 0, got \[1, 1\]":
            lambda: config.from_dict({"seeds": [1, 1]}),
        "seeds must be a list of ints": lambda: config.from_dict({"seeds": 3}),
        r"scratch_score_steps must be increasing step counts in \[0, scratch_steps = 20\]":
            lambda: config.from_dict({"scratch_steps": 20, "scratch_score_steps": [0, 30]}),
        "scratch_score_steps must be increasing":
            lambda: config.from_dict({"scratch_score_steps": [5, 2]}),
        r"train_demos_max \(2\) must be 0 or >= train_demos \(3\)":
            lambda: config.from_dict({"train_demos": 3, "spriteworld": {"train_demos_max": 2}}),
        r"cond_demos must be \[min, max\] with 1 <= min <= max, got \[5, 2\]":
            lambda: config.from_dict({"spriteworld": {"cond_demos": [5, 2]}}),
        "cond_demos must be a list of 2 ints":
            lambda: config.from_dict({"spriteworld": {"cond_demos": [1, 2, 3]}}),
        "cond_outer_lrs must be distinct finite step sizes":
            lambda: config.from_dict({"spriteworld": {"cond_outer_lrs": [1e-3, 1e-3]}}),
    }
    assert config.load("cpu").train_seeds == (0, 1, 2)
    assert config.from_dict({"seed": 7}).train_seeds == (7,)
    for message, make in cases.items():
        with pytest.raises(config.ConfigError, match=message):
            make()
    for bad_rates in ([0.01, 0.01], [0.0], [float("nan")]):
        with pytest.raises(ValueError, match="scratch_lrs must be distinct finite step sizes"):
            config.from_dict({"scratch_lrs": bad_rates})
    with pytest.raises(ValueError, match="scratch_lrs must be a list of numbers"):
        config.from_dict({"scratch_lrs": [True]})
    # A run.json written before sections (flat keys at their defaults for removed knobs)
    # still reads as the same config.
    old = {"widths": [8, 8, 4, 4], "d_tr": "expert", "param_ema": 0.0, "augment": "none",
           "momentum": 0.5, "batch_size": 4}
    cfg = config.from_dict(old)
    assert cfg.spriteworld.widths == (8, 8, 4, 4) and cfg.spriteworld.d_tr == "expert"
    assert cfg.houses == config.HousesConfig() and cfg.batch_size == 4
    assert config.from_dict(cfg.to_json()) == cfg and "houses" not in cfg.to_json()
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        config.load(str(bad))
    bad.write_text("[1]")
    with pytest.raises(ValueError, match="a config is a JSON object"):
        config.load(str(bad))
    assert config.parse_overrides(["spriteworld.widths=[8,8,4,4]", "seed=3", "env=houses"]) == {
        "spriteworld": {"widths": [8, 8, 4, 4]}, "seed": 3, "env": "houses"}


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
    assert m == method and cfg.spriteworld.widths == (4, 4, 4, 4)
    assert all(np.isfinite(x).all() for x in _leaves(params))


@pytest.mark.slow
def test_the_paper_config_trains_unchanged_on_a_cpu(tmp_path):
    # The GPU config's code path (Table 2 widths, batch 16, no task chunks, and task_map
    # "auto", which is vmap on a GPU: forced here) must build and step here too; only
    # the step counts are shortened.
    sizes = {"meta_train": 16, "meta_val": 4, "test_new_positions": 4, "test_new_sprites": 4}
    sw.generate(tmp_path / "data", seed=11, sizes=sizes, num_demos=4, progress=False)
    cfg = config.load("paper", meta_steps=1, eval_every=1, checkpoint_every=1)
    assert (cfg.spriteworld.widths, cfg.batch_size, cfg.task_map, cfg.task_chunk) == (
        (256, 128, 64, 64), 16, "auto", 0)
    cfg = cfg.replace(task_map="vmap")
    summary = train.train("mandril", cfg, data_dir=str(tmp_path / "data"),
                          out=str(tmp_path / "run"), progress=False)
    assert summary["finished_step"] == 1 and np.isfinite(summary["best_val_evd_test_hard"])


def test_resuming_over_a_damaged_latest_checkpoint_is_one_clear_error(data_dir, tmp_path):
    cfg = _cfg()
    out = tmp_path / "run"
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(out), progress=False,
                stop_after=2)
    chunks = [f for f in (out / "checkpoints" / "latest").rglob("*")
              if f.is_file() and "ocdbt" in str(f)]
    assert chunks
    for f in chunks:
        f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"the latest checkpoint \(step 2\) cannot be "
                                         r"resumed .*damaged or of another net") as info:
        train.train("mandril", cfg, data_dir=str(data_dir), out=str(out), progress=False,
                    resume=True)
    assert "\n" not in str(info.value) and len(str(info.value)) < 500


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
    # Seeds and the tuned rates only say which runs `reproduce` makes: no difference.
    train.train("pretrain", _cfg(meta_steps=1, seeds=[0, 5], cond_outer_lrs=[1e-3]),
                data_dir=str(data_dir), out=str(tmp_path / "z"), resume=True, progress=False)
    # A damaged checkpoint names the run, the checkpoint and its step, and what to do.
    damaged = tmp_path / "damaged"
    shutil.copytree(tmp_path / "z", damaged)
    for f in (damaged / "checkpoints" / "best").rglob("*"):
        if f.is_file() and f.stat().st_size > 16 and f.suffix != ".json":
            f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"the best checkpoint \(step 1\) cannot be read .*"
                                         r"evaluate the latest one if it is intact"):
        train.load_params(str(damaged), "best")
    assert train.load_params(str(damaged), "latest")[0] == "pretrain"  # the other is intact
    (damaged / "run.json").write_text('{"method": "pretrain", "config"')
    with pytest.raises(ValueError, match="run.json is damaged"):
        train.load_params(str(damaged))
    (damaged / "run.json").write_text('{"method": 3, "config": {}}')
    with pytest.raises(ValueError, match="needs a 'method' string"):
        train.load_params(str(damaged))
    with pytest.raises(ValueError, match="batch_size"):
        train.train("mandril", _cfg(batch_size=64), data_dir=str(data_dir),
                    out=str(tmp_path / "w"))


def test_a_nan_stops_the_run_naming_the_step_and_keeps_the_checkpoint(data_dir, tmp_path):
    with pytest.raises(train.TrainingError,
                       match="non-finite .* at step 1; no checkpoint was saved before it"):
        train.train("mandril", _cfg(inner_lr=1e30, outer_lr=1e30), data_dir=str(data_dir),
                    out=str(tmp_path / "nan"), progress=False)
    assert not (tmp_path / "nan" / "checkpoints" / "latest").exists() or not list(
        (tmp_path / "nan" / "checkpoints" / "latest").iterdir())


def test_a_run_whose_every_validation_diverged_says_so_when_asked_for_best(
        data_dir, tmp_path, monkeypatch, capsys):
    # A validation task's adaptation diverging (NaN EVD) is not a training failure; the
    # run finishes, but no step can become "best", and loading it must say why.
    import dataclasses

    monkeypatch.setattr(methods, "FAMILY", dataclasses.replace(
        methods.FAMILY, validate=lambda *args: float("nan")))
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
    cfg = _cfg()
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
        compiled = methods._compiled("mandril", methods._program_config(cfg),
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
    cfg = _cfg()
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
    cfg = _cfg()
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    # Huge steps leave the parameters finite but overflow the reward (or its planner):
    # the step's own check cannot see it, the scores would be NaN from there on.
    kept = {lr: methods.adapt_and_score("mandril", cfg, params, data, num_demos=1, steps=4,
                                        lr=lr) for lr in (1e2, 1e8)}
    monkeypatch.setattr(methods, "_last_finite", lambda history, metrics: history)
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


def _table_refuses_damaged_results(results: dict, path: Path, capsys, count: int = 60):
    """The results-file corpus: `count` seeded mutations of `results` (keys dropped,
    types swapped, numbers out of range) through `jmandril table`, each of which prints
    a table (a field the table does not read) or is refused in one line naming the
    file; those of the fields every table reads are always refused."""
    from conftest import json_mutations
    from jmandril import cli

    cases = json_mutations(results)
    rng = np.random.default_rng(0)
    read = [c for c in cases if c[0].split(" ")[-1] in ("methods", "references", "demos")
            or c[0].split(" ")[0] in ("methods", "references", "demos")]
    for label, mutate in read + [cases[i] for i in rng.permutation(len(cases))[:count]]:
        broken = json.loads(json.dumps(results))
        mutate(broken)
        path.write_text(json.dumps(broken))
        code = cli.main(["table", str(path)])
        out = capsys.readouterr()
        assert code in (0, 2), label
        if code == 2 or (label, mutate) in read:
            assert code == 2 and out.err.count("\n") == 1 and str(path) in out.err, (label, out)


def test_evaluate_runs_writes_results_tables_and_plots(data_dir, tmp_path, capsys):
    from jmandril import report

    cfg = _cfg(meta_steps=1, adapt_steps=2, scratch_steps=2)
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "m"), progress=False)
    rates = [cfg.inner_lr, 30 * cfg.inner_lr]
    results = evaluate.evaluate_runs([str(tmp_path / "m")], data_dir=str(data_dir), demos=[2],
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
    val = {lr: methods.adapt_and_score("mandril", cfg, params, split["meta_val"], num_demos=2,
                                        steps=2, lr=lr)["evd_test_hard"] for lr in rates}
    lr, step = evaluate.pick_rate_and_step(val)
    per = results["methods"]["mandril"]
    assert (per["chosen_lr"]["2"], per["chosen_steps"]["2"]) == (lr, step)
    assert per["rates_tried"] == rates and set(per["meta_val"]["2"]) == {f"{r:g}" for r in rates}
    test = methods.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
                                    num_demos=2, steps=2, lr=lr)["evd_test_hard"]
    np.testing.assert_allclose(cell["tasks_evd_test_hard"], test[:, step], rtol=1e-5, atol=1e-5)
    full = methods.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
                                    num_demos=2, steps=2, lr=lr)
    some = methods.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
                                    num_demos=2, steps=2, lr=lr, score_steps=[0, 2])
    for k in methods.METRICS:
        np.testing.assert_allclose(some[k], full[k][:, [0, 2]], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="score_steps must be increasing"):
        methods.adapt_and_score("mandril", cfg, params, split["meta_val"], num_demos=2,
                                 steps=2, lr=lr, score_steps=[2, 0])
    assert results["methods"]["scratch"]["chosen_lr"]["2"] in (cfg.scratch_lr,
                                                               3 * cfg.scratch_lr)
    assert f"{lr:g}@{step} |" in report.picks(results).splitlines()[2]
    best = per["meta_val"]["2"][f"{lr:g}"]["hard"][0]
    assert best == pytest.approx(val[lr][:, step].mean())
    assert f"{lr:g} {best:.2f}" in report.picks(results)
    with pytest.raises(ValueError, match="adapt_lrs must be distinct"):
        evaluate.evaluate_runs([str(tmp_path / "m")], data_dir=str(data_dir), demos=[2],
                               out=str(tmp_path / "x"), adapt_lrs=[], progress=False)
    mean, ci = cell["evd_test_hard"]
    assert mean >= -1e-3 and ci >= 0
    saved = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert saved["data_seed"] == 11 and saved["demos"] == [2]
    _table_refuses_damaged_results(saved, tmp_path / "damaged.json", capsys)
    rows = (tmp_path / "eval" / "results.csv").read_text().splitlines()
    assert rows[0] == "method,split,demos,metric,mean,ci95,ci_low,ci_high,per_seed"
    assert len(rows) > 2 * 2 * 4
    assert sum("evd_test_soft" in r for r in rows) == sum("evd_test_hard" in r for r in rows) == 4
    assert sum(r.startswith("reference:") for r in rows) == 2 * 12
    text = report.table(results)
    assert "mandril" in text and "ref: goal-unknown oracle" in text and "MandRIL prior" in text
    # The soft table carries the soft references (the true reward's is the expert's own,
    # above 0) and the prior's soft EVD, not the hard ones.
    soft = report.table(results, "evd_test_soft")
    refs = results["references"]["test_new_positions"]
    assert f"{refs['true_test_soft'][0]:.2f} [" in soft and refs["true_test_soft"][0] > 0
    prior = cell["prior_evd_test_soft"][0]
    # Each policy's figures are at the step size and count picked on meta-val for that
    # policy, and the prior's are before the first step.
    for kind in ("hard", "soft"):
        suffix = "_soft" if kind == "soft" else ""
        lr, picked = per["chosen_lr" + suffix]["2"], per["chosen_steps" + suffix]["2"]
        curve = methods.adapt_and_score("mandril", cfg, params, split["test_new_sprites"],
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
    # Intervals print as [low, high] (here a normal one over one seed's tasks).
    shown = f"{mean:+.2f} [{mean - ci:+.2f}, {mean + ci:+.2f}]{'*' if abs(mean) > ci else ''}"
    assert shown in paired.splitlines()[-1].split(" | ")[2]
    # The markdown tables (the README's) carry the same figures, the lowest method
    # mean of each column in bold.
    md = report.paired_table(results, markdown=True).splitlines()
    assert md[-1].startswith("| scratch |") and shown in md[-1].split(" | ")[2]
    md = report.table(results, markdown=True).splitlines()
    assert md[1] == "| method | new positions: 2 | new sprites: 2 |" and len(md) == 3 + 2 + 4
    means = {n: results["methods"][n]["splits"]["test_new_sprites"]["2"]["evd_test_hard"][0]
             for n in ("mandril", "scratch")}
    low = min(means, key=means.get)
    row = next(r for r in md if r.startswith(f"| {report.LABELS[low]} |"))
    assert f"**{means[low]:.2f} [" in row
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
    # Older results kept the prior as the step curve's first entry.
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
    with pytest.raises(ValueError, match="not a jmandril results file"):
        (tmp_path / "h.json").write_text('{"methods": {}}')
        report.load_results(tmp_path / "h.json")
    houses = json.loads(json.dumps(results))
    houses["env"], houses["references"] = "houses", {"test": {}, "unseen": {}}
    (tmp_path / "hs.json").write_text(json.dumps(houses))
    with pytest.raises(ValueError, match="holds houses results; this needs spriteworld"):
        report.load_results(tmp_path / "hs.json")
    (tmp_path / "r.json").write_text('{"methods": {}, "demos": [1], "references": {}}')
    with pytest.raises(ValueError, match="no references for test_new_positions"):
        report.load_results(tmp_path / "r.json")
    # Two runs of one method (e.g. two seeds) are kept apart, not overwritten; a copy
    # of a run scores exactly what the run scores.
    shutil.copytree(tmp_path / "m", tmp_path / "m2")
    runs = [str(tmp_path / "m"), str(tmp_path / "m2")]
    both = evaluate.evaluate_runs(runs, data_dir=str(data_dir), demos=[2], baselines=False,
                                  adapt_lrs=rates, out=str(tmp_path / "eval2"), progress=False)
    assert set(both["methods"]) == {f"mandril:{r}" for r in runs}
    first, second = (both["methods"][f"mandril:{r}"]["splits"] for r in runs)
    assert first == second == results["methods"]["mandril"]["splits"]
    assert report._prior(both, "test_new_sprites", "test") is not None
    self_paired = report.paired_table(both, against=f"mandril:{runs[0]}").splitlines()[-1]
    assert self_paired.count("+0.00 [+0.00, +0.00]") == 2 and "*" not in self_paired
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
        evaluate.evaluate_runs(runs[:1] * 2, data_dir=str(data_dir), demos=[2],
                               out=str(tmp_path))
    # The page: every table, the command that regenerates it, the files beside it.
    written = report.write_page(tmp_path / "eval", tmp_path / "docs" / "sw.md", "CMD")
    page = (tmp_path / "docs" / "sw.md").read_text()
    assert "Regenerate this page: `CMD`" in page and md[1] in page
    assert results["measured"]["date"] in page and "core" in results["measured"]["machine"]
    assert {p.name for p in written} >= {"sw.md", "sw.json", "sw.csv"}
    # One evaluation keeps each trained run's curves (a dict, not per seed): in the JSON.
    curves = json.loads((tmp_path / "docs" / "sw.json").read_text())["training"]
    assert [c["method"] for c in curves] == ["mandril"] and curves[0]["steps"]


@pytest.fixture
def footers(monkeypatch):
    """The footers `plotting.save_png` is given, in order; it still writes the file."""
    seen = []
    real = plotting.save_png
    monkeypatch.setattr(plotting, "save_png", lambda fig, out, dpi=110, footer=None: (
        seen.append(footer), real(fig, out, dpi, footer)))
    return seen


def test_the_reward_pictures_show_the_conditional_rewards_that_are_scored(data_dir, tmp_path,
                                                                         footers, capsys,
                                                                         monkeypatch):
    cfg = _cfg(meta_steps=1, adapt_steps=1, scratch_steps=1)
    for method in ("mandril", "democond"):
        train.train(method, cfg, data_dir=str(data_dir), out=str(tmp_path / method),
                    progress=False)
    split = methods.to_device(sw.load_split(data_dir, "test_new_positions"))
    name, reward_of = report._conditional_reward_fn(str(tmp_path / "democond"))
    reward = reward_of(split, 1, 2)
    _, _, params = train.load_params(str(tmp_path / "democond"), "best")
    scored = methods.adapt_and_score("democond", cfg, params, split, num_demos=2, steps=0,
                                     lr=cfg.inner_lr)["evd_test_hard"][1, 0]
    mdp = sw.spriteworld_mdp(np.asarray(split.init[1, 1]))
    assert name == "democond"
    assert float(irl.evd_of_reward(mdp, -split.cost[1, 1], reward)) == pytest.approx(
        float(scored), rel=1e-5, abs=1e-5)
    out = tmp_path / "rewards.png"
    report.plot_rewards(str(tmp_path / "mandril"), str(data_dir), str(out), tasks=1, demos=2,
                        conditional=[str(tmp_path / "democond")])
    assert out.stat().st_size > 0
    # Drawn now, from the run's seed: the footer names both.
    assert footers[-1].startswith(f"jmandril; training seed {cfg.seed}; measured "
                                     f"{datetime.date.today().isoformat()} on ")
    with pytest.raises(ValueError, match="not a SpriteWorld conditional"):
        report.plot_rewards(str(tmp_path / "mandril"), str(data_dir), str(out), tasks=1,
                            demos=2, conditional=[str(tmp_path / "mandril")])
    # The defaults (3 tasks, 5 demos) shrink to a small data set's 2 demos a task; the
    # adaptation drawn is the one asked for (what meta-val picked), named in its title.
    import matplotlib.axes

    titles = []
    real_title = matplotlib.axes.Axes.set_title
    monkeypatch.setattr(matplotlib.axes.Axes, "set_title", lambda ax, t, *a, **k: (
        titles.append(t), real_title(ax, t, *a, **k))[1])
    report.plot_rewards(str(tmp_path / "mandril"), str(data_dir), str(tmp_path / "d.png"),
                        adapt=(3e-3, 2), scratch=(1e-2, 3))
    assert (tmp_path / "d.png").stat().st_size > 0
    assert "after 2 steps at 0.003" in titles and "scratch after 3 steps at 0.01" in titles
    # `show spriteworld` takes its defaults from the data too, and a run directory given
    # for the data set is named as one, with the data set it was trained on.
    from jmandril import cli

    assert cli.main(["show", "spriteworld", str(data_dir), "--out", str(tmp_path / "s.png")]) == 0
    assert cli.main(["show", "spriteworld", str(tmp_path / "mandril"), "--out",
                     str(tmp_path / "r.png")]) == 2
    err = capsys.readouterr().err
    assert "is a training run, not a SpriteWorld data set; it was trained on" in err
    assert "jmandril data spriteworld --out" not in err and not (tmp_path / "r.png").exists()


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
        task, states, _ = sample(key, split, _cfg(d_tr="expert_starts"))
        plain, plain_states, _ = sample(key, split, _cfg(d_tr="demos"))
        np.testing.assert_array_equal(states, plain_states)
        np.testing.assert_array_equal(task.train.start, plain.train.start)
        np.testing.assert_array_equal(task.test.counts, plain.test.counts)
        assert float(task.train.counts.sum()) == pytest.approx(mdp.horizon, abs=1e-4)
        assert not np.allclose(task.train.counts, plain.train.counts)  # expectation, not the demo


def _fake_results(seed: int, shift: float, n: int = 6) -> dict:
    """A SpriteWorld results dict of evaluate_runs's layout, with made-up task scores."""
    rng = np.random.default_rng(seed)
    splits = report.TEST_SPLITS
    refs = {s: {f"{r}_{e}{k}": rng.uniform(5, 20, n).tolist() for r in report.REFERENCES
                for e in ("train", "test") for k in ("", "_soft")} for s in splits}
    res = {"env": "spriteworld", "demos": [1, 2], "data": "d", "data_seed": 0, "seed": seed,
           "code_version": "x", "measured": {"date": "2026-01-01", "machine": "2-core test"},
           "reference_tasks": refs, "groups": {s: {} for s in splits},
           "references": {s: {k: list(evaluate.mean_ci(v)) for k, v in refs[s].items()}
                          for s in splits}, "methods": {}}
    for j, name in enumerate(("mandril_expert", "scratch", "democond")):
        cells = {}
        for s in splits:
            cells[s] = {}
            for d in ("1", "2"):
                cell = {}
                for m in methods.METRICS:
                    tasks = (rng.uniform(0, 20, n) + shift * j).tolist()
                    cell[m], cell[f"tasks_{m}"] = list(evaluate.mean_ci(tasks)), tasks
                    cell[f"prior_{m}"] = [10.0, 1.0]
                cells[s][d] = cell
        lr = None if name == "democond" else 0.01
        res["methods"][name] = {
            "run": f"r{seed}/{name}", "method": name.split("_")[0], "config": {},
            "rates_tried": [] if lr is None else [lr], "splits": cells, "meta_val": {},
            "chosen_lr": {"1": lr, "2": lr}, "chosen_steps": {"1": seed, "2": 3},
            "chosen_lr_soft": {"1": lr, "2": lr}, "chosen_steps_soft": {"1": 1, "2": 2}}
    return res


def test_pooled_seeds_give_bootstrap_intervals_and_the_page_and_json_agree(tmp_path):
    per_seed = [_fake_results(s, shift=2.0) for s in (0, 1, 2)]
    pooled = evaluate.pool_seeds(per_seed, rename={"mandril_expert": "mandril"},
                                 out=str(tmp_path / "all"))
    assert pooled["seeds"] == [0, 1, 2] and list(pooled["methods"])[0] == "mandril"
    # A kept file may hold its methods in another order (sorted keys): the same pool.
    shuffled = dict(per_seed[1], methods=dict(sorted(per_seed[1]["methods"].items())))
    assert list(shuffled["methods"]) != list(per_seed[0]["methods"])
    again = evaluate.pool_seeds([per_seed[0], shuffled, per_seed[2]],
                                rename={"mandril_expert": "mandril"})
    assert json.dumps(again["methods"]) == json.dumps(pooled["methods"])  # NaN != NaN
    with pytest.raises(ValueError, match="different methods"):
        evaluate.pool_seeds([per_seed[0], dict(per_seed[1], methods={
            k: v for k, v in per_seed[1]["methods"].items() if k != "scratch"})])
    cell = pooled["methods"]["scratch"]["splits"]["test_new_sprites"]["2"]
    tasks = np.array([r["methods"]["scratch"]["splits"]["test_new_sprites"]["2"]
                      ["tasks_evd_test_hard"] for r in per_seed])
    assert cell["evd_test_hard"][0] == pytest.approx(tasks.mean())
    np.testing.assert_allclose(cell["per_seed_evd_test_hard"], tasks.mean(1))
    low, high = cell["ci_evd_test_hard"]
    assert low < tasks.mean() < high and cell["evd_test_hard"][1] == pytest.approx((high - low) / 2)
    zero = np.array(pooled["reference_tasks"]["test_new_sprites"]["zero_test"])
    assert cell["tail_evd_test_hard"] == pytest.approx((tasks > zero).mean())
    assert pooled["methods"]["scratch"]["chosen_steps"]["1"] == [0, 1, 2]
    # The bootstrap carries the seeds' spread: seeds that disagree widen the interval,
    # a seed's constant offset on every task cannot hide in the tasks' spread.
    same = np.tile(np.linspace(0, 1, 8), (3, 1))
    apart = same + np.array([[0.0], [5.0], [10.0]])
    m0, l0, h0 = evaluate.interval(same)
    m1, l1, h1 = evaluate.interval(apart)
    assert h1 - l1 > 5 * (h0 - l0) and m1 == pytest.approx(m0 + 5)
    assert evaluate.interval(apart) == (m1, l1, h1)  # seeded: the same figures every time
    # One seed: the normal interval over tasks (what a single evaluation reports).
    m, lo, hi = evaluate.interval(same[:1])
    assert (m, (hi - lo) / 2) == pytest.approx(evaluate.mean_ci(same[0]))
    # Tables, the paired table (over seeds and tasks), the tails and the picks print.
    assert "paired over seeds and tasks" in report.paired_table(pooled)
    assert "democond s2" in report.picks(pooled)
    assert "share of tasks" in report.tails(pooled)
    # The page and its JSON come from the same results: every headline cell's mean is
    # the page's figure for it, and every paired difference the paired table's.
    report.plot(pooled, str(tmp_path / "all" / "evd_test_env.png"))
    written = report.write_page(tmp_path / "all", tmp_path / "docs" / "sw.md", "CMD")
    assert {p.name for p in written} >= {"sw.md", "sw.json", "sw_full.json", "sw.csv",
                                         "sw_evd_test_env.png"}
    page = (tmp_path / "docs" / "sw.md").read_text()
    head = json.loads((tmp_path / "docs" / "sw.json").read_text())
    assert head["seeds"] == [0, 1, 2] and head["command"] == "CMD"
    assert {c["method"] for c in head["cells"]} == {"mandril", "scratch", "democond"}
    first = page.split("<!-- evd_test_hard (")[1].split("<!--")[0]  # the test-env table
    rows = {line.split(" | ")[0][2:]: line for line in first.splitlines()
            if line.startswith("| ") and " [" in line}
    for c in head["cells"]:
        if c["metric"] == "evd_test_hard":
            assert f"{c['mean']:.2f} [{c['ci_low']:.2f}, {c['ci_high']:.2f}]" in rows[
                report.LABELS[c["method"]]]
    paired = report.paired_table(pooled, markdown=True)
    for c in head["paired"]:
        if c["metric"] == "evd_test_hard":
            assert c["ci_low"] <= c["diff_mean"] <= c["ci_high"]
            assert f"{c['diff_mean']:+.2f} [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}]" in paired
    assert head["references"]["zero"]["test_new_sprites"]["evd_test_hard"] == \
        pooled["references"]["test_new_sprites"]["zero_test"][0]
    csv_rows = (tmp_path / "docs" / "sw.csv").read_text().splitlines()
    assert csv_rows[0].endswith("ci_low,ci_high,per_seed") and len(csv_rows[1].split(";")) == 3
    with pytest.raises(ValueError, match="differ in demos"):
        evaluate.pool_seeds([per_seed[0], {**per_seed[1], "demos": [1]}])
    # A results file with fields of the wrong type is refused by field, in one line.
    assert report.load_results(tmp_path / "all")["seeds"] == [0, 1, 2]
    for field, mutate in {
            "'demos' must be a non-empty list of counts >= 1": lambda r: r.update(demos="1,2"),
            "methods.scratch must be an object": lambda r: r["methods"].update(scratch=[1]),
            r"methods.scratch.splits.test_new_sprites.2.evd_test_hard must be \[mean, ci\]":
                lambda r: r["methods"]["scratch"]["splits"]["test_new_sprites"]["2"].update(
                    evd_test_hard="x"),
            "references.test_new_sprites must be an object":
                lambda r: r["references"].update(test_new_sprites=[])}.items():
        bad = json.loads(json.dumps(pooled))
        mutate(bad)
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=field):
            report.load_results(tmp_path / "bad.json")


def test_the_d_tr_rule_reads_meta_val_at_each_seeds_pick():
    # docs/protocol.md rule 5, by hand: expert's seed means at its picks are 5 and 7 over
    # the two demo counts (mean 6); demos' are 6.02 and 6 (mean 6.01): within 0.05, so
    # the paper's form stays the default. Lower expert figures make expert the default.
    def run(form, scores):
        return {"method": "mandril", "config": {"spriteworld": {"d_tr": form}},
                "chosen_lr": {"1": [0.01, 0.001], "2": [0.01, 0.01]},
                "meta_val": [{"1": {"0.01": {"hard": [scores[0], 0]}, "0.001": {"hard": [99, 0]}},
                              "2": {"0.01": {"hard": [scores[1], 0]}}},
                             {"1": {"0.01": {"hard": [99, 0]}, "0.001": {"hard": [scores[0], 0]}},
                              "2": {"0.01": {"hard": [scores[1], 0]}}}]}
    results = {"demos": [1, 2], "methods": {"mandril": run("expert", (5.0, 7.0)),
                                            "mandril_demos": run("demos", (6.02, 6.0))}}
    assert report.meta_val_score(results["methods"]["mandril"], [1, 2]) == pytest.approx(6.0)
    assert report.d_tr_rule(results).endswith("the default is 'demos'")
    results["methods"]["mandril"] = run("expert", (4.0, 7.0))
    assert report.d_tr_rule(results).endswith("the default is 'expert'")
    del results["methods"]["mandril_demos"]
    assert "needs a MandRIL run of each form" in report.d_tr_rule(results)


def test_an_infinite_step_is_not_taken_and_the_task_is_counted_as_diverged(data_dir):
    data = methods.to_device(sw.load_split(data_dir, "meta_val"), limit=3)
    cfg = _cfg()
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


def _toy_family(curves: dict, grid):
    """A Family whose adaptation returns fixed curves: {lr: (val [N, K], test [N, K],
    diverged [N, K])}; val and test splits are just task counts."""
    from jmandril import family

    def adapt(method, cfg, params, data, *, num_demos, lr, score_steps=None, seed=0,
              split_index=0, test_only=False, resume=None):
        val, test, diverged = (np.asarray(c, np.float64) for c in curves[lr])
        full = val if split_index < 0 else test
        at = list(range(full.shape[1])) if score_steps is None else list(score_steps)
        cols = [grid.index(t) for t in at] if split_index < 0 and score_steps is not None \
            else at
        return {"evd_test_hard": full[:, cols], "diverged": diverged[:, cols].astype(bool)}

    scoring = family.Scoring(
        val_split="val", test_splits=("test",), metrics=("evd_test_hard",),
        picks={"hard": "evd_test_hard"}, metric_kind={"evd_test_hard": "hard"},
        higher_is_better=False, baselines=("toy",), load=lambda *a: 2,
        max_demos=lambda d: 5, rates=lambda m, c: list(curves),
        adapt=adapt, references=lambda *a: {}, groups=lambda d: {},
        score_grid=lambda m, c: grid)
    return family.Family(name="toy", methods=(), val_key="v", default_data="",
                         read_manifest=lambda d: {"seed": 0}, load_train_strata=None,
                         load_val=None, init_params=None, slot_loss=None, validate=None,
                         scoring=scoring)


def test_validation_picks_a_step_count_of_the_grid_and_skips_step_sizes_that_diverged(
        tmp_path):
    # Validation is scored at step counts (0, 5, 50) of a 50-step budget: the pick is a
    # step count, not an index. Step size 1.0 has the best validation mean at 5 steps
    # but diverged there on one task: it is not eligible, so 0.1 at 50 steps is picked.
    grid = [0, 5, 50]
    ok = np.zeros((2, 51))
    test = np.tile(np.linspace(9, 1, 51), (2, 1))  # test curves: every step
    val01 = np.tile([9.0, 6.0, 4.0], (2, 1))  # validation curves: the grid's counts
    val10 = np.tile([9.0, 2.0, 8.0], (2, 1))
    bad = ok.copy()
    bad[0, 1:] = 1  # one task diverged from the first step on
    fam = _toy_family({0.1: (val01, test, ok), 1.0: (val10, test, bad)}, grid)
    entry = evaluate.Entry("toy", "toy", config.Config())
    out = evaluate.evaluate_entries(fam, [entry], data_dir="", demos=[1], progress=False,
                                    cache=str(tmp_path))
    # A rerun reuses each finished method's cell (here nothing could adapt again)...
    broken = dataclasses.replace(fam, scoring=dataclasses.replace(fam.scoring, adapt=None))
    again = evaluate.evaluate_entries(broken, [entry], data_dir="", demos=[1],
                                      progress=False, cache=str(tmp_path))
    assert again["methods"] == json.loads(json.dumps(out["methods"]))
    # ...unless it was made for other demos (or another run, config or seed).
    with pytest.raises(TypeError):
        evaluate.evaluate_entries(broken, [entry], data_dir="", demos=[2], progress=False,
                                  cache=str(tmp_path))
    per = out["methods"]["toy"]
    assert per["chosen_lr"]["1"] == 0.1 and per["chosen_steps"]["1"] == 50
    assert per["meta_val"]["1"]["1"]["diverged"] == 1
    assert per["splits"]["test"]["1"]["evd_test_hard"][0] == pytest.approx(test[0, 50])
    assert per["splits"]["test"]["1"]["diverged"] == 0
    # Where every step size diverged somewhere, all stay eligible (frozen scores are finite).
    assert evaluate._eligible({0.1: {"diverged": bad}, 1.0: {"diverged": bad}}) == [0.1, 1.0]
    assert evaluate._eligible({0.1: {"diverged": ok}, 1.0: {"diverged": bad}}) == [0.1]


def test_train_runs_tunes_the_outer_rate_at_the_first_seed_and_names_every_run(
        tmp_path, monkeypatch):
    calls = []

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress):
        calls.append((method, cfg.seed, cfg.outer_lr, cfg.spriteworld.d_tr, out))
        return {f"best_{methods.VAL_KEY}": 10.0 if cfg.outer_lr == 5e-4 else 7.0}

    monkeypatch.setattr(train, "train", fake_train)
    base = config.load("cpu")
    specs = methods.run_specs(base)
    assert [s.name for s in specs] == ["mandril_expert", "mandril_demos", "pretrain",
                                       "democond", "lstm"]
    runs = evaluate.train_runs(base, specs, [1, 2], data_dir="d", out=str(tmp_path))
    # Tuned at the config's first seed (0) even when the seeds asked for are 1 and 2.
    tuned = [c for c in calls if c[1] == 0]
    assert sorted((c[0], c[2]) for c in tuned) == [("democond", 5e-4), ("democond", 1.5e-3),
                                                   ("lstm", 5e-4), ("lstm", 1.5e-3)]
    tuning = json.loads((tmp_path / "tuning.json").read_text())
    assert tuning["democond"]["picked"] == 1.5e-3 and tuning["lstm"]["seed"] == 0
    assert [Path(r).name for r in runs[2]] == ["mandril_expert", "mandril_demos", "pretrain",
                                               "democond-lr0.0015", "lstm-lr0.0015"]
    by_run = {Path(c[4]).relative_to(tmp_path).as_posix(): c for c in calls}
    assert by_run["seed1/mandril_demos"][3] == "demos"
    assert by_run["seed1/mandril_expert"][3] == by_run["seed1/pretrain"][3] == "expert"
    assert by_run["seed2/lstm-lr0.0015"][1:3] == (2, 1.5e-3)
    # Which form the tables call "mandril" is the config's D_tr; no run depends on it.
    assert methods.headline_names(base) == {"mandril_expert": "mandril"}
    flipped = base.replace(spriteworld=dataclasses.replace(base.spriteworld, d_tr="demos"))
    assert [(s.name, s.overrides) for s in methods.run_specs(flipped)] == \
        [(s.name, s.overrides) for s in specs]


def test_a_rate_picked_at_the_grid_edge_extends_the_grid_on_validation_only(tmp_path):
    # EVD is lowest near lr = 0.1, below the grid [1, 3]: validation tries 1/3, then
    # 1/9 (two extensions, the limit) and picks 1/9; the test split is scored there only.
    from jmandril import family

    seen = []

    def adapt(method, cfg, params, data, *, num_demos, lr, score_steps=None, seed=0,
              split_index=0, test_only=False, resume=None):
        seen.append((lr, split_index))
        evd = 1.0 + abs(np.log10(lr) + 1.0)
        return {"evd_test_hard": np.tile([9.0, evd], (2, 1))}

    scoring = family.Scoring(
        val_split="val", test_splits=("test",), metrics=("evd_test_hard",),
        picks={"hard": "evd_test_hard"}, metric_kind={"evd_test_hard": "hard"},
        higher_is_better=False, baselines=("toy",), load=lambda *a: 2,
        max_demos=lambda d: 5, rates=lambda m, c: [1.0, 3.0], adapt=adapt,
        references=lambda *a: {}, groups=lambda d: {}, score_grid=lambda m, c: [0, 1],
        extend_edges=2)
    fam = family.Family(name="toy", methods=(), val_key="v", default_data="",
                        read_manifest=lambda d: {"seed": 0}, load_train_strata=None,
                        load_val=None, init_params=None, slot_loss=None, validate=None,
                        scoring=scoring)
    entry = evaluate.Entry("toy", "toy", config.Config())
    out = evaluate.evaluate_entries(fam, [entry], data_dir="", demos=[1], progress=False,
                                    cache=str(tmp_path))
    per = out["methods"]["toy"]
    third = 1.0 / evaluate.EDGE_FACTOR
    assert per["rates_validated"]["1"] == [third / evaluate.EDGE_FACTOR, third, 1.0, 3.0]
    assert per["chosen_lr"]["1"] == third / evaluate.EDGE_FACTOR
    assert per["rates_tried"] == [1.0, 3.0]  # the grid fixed in advance
    assert [lr for lr, split in seen if split >= 0] == [third / evaluate.EDGE_FACTOR]
    # The rule is part of the cached cell's key: without it the cell is not reused.
    assert json.loads((tmp_path / "toy.json").read_text())["key"]["edge_rule"] == {
        "extend": 2, "factor": evaluate.EDGE_FACTOR}
    # With the rule off, the grid alone: 1 is picked.
    plain = dataclasses.replace(fam, scoring=dataclasses.replace(scoring, extend_edges=0))
    assert evaluate.evaluate_entries(plain, [entry], data_dir="", demos=[1], progress=False)[
        "methods"]["toy"]["chosen_lr"]["1"] == 1.0


def test_an_evaluation_interrupted_within_a_method_resumes_where_it_stopped(tmp_path):
    # Each validation step size and each test split is kept as it finishes: a run killed
    # after the first step size recomputes nothing of it, and ends with the same cell as
    # an uninterrupted run; the pieces go once the method's cell is written.
    grid = [0, 5, 50]
    test = np.tile(np.linspace(9, 1, 51), (2, 1)).astype(np.float32)
    ok = np.zeros((2, 51))
    fam = _toy_family({0.1: (np.tile([9.0, 6.0, 4.0], (2, 1)), test, ok),
                       1.0: (np.tile([9.0, 2.0, 8.0], (2, 1)), test, ok)}, grid)
    entry = evaluate.Entry("toy", "toy", config.Config())
    whole = evaluate.evaluate_entries(fam, [entry], data_dir="", demos=[1], progress=False)
    calls = []

    def adapt(*args, lr, **kw):
        calls.append((lr, kw["split_index"]))
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed while validating the second step size
        return fam.scoring.adapt(*args, lr=lr, **kw)

    killed = dataclasses.replace(fam, scoring=dataclasses.replace(fam.scoring, adapt=adapt))
    with pytest.raises(KeyboardInterrupt):
        evaluate.evaluate_entries(killed, [entry], data_dir="", demos=[1], progress=False,
                                  cache=str(tmp_path))
    assert [p.name for p in tmp_path.iterdir()] == ["toy.val-1-0.1.json"]
    again = evaluate.evaluate_entries(killed, [entry], data_dir="", demos=[1], progress=False,
                                      cache=str(tmp_path))
    assert calls[2:] == [(1.0, -1), (1.0, 0)]  # 0.1 kept; then the picked 1.0 on test
    assert json.loads(json.dumps(again["methods"])) == json.loads(json.dumps(whole["methods"]))
    assert [p.name for p in tmp_path.iterdir()] == ["toy.json"]
    # A kept piece comes back with its dtypes: float32 scores resume as float32.
    value = {"x": np.float32([1 / 3, 2.5]), "d": np.array([True, False])}
    args = ([tmp_path / "m.json"], "p", {"run": None, "method": "m", "config": {}}, 0, [1], 0)
    evaluate._piece(*args, lambda: value)
    back = evaluate._piece(*args, lambda: 1 / 0)  # not recomputed
    assert {k: v.dtype for k, v in back.items()} == {"x": np.float32, "d": np.bool_}
    np.testing.assert_array_equal(back["x"], value["x"])


def test_an_evaluation_completes_entry_by_entry_on_different_machines(tmp_path):
    # Machine 1 evaluates one baseline and keeps it; machine 2 (a fresh cache, the same
    # kept parts) evaluates both: the kept one is read back, not recomputed.
    grid = [0, 5, 50]
    test = np.tile(np.linspace(9, 1, 51), (2, 1))
    fam = _toy_family({0.1: (np.tile([9.0, 6.0, 4.0], (2, 1)), test, np.zeros((2, 51)))},
                      grid)
    calls, plain = [], fam.scoring.adapt

    def adapt(method, *args, **kw):
        calls.append(method)
        return plain(method, *args, **kw)

    fam = dataclasses.replace(fam, scoring=dataclasses.replace(
        fam.scoring, adapt=adapt, baselines=("a", "b")))
    a, b = (evaluate.Entry(n, n, config.Config()) for n in ("a", "b"))
    far = tmp_path / "kept"
    kw = dict(data_dir="", demos=[1], progress=False, kept_parts=str(far))
    first = evaluate.evaluate_entries(fam, [a], cache=str(tmp_path / "m1"), **kw)
    assert calls == ["a", "a"] and sorted(p.name for p in far.iterdir()) == ["a.json"]
    calls.clear()
    both = evaluate.evaluate_entries(fam, [a, b], cache=str(tmp_path / "m2"), **kw)
    assert calls == ["b", "b"]  # a's validation and test come from the kept part
    assert both["methods"]["a"] == json.loads(json.dumps(first["methods"]["a"]))
    assert both["methods"]["a"]["code_version"] == evaluate._code_version()
    assert sorted(p.name for p in far.iterdir()) == ["a.json", "b.json"]
    # A part made with another key (here another seed) is not reused; a damaged one is
    # refused in one line.
    calls.clear()
    evaluate.evaluate_entries(fam, [a], seed=3, cache=str(tmp_path / "m3"), **kw)
    assert calls == ["a", "a"]
    # A run entered for its kept part alone, where none matches: one line.
    gone = evaluate.Entry("m", "mandril", config.Config(), run="elsewhere/m")
    with pytest.raises(ValueError, match=r"does not hold m's evaluation as this one would "
                                         r"make it .*; remove it to train and evaluate m"):
        evaluate.evaluate_entries(fam, [gone], cache=str(tmp_path / "m7"), **kw)
    (far / "b.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"b.json is not readable JSON; remove it"):
        evaluate.evaluate_entries(fam, [b], cache=str(tmp_path / "m4"), **kw)
    # Within a method too: b killed after its validation on one machine resumes from
    # there on another, and the pieces go once b is whole.
    (far / "b.json").unlink()
    calls.clear()

    def killed_adapt(method, *args, split_index, **kw):
        calls.append(method)
        if split_index >= 0:
            raise KeyboardInterrupt  # killed when the test split began
        return plain(method, *args, split_index=split_index, **kw)

    killed = dataclasses.replace(fam, scoring=dataclasses.replace(fam.scoring,
                                                                  adapt=killed_adapt))
    with pytest.raises(KeyboardInterrupt):
        evaluate.evaluate_entries(killed, [b], cache=str(tmp_path / "m5"), **kw)
    assert sorted(p.name for p in far.iterdir()) == ["a.json", "b.val-1-0.1.json"]
    calls.clear()
    again = evaluate.evaluate_entries(fam, [b], cache=str(tmp_path / "m6"), **kw)
    assert calls == ["b"]  # the test split alone
    assert again["methods"]["b"]["splits"] == both["methods"]["b"]["splits"]
    assert sorted(p.name for p in far.iterdir()) == ["a.json", "b.json"]


def test_only_some_methods_of_a_seed_are_evaluated_and_kept_until_it_is_whole(
        tmp_path, monkeypatch):
    trained, calls = [], []

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress):
        trained.append(Path(out).name)
        return {f"best_{methods.VAL_KEY}": 7.0}

    def fake_evaluate(runs, *, seed, only=None, kept_parts=None, unloaded=None, **kw):
        calls.append((seed, only, kept_parts))
        if seed == 1:
            cfg1 = config.load("cpu").replace(seed=1)
            assert runs == ["elsewhere/m"] and list(unloaded) == ["elsewhere/m"]
            assert unloaded["elsewhere/m"][0] == "mandril"
            assert unloaded["elsewhere/m"][1].to_json() == cfg1.to_json()
        Path(kept_parts).mkdir(parents=True, exist_ok=True)
        (Path(kept_parts) / "x.json").write_text("{}")
        return {**_fake_results(seed, shift=1.0), "runs": runs}

    monkeypatch.setattr(train, "train", fake_train)
    monkeypatch.setattr(evaluate, "evaluate_runs", fake_evaluate)
    keep = tmp_path / "keep"
    specs = [evaluate.RunSpec("mandril_expert", "mandril")]
    kw = dict(data_dir="d", specs=specs, demos=[1, 2], keep=str(keep), progress=False)
    # The baselines alone need no training; nothing is whole, so nothing is returned.
    got = evaluate.reproduce("cpu", out=str(tmp_path / "a"), seeds=[0], only=["scratch"],
                             **kw)
    assert got == [] and trained == []
    assert calls == [(0, ["scratch"], str(keep / "seed0-parts"))]
    assert not (keep / "seed0.json").exists()
    # Elsewhere, the whole seed: its parts are read, and dropped once seed0.json is in.
    got = evaluate.reproduce("cpu", out=str(tmp_path / "b"), seeds=[0], **kw)
    assert [r["seed"] for r in got] == [0] and trained == ["mandril_expert"]
    assert calls[1] == (0, None, str(keep / "seed0-parts"))
    assert (keep / "seed0.json").is_file() and not (keep / "seed0-parts").exists()
    with pytest.raises(ValueError, match=r"only: no run or baseline named \['bcx'\]; "
                                         r"choose from mandril_expert, scratch"):
        evaluate.reproduce("cpu", out=str(tmp_path / "c"), seeds=[1], only=["bcx"], **kw)
    # A run whose evaluation is kept whole is not trained again: it is entered by its
    # kept run and config, and the evaluation reads its part.
    cfg = config.load("cpu").replace(seed=1)
    (keep / "seed1-parts").mkdir()
    (keep / "seed1-parts" / "mandril_expert.json").write_text(json.dumps(
        {"key": {}, "per": {"run": "elsewhere/m", "method": "mandril",
                            "config": cfg.to_json()}}))
    trained.clear()
    evaluate.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    assert trained == [] and calls[-1][0] == 1
    (keep / "seed1.json").unlink()
    (keep / "seed1-parts").mkdir()
    (keep / "seed1-parts" / "mandril_expert.json").write_text("{}")
    with pytest.raises(ValueError, match="mandril_expert.json is not a kept evaluation"):
        evaluate.reproduce("cpu", out=str(tmp_path / "e"), seeds=[1], **kw)


def test_kept_seeds_complete_the_experiment_in_parts(tmp_path, monkeypatch):
    trained, evaluated = [], []

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress):
        trained.append((cfg.seed, Path(out).name))
        return {f"best_{methods.VAL_KEY}": 10.0 if cfg.outer_lr == 5e-4 else 7.0}

    def fake_evaluate(runs, *, seed, **kw):
        evaluated.append(seed)
        return {**_fake_results(seed, shift=1.0), "runs": runs}

    monkeypatch.setattr(train, "train", fake_train)
    monkeypatch.setattr(evaluate, "evaluate_runs", fake_evaluate)
    base = config.load("cpu")
    specs = methods.run_specs(base)
    keep = tmp_path / "keep"
    kw = dict(data_dir="d", specs=specs, demos=[1, 2], keep=str(keep), progress=False)
    # Part 1, on one machine: seed 0 (with the tuning runs) is kept.
    got = evaluate.reproduce("cpu", out=str(tmp_path / "a"), seeds=[0], **kw)
    assert [r["seed"] for r in got] == [0] and evaluated == [0]
    assert {s for s, _ in trained} == {0} and len(set(trained)) == 7  # + 2 unpicked rates
    assert json.loads((keep / "tuning.json").read_text())["lstm"]["picked"] == 1.5e-3
    assert json.loads((keep / "seed0.json").read_text())["protocol"]["demos"] == [1, 2]
    # Part 2, elsewhere (a fresh OUT): seed 1 takes the kept picks, seed 0 is reused,
    # and the seeds returned (pooled) are both.
    trained.clear()
    got = evaluate.reproduce("cpu", out=str(tmp_path / "b"), seeds=[1], **kw)
    assert [r["seed"] for r in got] == [0, 1] and evaluated == [0, 1]
    assert trained == [(1, "mandril_expert"), (1, "mandril_demos"), (1, "pretrain"),
                       (1, "democond-lr0.0015"), (1, "lstm-lr0.0015")]
    pooled = evaluate.pool_seeds(got)
    assert pooled["seeds"] == [0, 1]
    # Asking for a kept seed again recomputes nothing.
    trained.clear()
    evaluate.reproduce("cpu", out=str(tmp_path / "c"), seeds=[0, 1], **kw)
    assert trained == [] and evaluated == [0, 1]
    # Kept results made otherwise are refused in one line, before any work.
    with pytest.raises(ValueError, match=r"seed0.json was made with another protocol "
                                         r"\(demos differ\)"):
        evaluate.reproduce("cpu", out=str(tmp_path / "d"), seeds=[0], **{**kw, "demos": [1]})
    # A key added to the config since a seed was kept, at its default, changes nothing;
    # a kept seed made with another value of a key is refused, the key named.
    kept0 = json.loads((keep / "seed0.json").read_text())
    del kept0["protocol"]["config"]["spriteworld"]["lstm_hidden"]
    del kept0["protocol"]["config"]["l2"]
    del kept0["protocol"]["config"]["tune_inner_lrs"]  # a list-valued key, default []
    (keep / "seed0.json").write_text(json.dumps(kept0))
    evaluated.clear()
    evaluate.reproduce("cpu", out=str(tmp_path / "c"), seeds=[0], **kw)
    assert evaluated == [] and trained == []  # reused, not recomputed
    kept0["protocol"]["config"]["inner_lr"] = 0.5
    (keep / "seed0.json").write_text(json.dumps(kept0))
    with pytest.raises(ValueError, match=r"another protocol \(config.inner_lr differ\)"):
        evaluate.reproduce("cpu", out=str(tmp_path / "d"), seeds=[0], **kw)
    kept0["protocol"]["config"]["inner_lr"] = base.inner_lr
    (keep / "seed0.json").write_text(json.dumps(kept0))
    (keep / "seed1.json").write_text("{not json")
    with pytest.raises(ValueError, match="seed1.json is not a kept seed's results"):
        evaluate.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    tuning = json.loads((keep / "tuning.json").read_text())
    tuning["lstm"]["picked"] = 0.1
    (keep / "tuning.json").write_text(json.dumps(tuning))
    (keep / "seed1.json").unlink()
    with pytest.raises(ValueError, match="holds no pick of 'lstm'"):
        evaluate.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    assert trained == []
    # Damaged files are refused in one line too: the tuning, a seed's saved evaluation.
    (keep / "tuning.json").write_text("{not json")
    with pytest.raises(ValueError, match="tuning.json is not readable JSON; remove it to "
                                         "tune again"):
        evaluate.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    (keep / "tuning.json").write_text(json.dumps({**tuning, "lstm": {
        **tuning["lstm"], "picked": 1.5e-3}}))
    saved = tmp_path / "f" / "seed1" / "eval" / "results.json"
    saved.parent.mkdir(parents=True)
    saved.write_text("[1, 2")
    with pytest.raises(ValueError, match="results.json is not readable JSON; remove it to "
                                         "evaluate that seed again"):
        evaluate.reproduce("cpu", out=str(tmp_path / "f"), seeds=[1], **kw)


def test_a_partial_page_says_which_seeds_are_still_out(tmp_path):
    pooled = evaluate.pool_seeds([_fake_results(0, shift=2.0)],
                                 rename={"mandril_expert": "mandril"})
    pooled["seeds_planned"] = [0, 1, 2]
    (tmp_path / "results.json").write_text(json.dumps(pooled))
    report.write_page(tmp_path / "results.json", tmp_path / "page.md", "make reproduce")
    text = (tmp_path / "page.md").read_text()
    assert "**Partial: training seed(s) [0] of the pre-registered [0, 1, 2] are in; " \
        "[1, 2] still to run.**" in text
    headline = json.loads((tmp_path / "page.json").read_text())
    assert headline["seeds"] == [0] and headline["seeds_planned"] == [0, 1, 2]
    pooled["seeds_planned"] = [0]
    (tmp_path / "results.json").write_text(json.dumps(pooled))
    report.write_page(tmp_path / "results.json", tmp_path / "page.md", "make reproduce")
    assert "Partial" not in (tmp_path / "page.md").read_text()
    # Seeds from other code versions or machines: the page names each seed's.
    other = _fake_results(1, shift=2.0)
    other.update(code_version="y", measured={"date": "2026-01-02", "machine": "other"})
    pooled = evaluate.pool_seeds([_fake_results(0, shift=2.0), other],
                                 rename={"mandril_expert": "mandril"})
    (tmp_path / "results.json").write_text(json.dumps(pooled))
    report.write_page(tmp_path / "results.json", tmp_path / "page.md", "make reproduce")
    text = (tmp_path / "page.md").read_text()
    assert "seed 0: 2026-01-01 on 2-core test; jmandril x; seed 1: 2026-01-02 on other; " \
        "jmandril y" in text


def test_slots_draw_their_demo_counts_from_each_methods_range(data_dir):
    split = methods.to_device(sw.load_split(data_dir, "meta_train"))
    mdp = sw.spriteworld_mdp()
    sample = jax.jit(methods.sample_slot, static_argnums=(2, 3))
    cfg = _cfg(d_tr="demos", train_demos=1, train_demos_max=5, cond_demos=(1, 20))
    seen = {"mandril": set(), "democond": set()}
    for seed in range(40):
        for method, high in (("mandril", 5), ("democond", 20)):
            task, states, weights = sample(jax.random.key(seed), split, cfg, method)
            n = int((weights > 0).sum())
            assert 1 <= n <= min(high, split.num_demos // 2)
            np.testing.assert_allclose(weights[:n], 1.0 / n, rtol=1e-6)
            seen[method].add(n)
            if method == "mandril":  # D_tr is exactly the first n drawn demos
                kept = maml.demo_target(mdp, None, states[:n])
                np.testing.assert_allclose(task.train.counts, kept.counts, atol=1e-6)
                np.testing.assert_allclose(task.train.start, kept.start, atol=1e-7)
    half = split.num_demos // 2  # the test data's demos cap both ranges
    assert seen["mandril"] == set(range(1, min(5, half) + 1))  # the ranges are used
    assert len(seen["democond"]) >= min(8, half)


def test_the_bars_are_read_off_the_results():
    per_seed = [_fake_results(s, shift=2.0) for s in (0, 1)]
    pooled = evaluate.pool_seeds(per_seed, rename={"mandril_expert": "mandril"})
    lines = report.bars(pooled)
    assert lines[0].startswith(("[met] test_new_positions, 1 demo: MandRIL",
                                "[missed] test_new_positions, 1 demo: MandRIL"))
    # Make MandRIL far better than everything at every count: the first bars are met.
    for cells in pooled["methods"]["mandril"]["splits"].values():
        for cell in cells.values():
            for m in methods.METRICS:
                cell[f"tasks_{m}"] = (np.asarray(cell[f"tasks_{m}"]) * 0).tolist()
                cell[m] = [0.0, 0.0]
    lines = report.bars(pooled)
    assert all(line.startswith("[met]") for line in lines[:4]), lines[:4]
    assert any("every test-environment cell is finite" in line for line in lines)
    catch = [line for line in lines if "scratch trails MandRIL" in line]
    assert catch[0].startswith("[missed]")  # far behind at the most demos
    # Scratch within noise of MandRIL at the most demos (paired CI holds 0): caught up.
    for cells in pooled["methods"]["scratch"]["splits"].values():
        tasks = np.asarray(cells["2"]["tasks_evd_test_hard"])
        noise = np.where(np.arange(tasks.shape[-1]) % 2, -0.1, 0.2) * np.ones_like(tasks)
        cells["2"]["tasks_evd_test_hard"] = noise.tolist()
        cells["2"]["evd_test_hard"] = [float(noise.mean()), 0.1]
    catch = [line for line in report.bars(pooled) if "scratch trails MandRIL" in line]
    assert catch[0].startswith("[met]") and "paired CI" in catch[0], catch
    pooled["methods"]["scratch"]["splits"]["test_new_sprites"]["2"]["evd_test_hard"][0] = \
        float("nan")
    assert any(line.startswith("[missed] every test-environment cell is finite")
               for line in report.bars(pooled))


def test_figures_name_their_seeds_dates_and_machines_and_show_the_headline_prior(
        tmp_path, footers):
    two = {"seeds": [0, 1], "measured_per_seed": [
        {"date": "2026-12-18", "machine": "2-core CPU", "cpu": "EPYC"},
        {"date": "2026-12-21", "machine": "2-core CPU", "cpu": "EPYC"}]}
    assert report.footer(two) == ("jmandril; training seeds 0, 1; measured 2026-12-18, "
                                  "2026-12-21 on 2-core CPU, CPU EPYC")
    assert report.footer([{"seed": 2, "measured": {}}]) == (
        "jmandril; training seed 2; measured (date not recorded) on (machine not recorded)")
    assert report.footer({"measured": {"date": "2026-12-21"}}).startswith(
        "jmandril; measured 2026-12-21 on")  # no seeds recorded: none named
    # The prior line is the headline run's ("mandril"), whatever order the runs come in.
    per_seed = [_fake_results(s, shift=2.0) for s in (0, 1)]
    pooled = evaluate.pool_seeds(per_seed, rename={"mandril_expert": "mandril"})
    variant = json.loads(json.dumps(pooled["methods"]["mandril"]))
    for cells in variant["splits"].values():
        for cell in cells.values():
            cell["prior_evd_test_hard"] = [99.0, 0.0]
    pooled["methods"] = {"mandril_demos": variant, **pooled["methods"]}
    split = next(iter(pooled["methods"]["mandril"]["splits"]))
    assert report._prior(pooled, split, "test") == pytest.approx(10.0)
    # The footer reaches the picture: save_png is given it.
    report.plot(pooled, str(tmp_path / "evd.png"))
    assert footers == [report.footer(pooled)] and "training seeds 0, 1" in footers[0]
    assert (tmp_path / "evd.png").stat().st_size > 0


@pytest.mark.slow
def test_the_spriteworld_reproduce_command_trains_every_seed_pools_and_resumes(
        data_dir, tmp_path, capsys):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "experiments" / "spriteworld" / "reproduce.py"
    spec = importlib.util.spec_from_file_location("sw_reproduce", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "repro"
    sets = ["meta_steps=2", "batch_size=4", "val_tasks=2", "eval_every=2", "checkpoint_every=2",
            "adapt_steps=1", "scratch_steps=2", "scratch_score_steps=[0,1,2]", "task_chunk=2",
            "adapt_lrs=[0.001]", "scratch_lrs=[0.01]", "spriteworld.widths=[4,4,4,4]",
            "spriteworld.cond_demos=[1,2]", "spriteworld.lstm_hidden=4",
            "spriteworld.lstm_embedding=4", "spriteworld.cond_embedding=4"]
    argv = ["--data", str(data_dir), "--out", str(out), "--seeds", "0,1", "--demos", "1,2",
            "--keep", str(tmp_path / "keep"), "--page", str(tmp_path / "page.md")]
    argv += [x for item in sets for x in ("--set", item)]
    assert mod.main(argv) == 0
    assert sorted(p.name for p in (tmp_path / "keep").iterdir()) == [
        "seed0.json", "seed1.json", "tuning.json"]
    assert "[2] still to run" in (tmp_path / "page.md").read_text()  # the config has 0, 1, 2
    printed = capsys.readouterr().out
    assert "reproduce took" in printed and "the default is" in printed
    pooled = json.loads((out / "eval-all" / "results.json").read_text())
    assert pooled["seeds"] == [0, 1]
    assert set(pooled["methods"]) == {"mandril", "mandril_demos", "pretrain", "democond",
                                      "lstm", "scratch"}
    cell = pooled["methods"]["scratch"]["splits"]["test_new_positions"]["2"]
    assert len(cell["per_seed_evd_test_hard"]) == 2 and len(cell["tasks_evd_test_hard"]) == 2
    assert json.loads((out / "tuning.json").read_text())["lstm"]["seed"] == 0
    assert (out / "seed1" / "democond-lr0.0015").is_dir() != \
        (out / "seed1" / "democond-lr0.0005").is_dir()  # only the picked rate at seed 1
    for name in ("evd_test_env.png", "rewards.png"):
        assert (out / "eval-all" / name).stat().st_size > 0
    # A rerun reuses every run and every seed's evaluation, and gives the same pool.
    assert mod.main(argv) == 0
    rerun = capsys.readouterr().out
    assert not any(line.startswith("training ") for line in rerun.splitlines())  # none
    assert json.loads((out / "eval-all" / "results.json").read_text())["methods"] == \
        pooled["methods"]


def test_output_paths_are_checked_before_any_work(tmp_path, capsys):
    from jmandril import cli

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    before = sorted(tmp_path.rglob("*"))
    cases = {
        ("train", "--method", "mandril", "--data", "nowhere", "--out", str(a_file)):
            f"--out {a_file} is a file; give a directory.",
        ("show", "sprites", "--out", str(tmp_path)):
            f"--out {tmp_path} is a directory; give a file's path",
        ("show", "sprites", "--out", str(a_file / "x.png")):
            f"lies under {a_file}, which is a file.",
        ("evaluate", "run", "--data", "nowhere", "--out", str(a_file / "deep" / "eval")):
            f"lies under {a_file}, which is a file.",
        ("table", str(tmp_path), "--page", str(tmp_path)): "--page",
    }
    for argv, message in cases.items():
        assert cli.main(list(argv)) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and err.count("\n") == 1, err
    assert sorted(tmp_path.rglob("*")) == before  # nothing written


def _bad_values(tp) -> list:
    """Values of the wrong type for a config field of type `tp` (every one must be
    refused), from a small hand-rolled generator: the corpus of type errors."""
    import typing

    if typing.get_origin(tp) is tuple:
        return [3, "x", ["x"], [True], {"a": 1}]
    return {int: ["x", 1.5, True, [1], None], float: ["x", True, [0.1], None],
            bool: ["no", 1, 0.0, None], str: [3, True, ["x"], None]}[tp]


def test_every_config_key_refuses_values_of_the_wrong_type_in_one_line(tmp_path, capsys):
    import typing

    from jmandril import cli

    cases = []
    for cls, prefix in ((config.Config, ""), (config.SpriteWorldConfig, "spriteworld."),
                        (config.HousesConfig, "houses.")):
        for name, tp in typing.get_type_hints(cls).items():
            if dataclasses.is_dataclass(tp):
                continue
            cases += [(prefix + name, bad) for bad in _bad_values(tp)]
    # And values of the right type out of range, per key that has a range.
    cases += [("batch_size", 0), ("meta_steps", -1), ("outer_lr", 0.0), ("inner_lr", 1e999),
              ("l2", -0.1), ("clip_norm", float("nan")), ("task_chunk", 3), ("env", "gym"),
              ("task_map", "pmap"), ("seeds", [0, 0]), ("seeds", [-1]),
              ("scratch_score_steps", [0, 999]), ("adapt_lrs", [0.1, -0.1]),
              ("spriteworld.widths", [4, 4, 0, 4]), ("spriteworld.d_tr", "all"),
              ("spriteworld.cond_demos", [0, 3]), ("spriteworld.train_demos_max", -1),
              ("houses.momentum", 1.0), ("houses.bc_lr", 0.0), ("seed", -1)]
    assert len(cases) > 150
    out = tmp_path / "run"
    for key, bad in cases:
        value = json.dumps(bad) if bad is not None else "null"
        name = "houses_cpu" if key.startswith("houses.") else "cpu"
        code = cli.main(["train", "--method", "mandril", "--config", name, "--data",
                         str(tmp_path), "--out", str(out), "--set", f"{key}={value}"])
        err = capsys.readouterr().err
        assert code == 2, (key, bad)
        assert err.count("\n") == 1 and "Traceback" not in err, (key, bad, err)
        assert key.split(".")[-1] in err, (key, bad, err)  # the message names the key
        assert not out.exists(), (key, bad)


def test_bad_command_line_values_get_one_line_and_exit_status_2(data_dir, tmp_path):
    import subprocess
    import sys

    # In a subprocess: argparse's own refusals exit the interpreter.
    d = str(data_dir)
    png = str(tmp_path / "x.png")
    cases = {
        ("show", "spriteworld", d, "--out", png, "--tasks", "0"): "--tasks: must be an int >= 1",
        ("show", "spriteworld", d, "--out", png, "--tasks", "999"): "--tasks must lie in [1, 4]",
        ("show", "spriteworld", d, "--out", png, "--tasks", "x"): "got 'x'",
        ("data", "spriteworld", "--out", str(tmp_path / "d"), "--seed", "-1"):
            "--seed: must be an int >= 0",
        ("data", "spriteworld", "--out", str(tmp_path / "d"), "--demos", "0"):
            "--demos: must be an int >= 1",
        ("bench", "meta-step", "--tasks", "0"): "--tasks: must be an int >= 1",
        ("bench", "meta-step", "--widths", "64,64,32"):
            "--widths: takes four comma-separated ints >= 1, got '64,64,32'",
        ("bench", "planner", "--chunk", "0"): "--chunk: must be an int >= 1",
        ("bench", "floor", "--size", "8"): "--size: must be an int >= 64",
        ("bench", "floor", "--config", "houses_cpu"): "bench floor times SpriteWorld's pieces",
        ("train", "--method", "mandril"): "required: --out",
        ("train", "--method", "bc", "--out", str(tmp_path / "r")): "invalid choice",
        ("evaluate", "r", "--data", d, "--demos", "1,x", "--out", str(tmp_path / "e")):
            "--demos takes comma-separated counts",
        ("nonsense",): "invalid choice",
    }
    for argv, message in cases.items():
        proc = subprocess.run([sys.executable, "-m", "jmandril.cli", *argv],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, (argv, proc.stderr)
        assert message in proc.stderr and proc.stderr.count("\n") == 1, (argv, proc.stderr)
        assert "Traceback" not in proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


def _v2_family(adapt):
    from jmandril import family

    scoring = family.Scoring(
        val_split="val", test_splits=("test",), metrics=("evd_test_hard",),
        picks={"hard": "evd_test_hard"}, metric_kind={"evd_test_hard": "hard"},
        higher_is_better=False, baselines=("toy",), load=lambda *a: 2,
        max_demos=lambda d: 5, rates=lambda m, c: list(c.adapt_lrs), adapt=adapt,
        references=lambda *a: {}, groups=lambda d: {})
    return family.Family(name="toy", methods=(), val_key="v", default_data="",
                         read_manifest=lambda d: {"seed": 0}, load_train_strata=None,
                         load_val=None, init_params=None, slot_loss=None, validate=None,
                         scoring=scoring)


def test_protocol_v2_keeps_a_rate_where_a_task_diverged_and_extends_rates_and_steps():
    # EVD falls with every step, fastest at lr 0.01 (the top of the grid); at 0.01 one
    # task of two diverged. v1 drops 0.01 and stops at the grid's 20 steps; v2 keeps it,
    # validates the next half-decade rate (0.03, slower: 0.01 is then interior) and
    # doubles the cap twice, the limit, with the pick still at the cap.
    seen = []

    def adapt(method, cfg, params, data, *, num_demos, lr, score_steps=None, seed=0,
              split_index=0, test_only=False, resume=None):
        seen.append((lr, cfg.adapt_steps, split_index))
        if split_index < 0 and not cfg.step_extensions:
            assert resume is None  # no cap can double (v1): no states kept
        elif split_index < 0:  # one state dict per step size, handed on to each doubling
            assert resume.setdefault("lr", lr) == lr
            resume.setdefault("caps", []).append(cfg.adapt_steps)
            assert resume["caps"] == [20, 40, 80][:len(resume["caps"])]
        t = np.arange(cfg.adapt_steps + 1)
        speed = {1e-3: 0.01, 3e-3: 0.02, 1e-2: 0.04, 3e-2: 0.03, 1e-1: 0.02}[round(lr, 6)]
        evd = np.tile(9.0 - speed * t, (2, 1))
        diverged = np.zeros_like(evd, bool)
        if lr == 1e-2:
            diverged[1, 5:] = True
        cols = t if score_steps is None else list(score_steps)
        return {"evd_test_hard": evd[:, cols], "diverged": diverged[:, cols]}

    fam = _v2_family(adapt)
    v1 = config.Config().replace(adapt_lrs=(1e-3, 3e-3, 1e-2), adapt_steps=20)
    per = evaluate.evaluate_entries(fam, [evaluate.Entry("toy", "toy", v1)], data_dir="",
                                    demos=[1], progress=False)["methods"]["toy"]
    assert (per["chosen_lr"]["1"], per["chosen_steps"]["1"]) == (3e-3, 20)
    assert per["picks"] == [{"demos": 1, "metric": "evd_test_hard", "lr": 3e-3, "steps": 20,
                             "lrs_tried": [1e-3, 3e-3, 1e-2], "steps_cap": 20,
                             "at_limit": False}]
    seen.clear()
    v2 = v1.replace(exclude_diverged=False, rate_extensions=2, step_extensions=2)
    per = evaluate.evaluate_entries(fam, [evaluate.Entry("toy", "toy", v2)], data_dir="",
                                    demos=[1], progress=False)["methods"]["toy"]
    assert (per["chosen_lr"]["1"], per["chosen_steps"]["1"]) == (1e-2, 80)
    assert per["rates_validated"]["1"] == [1e-3, 3e-3, 1e-2, 3e-2]
    assert per["picks"][0]["steps_cap"] == 80 and per["picks"][0]["at_limit"] is True
    # Validation saw caps 20, 40 and 80; the test split only the pick, at cap 80.
    assert sorted({cap for _, cap, split in seen if split < 0}) == [20, 40, 80]
    assert [(lr, cap) for lr, cap, split in seen if split >= 0] == [(1e-2, 80)]
    # The test cell counts the diverged task with its last finite score (rule 8).
    assert per["splits"]["test"]["1"]["diverged"] == 1


def test_patience_stops_a_run_once_its_best_validation_is_that_many_steps_old(
        data_dir, tmp_path, monkeypatch):
    scores = iter([5.0, 4.0, 4.5, 4.2, 4.1, 3.0, 2.0])
    fam = methods.FAMILY
    monkeypatch.setattr(train.family_lib, "get", lambda env: dataclasses.replace(
        fam, validate=lambda *a: next(scores)))
    cfg = _cfg(meta_steps=7, eval_every=1, checkpoint_every=1, patience=2)
    out = tmp_path / "run"
    summary = train.train("pretrain", cfg, data_dir=str(data_dir), out=str(out), progress=False)
    # Best (4.0) at step 2; steps 3 and 4 bring none: stopped at 4, the best kept.
    assert (summary["stopped_early"], summary["best_step"], summary["finished_step"]) == (4, 2, 4)
    assert summary[f"best_{methods.VAL_KEY}"] == 4.0
    rows = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert json.loads((out / "summary.json").read_text())["stopped_early"] == 4
    # Finished: resuming trains nothing more (the validation scores would run out).
    again = train.train("pretrain", cfg, data_dir=str(data_dir), out=str(out), resume=True,
                        progress=False)
    assert again["stopped_early"] == 4


def test_the_v2_validation_score_is_the_mean_over_its_demo_counts(data_dir):
    val = methods.load_val(str(data_dir), _cfg())
    params = methods.init_params("mandril", _cfg(), jax.random.key(0))
    one = {n: methods.validate("mandril", _cfg(train_demos=n), params, val) for n in (1, 2)}
    both = methods.validate("mandril", _cfg(val_demos=[1, 2]), params, val)
    assert both == pytest.approx((one[1] + one[2]) / 2, rel=1e-6)
    assert one[1] != one[2]  # the counts differ, so the mean is not one of them
    assert methods.val_demo_counts("lstm", _cfg(), 20) == [1, 20]  # v1: cond_demos' ends
    assert methods.val_demo_counts("lstm", _cfg(val_demos=[1, 5, 20]), 10) == [1, 5, 10]
    with pytest.raises(config.ConfigError, match="val_demos must be distinct ints >= 1"):
        _cfg(val_demos=[0, 5])


@pytest.mark.parametrize("method", ["democond_paper", "lstm_paper"])
def test_the_appendix_conditional_models_train_validate_and_score(data_dir, tmp_path, method):
    cfg = _cfg(meta_steps=2, eval_every=2, val_demos=[1, 2])
    summary = train.train(method, cfg, data_dir=str(data_dir), out=str(tmp_path / method),
                          progress=False)
    assert np.isfinite(summary[f"best_{methods.VAL_KEY}"])
    _, _, params = train.load_params(str(tmp_path / method), "best")
    val = methods.load_val(str(data_dir), cfg)
    scores = methods.adapt_and_score(method, cfg, params, val, num_demos=2, steps=0, lr=1e-3)
    chex_shape = {k: v.shape for k, v in scores.items() if k.startswith("evd")}
    assert set(chex_shape.values()) == {(val.num_tasks, 1)}  # scored once: no adaptation
    # reproduce trains them only where the config asks for the appendix's forms.
    assert method not in [s.name for s in methods.run_specs(cfg)]
    assert method in [s.name for s in methods.run_specs(_cfg(paper_conditional=True))]


def test_train_runs_trains_every_seed_with_the_v2_picks_and_reuses_the_first_seeds_run(
        tmp_path, monkeypatch):
    calls = []

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress):
        calls.append((Path(out).relative_to(tmp_path).as_posix(), cfg.seed, cfg.inner_lr,
                      cfg.inner_steps, cfg.outer_lr))
        return {f"best_{methods.VAL_KEY}": 1.0}

    monkeypatch.setattr(train, "train", fake_train)
    base = config.load("cpu_v2")
    specs = [s for s in methods.run_specs(base) if s.name.startswith("mandril")]
    picks = {"mandril_demos": {"picked": {"inner_lr": 3e-3, "inner_steps": 3, "outer_lr": 1.5e-3},
                               "run": str(tmp_path / "tune" / "r2-pick")}}
    evaluate.train_runs(base, specs, [0, 1], data_dir="d", out=str(tmp_path), picks=picks)
    assert calls == [("seed0/mandril_expert", 0, base.inner_lr, 1, base.outer_lr),
                     ("tune/r2-pick", 0, 3e-3, 3, 1.5e-3),  # the pick's own rung-2 run
                     ("seed1/mandril_expert", 1, base.inner_lr, 1, base.outer_lr),
                     ("seed1/mandril_demos", 1, 3e-3, 3, 1.5e-3)]
    # The v2 config tunes both MandRIL forms on one grid and every other run's outer rate.
    grids = methods.tuning_grids(base)
    assert grids["mandril_demos"] == grids["mandril_expert"] == {
        "inner_lr": (3e-4, 1e-3, 3e-3), "inner_steps": (1, 3), "outer_lr": (5e-4, 1.5e-3)}
    assert sorted(grids) == sorted(s.name for s in methods.run_specs(base))
    assert grids["lstm_paper"] == {"outer_lr": (1e-4, 3e-4, 1e-3, 3e-3)}
    assert methods.tuning_grids(config.load("cpu")) == {}  # v1 tunes nothing this way


def test_each_d_test_form_targets_what_it_names(data_dir):
    from jmandril.envs.spriteworld import dataset as sw_dataset

    stratum = methods.to_device(sw_dataset.load_split(str(data_dir), "meta_train"))
    key = jax.random.key(7)
    tasks = {form: methods.sample_slot(key, stratum, _cfg(d_test=form))[0].test
             for form in config.D_TEST}
    i = int(jax.random.randint(jax.random.split(key)[0], (), 0, stratum.num_tasks))
    # The paper's D_test: the other environment's own sampled demos, all of them.
    mdp = sw.task.spriteworld_mdp()
    demos = stratum.demo_states[i, 1]
    np.testing.assert_array_equal(tasks["other_env_demos"].inputs, stratum.image[i, 1])
    np.testing.assert_allclose(tasks["other_env_demos"].counts,
                               irl.demo_visitation_counts(mdp, demos), rtol=1e-6)
    np.testing.assert_allclose(tasks["other_env_demos"].counts.sum(), sw.task.HORIZON, rtol=1e-6)
    # The default: the other environment's exact expert visitations.
    np.testing.assert_array_equal(tasks["other_env"].counts, stratum.expert_counts[i, 1])
    np.testing.assert_array_equal(tasks["same_env"].inputs, stratum.image[i, 0])


def test_the_v2_headline_json_pairs_every_method_with_both_forms_and_keeps_picks_and_curves(
        tmp_path):
    per_seed = []
    for seed in (0, 1):
        res = _fake_results(seed, shift=2.0)
        demos_form = json.loads(json.dumps(res["methods"]["mandril_expert"]))
        res["methods"] = {"mandril_demos": demos_form, **res["methods"]}
        for name, form, score in (("mandril_expert", "expert", 3.0),
                                  ("mandril_demos", "demos", 2.0)):
            per = res["methods"][name]
            per["config"] = {"spriteworld": {"d_tr": form}}
            per["meta_val"] = {n: {"0.01": {"hard": [score, 1.0]}} for n in ("1", "2")}
            per["picks"] = [{"demos": 1, "metric": "evd_test_hard", "lr": 0.01, "steps": 4,
                             "lrs_tried": [0.003, 0.01, 0.03], "steps_cap": 20,
                             "at_limit": False}]
            per["training"] = {"steps": [250, 500], "loss": [9.0, 8.0], "val": [5.0, score]}
        per_seed.append(res)
    pooled = evaluate.pool_seeds(per_seed)
    head = report.headline(pooled)
    assert {c["method"] for c in head["cells"]} == {"mandril_demos", "mandril_expert",
                                                    "scratch", "democond"}
    assert head["headline_mandril"] == "mandril_demos"  # the lower meta-val score
    pairs = {(p["method"], p["against"]) for p in head["paired"]}
    assert {("scratch", "mandril_expert"), ("scratch", "mandril_demos"),
            ("democond", "mandril_demos")} <= pairs
    one = next(p for p in head["paired"] if (p["method"], p["against"], p["split"], p["demos"],
                                             p["metric"]) == ("scratch", "mandril_demos",
                                                              "test_new_sprites", 2,
                                                              "evd_test_hard"))
    diff = np.subtract(pooled["methods"]["scratch"]["splits"]["test_new_sprites"]["2"][
        "tasks_evd_test_hard"], pooled["methods"]["mandril_demos"]["splits"][
        "test_new_sprites"]["2"]["tasks_evd_test_hard"])
    assert one["diff_mean"] == pytest.approx(diff.mean())
    assert one["ci_low"] <= one["diff_mean"] <= one["ci_high"]
    assert [(p["method"], p["seed"]) for p in head["picks"]] == [
        ("mandril_demos", 0), ("mandril_demos", 1), ("mandril_expert", 0), ("mandril_expert", 1)]
    assert head["picks"][0]["lrs_tried"] == [0.003, 0.01, 0.03]
    curves = {(c["method"], c["seed"]): c for c in head["training"]}
    assert curves["mandril_expert", 1]["val"] == [5.0, 3.0]
    # The page pairs every method with both forms and reads the bars for each, the
    # headline form first.
    from jmandril.io import write_json

    write_json(tmp_path / "all" / "results.json", pooled)
    report.write_page(tmp_path / "all" / "results.json", tmp_path / "docs" / "sw.md", "CMD")
    page = (tmp_path / "docs" / "sw.md").read_text()
    assert page.count("method minus mandril_demos") == 1
    assert page.count("method minus mandril_expert") == 1
    assert page.index("method minus mandril_demos") < page.index("method minus mandril_expert")
    assert "### MandRIL, D_tr = sampled demos (the headline form, rule 9)" in page
    assert "### MandRIL, D_tr = expert visitations\n" in page
    assert "(no MandRIL run" not in page
    # v1's results (the headline form named "mandril") pair against it, as before.
    v1 = report.headline(evaluate.pool_seeds([_fake_results(0, 2.0)],
                                             rename={"mandril_expert": "mandril"}))
    assert {p["against"] for p in v1["paired"]} == {"mandril"}
    assert v1["headline_mandril"] == "mandril" and v1["picks"] == v1["training"] == []


def test_training_curves_are_read_from_a_runs_log(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 1, "loss": 4.0}\n{"step": 2, "loss": 2.0, "val_evd_test_hard": 9.0}\n'
        '{"step": 3, "loss": 1.0}\n{"step": 4, "loss": 3.0, "val_evd_test_hard": 7.0}\n'
        '{"step": 5, "lo')
    assert evaluate.training_curve(str(tmp_path)) == {"steps": [2, 4], "loss": [3.0, 2.0],
                                                      "val": [9.0, 7.0]}
    assert evaluate.training_curve(str(tmp_path / "elsewhere")) is None


def test_the_training_curves_figure_draws_every_kept_curve(tmp_path):
    pooled = evaluate.pool_seeds([_fake_results(0, 2.0)])
    assert report.plot_training(pooled, str(tmp_path / "none.png")) is False
    assert not (tmp_path / "none.png").exists()
    pooled["methods"]["mandril_expert"]["training"] = [
        {"seed": s, "steps": [250, 500], "loss": [9.0, 8.0], "val": [5.0, 4.0]} for s in (0, 1)]
    assert report.plot_training(pooled, str(tmp_path / "t.png")) is True
    assert (tmp_path / "t.png").stat().st_size > 10_000


def test_a_packed_run_resumes_on_another_machine_as_if_never_moved(data_dir, tmp_path):
    cfg = _cfg()
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "a" / "m"),
                progress=False)
    out = tmp_path / "b"
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(out / "seed0" / "m"),
                progress=False, stop_after=3)
    packed = evaluate.pack_runs(str(out), str(tmp_path / "carried"))
    assert [p.relative_to(tmp_path).as_posix() for p in packed] == [
        "carried/seed0/m.tar.gz"]
    shutil.rmtree(out)  # the other machine has the pack alone
    carry = evaluate.Carry(out, tmp_path / "carried")
    evaluate._train_one("mandril", cfg, out / "seed0" / "m", str(data_dir), "", False, carry)
    _, _, pa = train.load_params(str(tmp_path / "a" / "m"), "latest")
    _, _, pb = train.load_params(str(out / "seed0" / "m"), "latest")
    for x, y in zip(_leaves(pa), _leaves(pb), strict=True):
        np.testing.assert_array_equal(x, y)
    # Finished now: packed only when asked for finished runs too, and the unfinished
    # state packed before is replaced by the finished run.
    assert evaluate.pack_runs(str(out), str(tmp_path / "c")) == []
    assert not evaluate._packed_finished(packed[0])
    assert evaluate.pack_runs(str(out), str(tmp_path / "carried"), finished=True) == packed
    assert evaluate._packed_finished(packed[0])
    assert len(evaluate.pack_runs(str(out), str(tmp_path / "c"), finished=True)) == 1
    assert evaluate.pack_runs(str(out), str(tmp_path / "c"), finished=True) == []  # kept
    # A damaged or hostile pack is refused in one line, naming it.
    from jmandril.io import DataError, unpack_dir

    bad = tmp_path / "bad.tar.gz"
    bad.write_bytes(b"not a tar")
    with pytest.raises(DataError, match="bad.tar.gz is not a packed run"):
        unpack_dir(bad, tmp_path / "x")
    import tarfile

    evil = tmp_path / "evil.tar.gz"
    with tarfile.open(evil, "w:gz") as tar:
        tar.add(tmp_path / "bad.tar.gz", arcname="../escape")
    with pytest.raises(DataError, match="members outside the run"):
        unpack_dir(evil, tmp_path / "y")
    assert not (tmp_path / "escape").exists() and not (tmp_path / "y").exists()


def test_every_step_size_shares_one_compiled_adaptation(data_dir):
    cfg = _cfg()
    val = methods.load_val(str(data_dir), cfg)
    params = methods.init_params("mandril", cfg, jax.random.key(0))
    methods._compiled.cache_clear()
    a = methods.adapt_and_score("mandril", cfg, params, val, num_demos=1, steps=2, lr=1e-3)
    b = methods.adapt_and_score("mandril", cfg, params, val, num_demos=1, steps=2, lr=3e-2)
    assert methods._compiled.cache_info().currsize == 1  # the rate is an argument
    assert not np.array_equal(a["evd_test_hard"][:, 2:], b["evd_test_hard"][:, 2:]) or \
        not np.array_equal(a["evd_test_soft"][:, 2:], b["evd_test_soft"][:, 2:])
    np.testing.assert_array_equal(a["evd_test_hard"][:, 0], b["evd_test_hard"][:, 0])


def test_training_without_tensorboardx_logs_metrics_only(data_dir, tmp_path, monkeypatch,
                                                         capsys):
    import sys

    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # an import of it fails
    out = tmp_path / "run"
    train.train("pretrain", _cfg(meta_steps=1), data_dir=str(data_dir), out=str(out))
    assert "pip install 'jmandril[tb]'" in capsys.readouterr().out
    assert (out / "metrics.jsonl").is_file() and not (out / "tb").exists()
    from jmandril.io import require

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match=r"matplotlib is not installed; pip install "
                                          r"'jmandril\[plots\]' brings it"):
        plotting.pyplot()
    assert require("json", "none").dumps([1]) == "[1]"


def test_a_footer_names_the_runs_own_seed_and_never_none():
    assert plotting.measured_footer([None], [{"date": "2026-01-01"}]).startswith(
        "jmandril; measured 2026-01-01")
    entries = [evaluate.Entry("a", "mandril", _cfg(seed=3)),
               evaluate.Entry("scratch", "scratch", _cfg(seed=3))]
    assert evaluate._common_seed(entries, None) == 3
    assert evaluate._common_seed(entries, 5) == 5
    assert evaluate._common_seed(entries + [evaluate.Entry("b", "mandril", _cfg(seed=4))],
                                 None) is None


def test_every_option_with_a_default_shows_it_zero_included():
    import argparse
    import subprocess
    import sys

    from jmandril import cli

    proc = subprocess.run([sys.executable, "-m", "jmandril.cli", "data", "spriteworld",
                           "--help"], capture_output=True, text=True, timeout=60)
    text = " ".join(proc.stdout.split())
    assert "the data set's seed (default: 0)" in text
    assert "meta-train tasks (default: 1000)" in text
    proc = subprocess.run([sys.executable, "-m", "jmandril.cli", "train", "--help"],
                          capture_output=True, text=True, timeout=60)
    assert "TensorBoard logs in OUT/tb (`tensorboard --logdir OUT/tb`" in " ".join(
        proc.stdout.split())
    fmt = cli._HELP("x")
    zero = argparse.Action(["--n"], "n", default=0, help="a count")
    assert fmt._get_help_string(zero) == "a count (default: 0)"
    flag = argparse.Action(["--f"], "f", default=False, help="a flag")
    assert fmt._get_help_string(flag) == "a flag"


def test_train_ends_with_a_readable_summary_that_says_how_to_go_on():
    from jmandril import cli

    text = cli.train_summary_text(
        {"method": "mandril", "steps": 4500, "finished_step": 2000, "stopped_early": 2000,
         "best_step": 1000, "best_val_evd_test_hard": 6.25, "seconds": 812.4},
        "runs/m", "data/spriteworld")
    assert text.splitlines() == [
        "trained mandril for 2000 of 4500 steps, stopped early at step 2000 (patience) on "
        "1 device in 812 s.",
        "best checkpoint: step 1000, val_evd_test_hard 6.250 (lower is better)",
        "run: runs/m  (metrics.jsonl; TensorBoard: tensorboard --logdir runs/m/tb)",
        "evaluate it: jmandril evaluate runs/m --data data/spriteworld --out runs/m-eval"]
    assert "{" not in text  # not a dict's repr
