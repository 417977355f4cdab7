"""Houses' results tables, paired differences and JSON (`jmandril.report`'s Houses part)."""



import numpy as np
import pytest

from jmandril import config, evaluate, report
from jmandril.envs.houses import methods as M


def _fake_houses_results(seed: int, rng) -> dict:
    """One seed's results in evaluate_entries' layout, with random per-environment
    success, for the table / paired / JSON functions."""
    n = 6
    res = {"seed": seed, "methods": {}, "groups": {}, "reference_tasks": {}}
    for split in report.HOUSES_SPLITS:
        res["groups"][split] = {"PICK": [0, 1, 2], "NAV": [3, 4, 5]}
        res["reference_tasks"][split] = {"expert": rng.uniform(0.9, 1, n).tolist(),
                                         "zero_reward": rng.uniform(0, 0.1, n).tolist()}
    for m in M.METHODS:
        res["methods"][m] = {"rates_tried": [1e-3], "chosen_steps": {"5": 2},
                             "chosen_lr": {"5": 1e-3}, "splits": {
            split: {"5": {"tasks_success": rng.uniform(0, 1, n).tolist(),
                          "curve_success": rng.uniform(0, 1, 4).tolist()}}
            for split in report.HOUSES_SPLITS}}
    return res


def test_houses_ci_paired_differences_and_the_json_come_from_the_same_numbers():
    rng = np.random.default_rng(0)
    per_seed = [_fake_houses_results(s, rng) for s in (0, 1, 2)]
    tab = report.houses_table(per_seed, list(M.METHODS) + ["expert", "zero_reward"])
    paired = report.houses_paired(per_seed, list(M.METHODS))
    curves = report.houses_curves(per_seed)
    out = report.houses_json(per_seed, tab, paired, curves)
    x = lambda m, s: np.array([r["methods"][m]["splits"][s]["5"]["tasks_success"]  # noqa: E731
                               for r in per_seed])
    for split in report.HOUSES_SPLITS:
        cell = tab["mandril"][split]["PICK"]
        assert cell["mean"] == pytest.approx(100 * x("mandril", split)[:, :3].mean())
        assert cell["ci_low"] < cell["mean"] < cell["ci_high"]
        np.testing.assert_allclose(cell["per_seed"], 100 * x("mandril", split)[:, :3].mean(1))
        d = paired["bc"][split]
        assert d["diff_mean"] == pytest.approx(100 * (x("mandril", split) - x("bc", split)).mean())
        assert d["ci_low"] < d["diff_mean"] < d["ci_high"]
    assert set(curves) == {"mandril", "pretrain", "scratch"}  # the IRL methods only
    assert out["seeds"] == [0, 1, 2]
    assert {c["method"] for c in out["cells"]} == {"mandril", "pretrain", "per_task_irl", "bc",
                                                   "dagger"}
    for c in out["cells"]:
        key = {v: k for k, v in report.HOUSES_JSON_NAMES.items()}[c["method"]]
        v = tab[key][c["split"]][c["kind"]]
        assert (c["mean"], c["ci_low"], c["ci_high"]) == (v["mean"], v["ci_low"], v["ci_high"])
    assert {p["method"] for p in out["paired"]} == {"pretrain", "per_task_irl", "bc", "dagger"}
    assert out["references"]["zero"]["test"] == tab["zero_reward"]["test"]["TOTAL"]["mean"]
    assert {(b["method"], b["steps"]) for b in out["by_step"]} >= {("mandril", 0),
                                                                   ("per_task_irl", 3)}
    md = report.houses_markdown(tab)
    v = tab["dagger"]["unseen"]["TOTAL"]
    assert f"{v['mean']:.1f} [{v['ci_low']:.1f}, {v['ci_high']:.1f}]" in md


def test_one_seed_success_intervals_stay_within_0_and_100():
    # One seed takes the normal interval over environments, which can pass 100 where the
    # successes sit near it (the expert's): the table clips it to what a rate can be.
    rng = np.random.default_rng(0)
    one = [_fake_houses_results(0, rng)]
    one[0]["reference_tasks"]["test"]["expert"] = [1.0, 1.0, 1.0, 1.0, 1.0, 0.5]
    one[0]["reference_tasks"]["test"]["zero_reward"] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.5]
    tab = report.houses_table(one, list(M.METHODS) + ["expert", "zero_reward"])
    expert, zero = tab["expert"]["test"]["TOTAL"], tab["zero_reward"]["test"]["TOTAL"]
    mean, half = evaluate.mean_ci(100 * np.array([1.0] * 5 + [0.5]))
    assert mean + half > 100 and mean - half > 0  # unclipped, the top would pass 100
    assert expert["ci_high"] == 100.0 and 0 < expert["ci_low"] < expert["mean"]
    assert zero["ci_low"] == 0.0 and zero["mean"] < zero["ci_high"] < 100
    for name in M.METHODS:
        for group in report.GROUPS:
            c = tab[name]["test"][group]
            assert 0 <= c["ci_low"] <= c["mean"] <= c["ci_high"] <= 100


def test_houses_v2_caps_every_method_alike_and_doubles_daggers_schedule_whole():
    from jmandril.envs.houses import methods as hm

    cfg = config.load("houses_cpu_v2")
    caps = {m: hm.SCORING.step_cap(m, cfg) for m in hm.METHODS}
    assert caps == {"mandril": 100, "pretrain": 100, "scratch": 100, "bc": 100, "dagger": 200}
    doubled = hm.SCORING.with_step_cap("dagger", cfg, 400)
    assert (doubled.houses.bc_steps, doubled.houses.dagger_steps) == (200, 40)
    assert hm.SCORING.step_cap("dagger", doubled) == 400
    assert hm.SCORING.with_step_cap("scratch", cfg, 200).scratch_steps == 200
    assert (cfg.exclude_diverged, cfg.rate_extensions, cfg.step_extensions) == (False, 2, 2)
    # v1's config keeps v1's cap and rule.
    v1 = config.load("houses_cpu")
    assert hm.SCORING.step_cap("mandril", v1) == 20 and v1.step_extensions == 0


def test_houses_json_keeps_the_v2_picks_and_training_curves_where_the_seeds_have_them():
    rng = np.random.default_rng(1)
    per_seed = [_fake_houses_results(s, rng) for s in (0, 1)]
    tab = report.houses_table(per_seed, list(M.METHODS))
    args = (tab, report.houses_paired(per_seed, list(M.METHODS)), report.houses_curves(per_seed))
    assert "picks" not in report.houses_json(per_seed, *args)  # v1's seeds: none kept
    for r in per_seed:
        r["methods"]["scratch"]["picks"] = [{"demos": 5, "metric": "success", "lr": 3e-4,
                                             "steps": 57, "lrs_tried": [1e-4, 3e-4, 1e-3],
                                             "steps_cap": 100, "at_limit": False}]
        r["methods"]["mandril"]["training"] = {"steps": [50, 100], "loss": [3.0, 2.0],
                                               "val": [0.4, 0.3]}
    out = report.houses_json(per_seed, *args)
    assert [(p["method"], p["seed"], p["steps"]) for p in out["picks"]] == [
        ("per_task_irl", 0, 57), ("per_task_irl", 1, 57)]
    assert [(c["method"], c["seed"], c["val"]) for c in out["training"]] == [
        ("mandril", 0, [0.4, 0.3]), ("mandril", 1, [0.4, 0.3])]


def test_seeds_with_different_step_caps_average_over_the_steps_every_seed_has(tmp_path):
    rng = np.random.default_rng(3)
    per_seed = [_fake_houses_results(s, rng) for s in (0, 1)]
    cell = per_seed[1]["methods"]["mandril"]["splits"]["test"]["5"]
    cell["curve_success"] = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]  # its cap doubled
    first = per_seed[0]["methods"]["mandril"]["splits"]["test"]["5"]["curve_success"]
    mean = report.mean_curve(per_seed, "mandril", "test")
    np.testing.assert_allclose(mean, 100 * (np.asarray(first) + cell["curve_success"][:4]) / 2)
    curves = report.houses_curves(per_seed)
    assert sorted(curves["mandril"]["test"]) == [0, 1, 2, 3]
    report.plot_houses_curves(per_seed, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 0
    del cell["curve_success"]
    assert report.mean_curve(per_seed, "mandril", "test") is None


def test_the_v1_beside_v2_table_reads_each_headline_s_total_cells():
    rng = np.random.default_rng(5)
    heads = []
    for _ in range(2):
        per_seed = [_fake_houses_results(s, rng) for s in (0, 1)]
        tab = report.houses_table(per_seed, list(M.METHODS) + ["expert", "zero_reward"])
        heads.append(report.houses_json(per_seed, tab, report.houses_paired(
            per_seed, list(M.METHODS)), report.houses_curves(per_seed)))
    v1, v2 = heads
    rows = report.houses_versus(v2, v1).splitlines()
    assert rows[0] == ("| method | TEST TOTAL, v1 | TEST TOTAL, v2 | UNSEEN HOUSES TOTAL, v1 | "
                       "UNSEEN HOUSES TOTAL, v2 |")
    assert len(rows) == 2 + len(M.METHODS)
    old, new = (next(c for c in h["cells"] if (c["method"], c["split"], c["kind"])
                     == ("per_task_irl", "unseen", "TOTAL")) for h in (v1, v2))
    row = next(r for r in rows if r.startswith(f"| {report.HOUSES_NAMES['scratch']} |"))
    assert row.endswith(f"| {old['mean']:.1f} [{old['ci_low']:.1f}, {old['ci_high']:.1f}] | "
                        f"{new['mean']:.1f} [{new['ci_low']:.1f}, {new['ci_high']:.1f}] |")
    with pytest.raises(ValueError, match="the earlier results is not a Houses headline JSON"):
        report.houses_versus(v2, {"cells": [{"method": "mandril"}]})
