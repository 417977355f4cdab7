"""The tutorials' commands run end to end (slow tier), at a toy size."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_minigrid_tutorial_runs_and_writes_its_results_and_plot(tmp_path):
    path = ROOT / "experiments" / "tutorials" / "minigrid_prior.py"
    spec = importlib.util.spec_from_file_location("minigrid_prior", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["minigrid_prior"] = mod  # its flax module is a dataclass: it looks itself up
    spec.loader.exec_module(mod)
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
    with pytest.raises(SystemExit, match="is not this tutorial's results"):
        mod.main(["--out", str(tmp_path / "x"), "--plot", str(tmp_path / "other.json")])
    assert not (tmp_path / "x" / "minigrid.png").exists()
    # The doc's command is the one this runs.
    doc = (ROOT / "docs" / "tutorials" / "minigrid.md").read_text()
    assert "experiments/tutorials/minigrid_prior.py" in doc
