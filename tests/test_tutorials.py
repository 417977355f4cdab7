"""The tutorial's example (`jmandril.examples.minigrid`): its command end to end at a toy
size and its claim at a small one (slow tier), its pick rule and its errors."""

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_minigrid_tutorial_runs_and_writes_its_results_and_plot(tmp_path):
    from jmandril.examples import minigrid as mod

    assert mod.main(["--out", str(tmp_path), "--train-tasks", "6", "--val-tasks", "2",
                     "--test-tasks", "3", "--meta-steps", "3"]) == 0
    results = json.loads((tmp_path / "minigrid.json").read_text())
    for method in ("mandril", "scratch"):
        for n in mod.DEMOS:
            cell = results["cells"][f"{method}/{n}"]
            assert len(cell["tasks"]) == 3 and 0 <= cell["mean"] <= 1
            assert cell["ci"][0] <= cell["mean"] <= cell["ci"][1]
    assert results["expert"]["mean"] > 0.9  # the true reward's own policy faces the goal
    assert (tmp_path / "minigrid.png").stat().st_size > 0
    # The plot is redrawn from the results alone; a file that is not them is refused.
    (tmp_path / "minigrid.png").unlink()
    assert mod.main(["--out", str(tmp_path), "--plot", str(tmp_path / "minigrid.json")]) == 0
    assert (tmp_path / "minigrid.png").stat().st_size > 0
    (tmp_path / "other.json").write_text('{"cells": {}}')
    with pytest.raises(SystemExit, match="is not this example's results"):
        mod.main(["--out", str(tmp_path / "x"), "--plot", str(tmp_path / "other.json")])
    assert not (tmp_path / "x" / "minigrid.png").exists()
    # The doc's command is the one this runs.
    doc = (ROOT / "docs" / "tutorials" / "minigrid.md").read_text()
    assert "python -m jmandril.examples.minigrid --train-tasks 300" in doc


def test_the_packaged_example_refuses_bad_sizes_and_a_plot_without_a_folder(capsys):
    from jmandril.examples import minigrid as mod

    with pytest.raises(SystemExit, match="--meta-steps must be >= 1, got 0"):
        mod.main(["--meta-steps", "0"])
    with pytest.raises(SystemExit, match="--plot needs --out DIR"):
        mod.main(["--plot", "results.json"])


def test_the_examples_pick_widens_a_grid_whose_edge_it_reaches_in_rate_and_steps():
    from jmandril.examples import minigrid as mod

    calls = []

    def validate(lr, steps):  # success rises with steps, fastest near lr = 1
        calls.append((lr, steps))
        return np.array([(1 - np.exp(-s / 100)) / (1 + abs(np.log10(lr))) for s in steps])

    lr, steps, at_limit, tried = mod.pick(validate, (0.03, 0.1, 0.3), (0, 10, 50))
    # 0.3 (the top) widens to 1 and 3 (then 1, the best, is interior); 50 steps widen twice.
    assert tried == [0.03, 0.1, 0.3, 1.0, 3.0] and lr == 1.0
    assert steps == (0, 10, 50, 100, 200) and at_limit
    assert max(len(s) for _, s in calls) == 5
    # Every rate ties: the smallest wins, so the grid widens downward to its limit; the
    # best step count is interior.
    lr, steps, at_limit, tried = mod.pick(lambda lr, s: np.array([0.0, 0.5, 0.2][:len(s)]),
                                          (0.1, 0.3, 1.0), (0, 1, 2))
    assert (lr, steps, at_limit) == (0.01, (0, 1), True)
    assert tried == [0.01, 0.03, 0.1, 0.3, 1.0]


@pytest.mark.slow  # a minute or two: the example's claim at its own default size
def test_the_packaged_example_shows_mandril_beating_scratch_at_one_demo(tmp_path):
    from jmandril.examples import minigrid as mod

    assert mod.main(["--demos", "1", "--out", str(tmp_path)]) == 0  # the default family
    results = json.loads((tmp_path / "minigrid.json").read_text())
    assert results["demos"] == [1] and set(results["cells"]) == {"mandril/1", "scratch/1"}
    m, s = results["cells"]["mandril/1"], results["cells"]["scratch/1"]
    diff = np.asarray(m["tasks"]) - np.asarray(s["tasks"])
    low, _ = mod.bootstrap_interval(diff)
    assert low > 0, (m["mean"], s["mean"], low)  # paired over the same 15 test tasks
    assert "| 1 |" in mod.table(results) and "| 5 |" not in mod.table(results)


def test_the_tutorial_page_shows_the_table_of_its_results_file():
    from jmandril.examples import minigrid as mod

    results = json.loads((ROOT / "docs" / "tutorials" / "minigrid.json").read_text())
    doc = (ROOT / "docs" / "tutorials" / "minigrid.md").read_text()
    assert mod.table(results) in doc, "docs/tutorials/minigrid.md's table is not its json's"
