"""Training runs (`jmandril.train`): checkpoints, logs, resumes, stops, the losses' targets."""

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmandril import config, evaluate, irl, maml, plotting, train
from jmandril.envs import spriteworld as sw
from jmandril.envs.spriteworld import methods
from spriteworld_helpers import leaves, tiny_cfg


@pytest.mark.parametrize("method", ["mandril", "pretrain", "democond", "lstm"])
def test_every_method_trains_checkpoints_and_logs(method, data_dir, tmp_path):
    out = tmp_path / method
    summary = train.train(method, tiny_cfg(meta_steps=3), data_dir=str(data_dir), out=str(out),
                          progress=False)
    assert summary["finished_step"] == 3
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3]
    assert "val_evd_test_hard" in rows[-1] and np.isfinite(rows[-1]["val_evd_test_hard"])
    assert list((out / "tb").iterdir())
    m, cfg, params = train.load_params(str(out), "best")
    assert m == method and cfg.spriteworld.widths == (4, 4, 4, 4)
    assert all(np.isfinite(x).all() for x in leaves(params))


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
    cfg = tiny_cfg()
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
    cfg = tiny_cfg()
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
        for x, y in zip(leaves(pa), leaves(pb), strict=True):
            np.testing.assert_array_equal(x, y)
    rows = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    rows_a = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    la = [json.loads(r)["loss"] for r in rows_a]
    lb = [json.loads(r)["loss"] for r in rows]
    np.testing.assert_allclose(la, lb, rtol=0, atol=0)


def test_bad_runs_get_clear_errors_and_leave_no_run_directory(data_dir, tmp_path):
    with pytest.raises(ValueError, match="unknown method"):
        train.train("bc", tiny_cfg(), data_dir=str(data_dir), out=str(tmp_path / "x"))
    with pytest.raises(sw.DataError, match="no manifest"):
        train.train("mandril", tiny_cfg(), data_dir=str(tmp_path), out=str(tmp_path / "y"))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    train.train("pretrain", tiny_cfg(meta_steps=1), data_dir=str(data_dir), out=str(tmp_path / "z"),
                progress=False)
    with pytest.raises(train.TrainingError, match="another run .method: 'pretrain' vs 'mandril'"):
        train.train("mandril", tiny_cfg(meta_steps=1), data_dir=str(data_dir),
                    out=str(tmp_path / "z"), resume=True)
    with pytest.raises(train.TrainingError, match="outer_lr: 0.01 vs 0.02"):
        train.train("pretrain", tiny_cfg(meta_steps=1, outer_lr=0.02), data_dir=str(data_dir),
                    out=str(tmp_path / "z"), resume=True)
    # A run started before a config key existed resumes: the key counts as its default.
    run_file = tmp_path / "z" / "run.json"
    meta = json.loads(run_file.read_text())
    del meta["config"]["clip_norm"]
    meta["config"]["description"] = "prose edited since"  # not a difference either
    run_file.write_text(json.dumps(meta))
    # Evaluation-only keys (meta-test step-size grids) change no training either.
    summary = train.train("pretrain", tiny_cfg(meta_steps=1, adapt_lrs=[0.5, 0.1]),
                          data_dir=str(data_dir), out=str(tmp_path / "z"), resume=True,
                          progress=False)
    # It was finished: the stored summary comes back and nothing is trained again.
    assert summary == json.loads((tmp_path / "z" / "summary.json").read_text())
    # Seeds and the tuned rates only say which runs `reproduce` makes: no difference.
    train.train("pretrain", tiny_cfg(meta_steps=1, seeds=[0, 5], cond_outer_lrs=[1e-3]),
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
        train.train("mandril", tiny_cfg(batch_size=64), data_dir=str(data_dir),
                    out=str(tmp_path / "w"))


def test_a_nan_stops_the_run_naming_the_step_and_keeps_the_checkpoint(data_dir, tmp_path):
    with pytest.raises(train.TrainingError,
                       match="non-finite .* at step 1; no checkpoint was saved before it"):
        train.train("mandril", tiny_cfg(inner_lr=1e30, outer_lr=1e30), data_dir=str(data_dir),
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
    train.train("mandril", tiny_cfg(), data_dir=str(data_dir), out=str(out))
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
        summary = train.train("mandril", tiny_cfg(meta_steps=2, eval_every=2),
                              data_dir=str(data_dir), out=str(tmp_path / "dn"), progress=False)
    assert np.isfinite(summary["best_val_evd_test_hard"])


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
        task, states, _ = sample(key, split, tiny_cfg(d_tr="expert_starts"))
        plain, plain_states, _ = sample(key, split, tiny_cfg(d_tr="demos"))
        np.testing.assert_array_equal(states, plain_states)
        np.testing.assert_array_equal(task.train.start, plain.train.start)
        np.testing.assert_array_equal(task.test.counts, plain.test.counts)
        assert float(task.train.counts.sum()) == pytest.approx(mdp.horizon, abs=1e-4)
        assert not np.allclose(task.train.counts, plain.train.counts)  # expectation, not the demo


def test_slots_draw_their_demo_counts_from_each_methods_range(data_dir):
    split = methods.to_device(sw.load_split(data_dir, "meta_train"))
    mdp = sw.spriteworld_mdp()
    sample = jax.jit(methods.sample_slot, static_argnums=(2, 3))
    cfg = tiny_cfg(d_tr="demos", train_demos=1, train_demos_max=5, cond_demos=(1, 20))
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


def test_patience_stops_a_run_once_its_best_validation_is_that_many_steps_old(
        data_dir, tmp_path, monkeypatch):
    scores = iter([5.0, 4.0, 4.5, 4.2, 4.1, 3.0, 2.0])
    fam = methods.FAMILY
    monkeypatch.setattr(train.family_lib, "get", lambda env: dataclasses.replace(
        fam, validate=lambda *a: next(scores)))
    cfg = tiny_cfg(meta_steps=7, eval_every=1, checkpoint_every=1, patience=2)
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


@pytest.mark.parametrize("method", ["democond_paper", "lstm_paper"])
def test_the_appendix_conditional_models_train_validate_and_score(data_dir, tmp_path, method):
    cfg = tiny_cfg(meta_steps=2, eval_every=2, val_demos=[1, 2])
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
    assert method in [s.name for s in methods.run_specs(tiny_cfg(paper_conditional=True))]


def test_each_d_test_form_targets_what_it_names(data_dir):
    from jmandril.envs.spriteworld import dataset as sw_dataset

    stratum = methods.to_device(sw_dataset.load_split(str(data_dir), "meta_train"))
    key = jax.random.key(7)
    tasks = {form: methods.sample_slot(key, stratum, tiny_cfg(d_test=form))[0].test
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


def test_training_curves_are_read_from_a_runs_log(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(
        '{"step": 1, "loss": 4.0}\n{"step": 2, "loss": 2.0, "val_evd_test_hard": 9.0}\n'
        '{"step": 3, "loss": 1.0}\n{"step": 4, "loss": 3.0, "val_evd_test_hard": 7.0}\n'
        '{"step": 5, "lo')
    assert evaluate.training_curve(str(tmp_path)) == {"steps": [2, 4], "loss": [3.0, 2.0],
                                                      "val": [9.0, 7.0]}
    assert evaluate.training_curve(str(tmp_path / "elsewhere")) is None


def test_training_without_tensorboardx_logs_metrics_only(data_dir, tmp_path, monkeypatch,
                                                         capsys):
    import sys

    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # an import of it fails
    out = tmp_path / "run"
    train.train("pretrain", tiny_cfg(meta_steps=1), data_dir=str(data_dir), out=str(out))
    assert "pip install 'jmandril[tb]'" in capsys.readouterr().out
    assert (out / "metrics.jsonl").is_file() and not (out / "tb").exists()
    from jmandril.io import require

    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match=r"matplotlib is not installed; pip install "
                                          r"'jmandril\[plots\]' brings it"):
        plotting.pyplot()
    assert require("json", "none").dumps([1]) == "[1]"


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



def test_a_run_told_to_stop_at_divergence_ends_there_with_its_best_checkpoint(
        data_dir, tmp_path, monkeypatch):
    real = train.make_train_step

    def failing_at_5(*args, **kwargs):
        step, calls = real(*args, **kwargs), []

        def fn(state, key):
            calls.append(1)
            new, metrics = step(state, key)
            if len(calls) == 5:
                metrics = dict(metrics, grad_norm=jnp.asarray(jnp.nan))
            return new, metrics
        return fn

    monkeypatch.setattr(train, "make_train_step", failing_at_5)
    run = tmp_path / "div"
    cfg = tiny_cfg(meta_steps=8, eval_every=2)
    summary = train.train("mandril", cfg, data_dir=str(data_dir), out=str(run),
                          progress=False, divergence="stop")
    assert summary["diverged_at"] == 5 and summary["finished_step"] == 4
    assert summary["best_step"] in (2, 4) and np.isfinite(summary["best_val_evd_test_hard"])
    assert json.loads((run / "summary.json").read_text())["diverged_at"] == 5
    assert [json.loads(r)["step"] for r in (run / "metrics.jsonl").read_text().splitlines()] == [
        1, 2, 3, 4]
    # A finished run: resuming it trains nothing more, and its best checkpoint loads.
    again = train.train("mandril", cfg, data_dir=str(data_dir), out=str(run), resume=True,
                        progress=False, divergence="stop")
    assert again == json.loads((run / "summary.json").read_text())
    assert train.load_params(str(run), "best")[2] is not None
    with pytest.raises(ValueError, match="divergence must be 'raise' or 'stop'"):
        train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "x"),
                    divergence="skip")
