"""Results pages and JSON (`jmandril.report`): pooled seeds, intervals, bars, figures."""

import json

import numpy as np
import pytest

from jmandril import evaluate, report
from jmandril.envs.spriteworld import methods
from jmandril.report import tables as report_tables
from spriteworld_helpers import fake_results


def test_pooled_seeds_give_bootstrap_intervals_and_the_page_and_json_agree(tmp_path):
    per_seed = [fake_results(s, shift=2.0) for s in (0, 1, 2)]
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


def test_a_partial_page_says_which_seeds_are_still_out(tmp_path):
    pooled = evaluate.pool_seeds([fake_results(0, shift=2.0)],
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
    other = fake_results(1, shift=2.0)
    other.update(code_version="y", measured={"date": "2026-01-02", "machine": "other"})
    pooled = evaluate.pool_seeds([fake_results(0, shift=2.0), other],
                                 rename={"mandril_expert": "mandril"})
    (tmp_path / "results.json").write_text(json.dumps(pooled))
    report.write_page(tmp_path / "results.json", tmp_path / "page.md", "make reproduce")
    text = (tmp_path / "page.md").read_text()
    assert "seed 0: 2026-01-01 on 2-core test; jmandril x; seed 1: 2026-01-02 on other; " \
        "jmandril y" in text


def test_the_bars_are_read_off_the_results():
    per_seed = [fake_results(s, shift=2.0) for s in (0, 1)]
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
    per_seed = [fake_results(s, shift=2.0) for s in (0, 1)]
    pooled = evaluate.pool_seeds(per_seed, rename={"mandril_expert": "mandril"})
    variant = json.loads(json.dumps(pooled["methods"]["mandril"]))
    for cells in variant["splits"].values():
        for cell in cells.values():
            cell["prior_evd_test_hard"] = [99.0, 0.0]
    pooled["methods"] = {"mandril_demos": variant, **pooled["methods"]}
    split = next(iter(pooled["methods"]["mandril"]["splits"]))
    assert report_tables._prior(pooled, split, "test") == pytest.approx(10.0)
    # The footer reaches the picture: save_png is given it.
    report.plot(pooled, str(tmp_path / "evd.png"))
    assert footers == [report.footer(pooled)] and "training seeds 0, 1" in footers[0]
    assert (tmp_path / "evd.png").stat().st_size > 0


def test_the_v2_headline_json_pairs_every_method_with_both_forms_and_keeps_picks_and_curves(
        tmp_path):
    per_seed = []
    for seed in (0, 1):
        res = fake_results(seed, shift=2.0)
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
    v1 = report.headline(evaluate.pool_seeds([fake_results(0, 2.0)],
                                             rename={"mandril_expert": "mandril"}))
    assert {p["against"] for p in v1["paired"]} == {"mandril"}
    assert v1["headline_mandril"] == "mandril" and v1["picks"] == v1["training"] == []
    # One table gives v1's figures beside v2's: v1's "mandril" is the expert form (its
    # other form is a variant), each cell's mean [low, high] read off its own results.
    earlier = []
    for seed in (0, 1):
        res = fake_results(seed, shift=5.0)
        res["methods"]["mandril_demos"] = json.loads(json.dumps(res["methods"]["mandril_expert"]))
        earlier.append(res)
    v1 = report.headline(evaluate.pool_seeds(earlier, rename={"mandril_expert": "mandril"}))
    assert "mandril_demos" in {c["method"] for c in v1["variants"]["cells"]}
    (tmp_path / "v1.json").write_text(json.dumps(v1))
    report.write_page(tmp_path / "all" / "results.json", tmp_path / "docs" / "sw.md", "CMD",
                      versus=tmp_path / "v1.json")
    page = (tmp_path / "docs" / "sw.md").read_text()
    rows = {tuple(r.split(" | ")[:2]): r for r in page.splitlines()
            if r.startswith("| MandRIL") and r.count(" | ") == 5}
    old = next(c for c in v1["cells"] if (c["method"], c["split"], c["demos"], c["metric"])
               == ("mandril", "test_new_sprites", 2, "evd_test_hard"))
    new = pooled["methods"]["mandril_expert"]["splits"]["test_new_sprites"]["2"]
    row = rows["| MandRIL, D_tr = expert visitations", "2"].split(" | ")
    assert row[4] == f"{old['mean']:.2f} [{old['ci_low']:.2f}, {old['ci_high']:.2f}]"
    low, high = new["ci_evd_test_hard"]
    assert row[5] == f"{new['evd_test_hard'][0]:.2f} [{low:.2f}, {high:.2f}] |"
    assert ("| MandRIL, D_tr = sampled demos", "1") in rows and len(rows) == 4
    # A file that is not a headline JSON is refused by name, before anything is written.
    (tmp_path / "bad.json").write_text('{"cells": [{"method": "x"}]}')
    for bad in ("bad.json", "missing.json"):
        with pytest.raises(ValueError, match=f"{bad}: (cannot be read|the earlier results "
                                             "are not a headline JSON)"):
            report.write_page(tmp_path / "all" / "results.json", tmp_path / "d2" / "sw.md",
                              "CMD", versus=tmp_path / bad)
    assert not (tmp_path / "d2").exists()


def test_the_training_curves_figure_draws_every_kept_curve(tmp_path):
    pooled = evaluate.pool_seeds([fake_results(0, 2.0)])
    assert report.plot_training(pooled, str(tmp_path / "none.png")) is False
    assert not (tmp_path / "none.png").exists()
    pooled["methods"]["mandril_expert"]["training"] = [
        {"seed": s, "steps": [250, 500], "loss": [9.0, 8.0], "val": [5.0, 4.0]} for s in (0, 1)]
    assert report.plot_training(pooled, str(tmp_path / "t.png")) is True
    assert (tmp_path / "t.png").stat().st_size > 10_000



def test_scratchs_cap_bar_reads_each_picks_own_cap_where_the_picks_record_it():
    pooled = evaluate.pool_seeds([fake_results(s, 2.0) for s in (0, 1)])
    scratch = pooled["methods"]["scratch"]

    def bar():
        return next(b for b in report.bars(pooled, "mandril_expert") if "scratch's picked" in b)

    # v1: one cap, the config's; the fake picks are steps 0-3 at both seeds.
    scratch["config"] = {"scratch_steps": 3}
    assert bar() == "[missed] scratch's picked step counts (0-3) are below its cap of 3"
    # v2: each pick under the cap it was made with (rule 7 doubles a cap a pick reaches).
    pick = {"demos": 1, "metric": "evd_test_hard", "lr": 0.01, "lrs_tried": [0.01],
            "at_limit": False}
    scratch["picks"] = [dict(pick, seed=0, steps=3, steps_cap=6),
                        dict(pick, seed=1, steps=2, steps_cap=3),
                        dict(pick, seed=1, metric="evd_test_soft", steps=9, steps_cap=9)]
    assert bar() == "[met] scratch's picked step counts (2-3) are below their caps 3, 6"
    scratch["picks"][0].update(steps=6, at_limit=True)  # at the extension's limit: missed
    assert bar() == "[missed] scratch's picked step counts (2-6) are below their caps 3, 6"


def test_the_conditional_check_reads_the_training_environment_with_the_most_demos():
    pooled = evaluate.pool_seeds([fake_results(s, 2.0) for s in (0, 1)])
    per = pooled["methods"]["democond"]
    zero = {s: pooled["references"][s]["zero_train"][0] for s in report.TEST_SPLITS}
    per["splits"]["test_new_positions"]["2"]["evd_train_hard"][0] = zero[
        "test_new_positions"] - 1.0  # beats the zero reward
    per["splits"]["test_new_sprites"]["2"]["evd_train_hard"][0] = zero["test_new_sprites"] + 1.0
    per["training"] = [{"seed": 0, "steps": [250, 500, 750], "loss": [3.0, 2.0, 1.0],
                        "val": [9.0, 7.5, 8.0]}]
    lines = report.conditional_check(pooled)
    assert lines[0].startswith("[met] test_new_positions: democond with 2 demos, in the "
                               "training environment, ")
    assert lines[1].startswith("[missed] test_new_sprites: democond with 2 demos")
    one = per["splits"]["test_new_sprites"]["1"]["evd_train_hard"][0]
    assert f"(with 1 demo: {one:.2f}; " in lines[1] and "of tasks worse than" in lines[1]
    assert len(lines) == 2  # scratch and MandRIL are not conditional
    # Every trained run's plateau: its best at least `patience` steps before its end, or
    # an end before the budget.
    per["config"] = {"meta_steps": 750, "patience": 250}
    assert report.plateau_check(pooled) == [
        "[met] democond had stopped improving within its budget of 750 steps: seed 0: best "
        "7.50 at step 500 of 750"]
    per["training"][0]["val"] = [9.0, 8.0, 7.0]  # still falling at its budget
    assert report.plateau_check(pooled)[0].startswith("[missed] democond had stopped")
    per["config"]["meta_steps"] = 4500  # it stopped early, so it had plateaued
    assert report.plateau_check(pooled)[0].startswith("[met] ")


def test_a_results_file_of_an_unknown_environment_is_refused_by_name(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"env": "gridworld", "methods": {}, "references": {},
                                "demos": [1]}))
    with pytest.raises(ValueError, match=r"results.json: 'env' must be one of 'spriteworld', "
                                         r"'houses', got 'gridworld'\.$"):
        report.read_results(path)


def test_the_tuning_table_gives_each_rung_best_first_and_the_pick():
    pooled = evaluate.pool_seeds([fake_results(0, 2.0)])
    assert report.tuning_table(pooled) is None  # v1's results keep no tuning
    pooled["tuning"] = {"democond": {
        "picked": {"outer_lr": 0.001}, "at_limit": False,
        "rungs": {"1": {"outer_lr0.0001": 46.41, "outer_lr0.001": 37.36},
                  "2": {"outer_lr0.001": 33.599}}}}
    rows = report.tuning_table(pooled).splitlines()
    assert rows[2] == ("| demo-conditional | outer_lr0.001 37.360; outer_lr0.0001 46.410 | "
                       "outer_lr0.001 33.599 | outer_lr 0.001 | no |")
    assert report.headline(pooled)["tuning"] == [{
        "run": "democond", "picked": {"outer_lr": 0.001}, "at_limit": False,
        "rungs": pooled["tuning"]["democond"]["rungs"]}]
