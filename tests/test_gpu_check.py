"""The prepared GPU check runs end to end (at toy size, on the CPU) and reports every
figure it promises."""

import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # two data sets, four compiles, two short training runs
def test_the_gpu_check_dry_run_prints_and_writes_every_figure(tmp_path):
    out = tmp_path / "gpu.json"
    proc = subprocess.run(["bash", str(ROOT / "experiments/bench/gpu_check.sh"), "--dry-run",
                           "--out", str(out)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for line in ("meta-step, 2 tasks, 1 inner step(s):", "meta-step, 2 tasks, 3 inner step(s):",
                 "paper, first 2 training steps", "houses_paper meta-step:",
                 "houses_paper, first 2 training steps", "peak device memory"):
        assert line in proc.stdout, (line, proc.stdout)
    report = json.loads(out.read_text())
    assert [r["inner_steps"] for r in report["meta_step"]] == [1, 3]
    assert all(r["median_s"] > 0 and r["compile_s"] > 0 for r in report["meta_step"])
    for run in ("spriteworld_train", "houses_train"):
        losses = report[run]["losses"]
        assert len(losses) == 2 and all(x == x and x > 0 for x in losses), (run, losses)
    assert report["dry_run"] and report["backend"] == "cpu"
