"""`jmandril evaluate` and its resumable store: results, tables, plots, parts."""

import dataclasses
import datetime
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jmandril import config, evaluate, experiment, irl, plotting, report, train
from jmandril.envs import spriteworld as sw
from jmandril.envs.spriteworld import methods
from jmandril.report import plots as report_plots
from jmandril.report import tables as report_tables
from spriteworld_helpers import fake_results, tiny_cfg, toy_family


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

    cfg = tiny_cfg(meta_steps=1, adapt_steps=2, scratch_steps=2)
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
    assert report_tables._prior(results, "test_new_sprites", "test", "soft") == pytest.approx(prior)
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
    assert report_tables._prior(old, "test_new_sprites", "test", "soft") == pytest.approx(prior)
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
    assert report_tables._prior(both, "test_new_sprites", "test") is not None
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


def test_the_reward_pictures_show_the_conditional_rewards_that_are_scored(data_dir, tmp_path,
                                                                         footers, capsys,
                                                                         monkeypatch):
    cfg = tiny_cfg(meta_steps=1, adapt_steps=1, scratch_steps=1)
    for method in ("mandril", "democond"):
        train.train(method, cfg, data_dir=str(data_dir), out=str(tmp_path / method),
                    progress=False)
    split = methods.to_device(sw.load_split(data_dir, "test_new_positions"))
    name, reward_of = report_plots._conditional_reward_fn(str(tmp_path / "democond"))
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


def test_an_evaluation_interrupted_within_a_method_resumes_where_it_stopped(tmp_path):
    # Each validation step size and each test split is kept as it finishes: a run killed
    # after the first step size recomputes nothing of it, and ends with the same cell as
    # an uninterrupted run; the pieces go once the method's cell is written.
    grid = [0, 5, 50]
    test = np.tile(np.linspace(9, 1, 51), (2, 1)).astype(np.float32)
    ok = np.zeros((2, 51))
    fam = toy_family({0.1: (np.tile([9.0, 6.0, 4.0], (2, 1)), test, ok),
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
    fam = toy_family({0.1: (np.tile([9.0, 6.0, 4.0], (2, 1)), test, np.zeros((2, 51)))},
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
    assert both["methods"]["a"]["code_version"] == evaluate.code_version()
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

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress, divergence):
        assert divergence == "stop"  # protocol v2 rule 4: a diverged run ends, its best stands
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
        return {**fake_results(seed, shift=1.0), "runs": runs}

    monkeypatch.setattr(train, "train", fake_train)
    monkeypatch.setattr(evaluate, "evaluate_runs", fake_evaluate)
    keep = tmp_path / "keep"
    specs = [experiment.RunSpec("mandril_expert", "mandril")]
    kw = dict(data_dir="d", specs=specs, demos=[1, 2], keep=str(keep), progress=False)
    # The baselines alone need no training; nothing is whole, so nothing is returned.
    got = experiment.reproduce("cpu", out=str(tmp_path / "a"), seeds=[0], only=["scratch"],
                             **kw)
    assert got == [] and trained == []
    assert calls == [(0, ["scratch"], str(keep / "seed0-parts"))]
    assert not (keep / "seed0.json").exists()
    # Elsewhere, the whole seed: its parts are read, and dropped once seed0.json is in.
    got = experiment.reproduce("cpu", out=str(tmp_path / "b"), seeds=[0], **kw)
    assert [r["seed"] for r in got] == [0] and trained == ["mandril_expert"]
    assert calls[1] == (0, None, str(keep / "seed0-parts"))
    assert (keep / "seed0.json").is_file() and not (keep / "seed0-parts").exists()
    with pytest.raises(ValueError, match=r"only: no run or baseline named \['bcx'\]; "
                                         r"choose from mandril_expert, scratch"):
        experiment.reproduce("cpu", out=str(tmp_path / "c"), seeds=[1], only=["bcx"], **kw)
    # A run whose evaluation is kept whole is not trained again: it is entered by its
    # kept run and config, and the evaluation reads its part.
    cfg = config.load("cpu").replace(seed=1)
    (keep / "seed1-parts").mkdir()
    (keep / "seed1-parts" / "mandril_expert.json").write_text(json.dumps(
        {"key": {}, "per": {"run": "elsewhere/m", "method": "mandril",
                            "config": cfg.to_json()}}))
    trained.clear()
    experiment.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    assert trained == [] and calls[-1][0] == 1
    (keep / "seed1.json").unlink()
    (keep / "seed1-parts").mkdir()
    (keep / "seed1-parts" / "mandril_expert.json").write_text("{}")
    with pytest.raises(ValueError, match="mandril_expert.json is not a kept evaluation"):
        experiment.reproduce("cpu", out=str(tmp_path / "e"), seeds=[1], **kw)


def test_a_footer_names_the_runs_own_seed_and_never_none():
    assert plotting.measured_footer([None], [{"date": "2026-01-01"}]).startswith(
        "jmandril; measured 2026-01-01")
    entries = [evaluate.Entry("a", "mandril", tiny_cfg(seed=3)),
               evaluate.Entry("scratch", "scratch", tiny_cfg(seed=3))]
    assert evaluate._common_seed(entries, None) == 3
    assert evaluate._common_seed(entries, 5) == 5
    assert evaluate._common_seed(entries + [evaluate.Entry("b", "mandril", tiny_cfg(seed=4))],
                                 None) is None

