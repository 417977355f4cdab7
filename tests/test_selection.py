"""Model selection on validation (`evaluate`'s rules): step counts, rates, edges, the D_tr rule."""

import dataclasses
import json

import numpy as np
import pytest

from jmandril import config, evaluate, report
from spriteworld_helpers import toy_family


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
    fam = toy_family({0.1: (val01, test, ok), 1.0: (val10, test, bad)}, grid)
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

