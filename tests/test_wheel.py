"""The wheel installs into a venv that already has the newest jax and flax, keeps them,
and runs from a directory outside the checkout: its configs ship as package data."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(cmd, cwd, env=None):
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, f"{cmd} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


@pytest.mark.slow
def test_the_wheel_installs_in_a_clean_venv_and_trains_from_any_directory(tmp_path):
    dist, venv, work = tmp_path / "dist", tmp_path / "venv", tmp_path / "empty"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(dist),
          str(ROOT)], cwd=tmp_path)
    (wheel,) = dist.glob("jmandril-*.whl")
    _run([sys.executable, "-m", "venv", str(venv)], cwd=tmp_path)
    # A user's environment with the newest jax and flax first: installing jmandril keeps
    # them (its requirements are ranges, not pins).
    pip, py = str(venv / "bin" / "pip"), str(venv / "bin" / "python")
    _run([pip, "install", "--quiet", "jax", "flax"], cwd=tmp_path)
    versions = [py, "-c", "import jax, flax; print(jax.__version__, flax.__version__)"]
    theirs = _run(versions, cwd=tmp_path)
    _run([pip, "install", "--quiet", str(wheel)], cwd=tmp_path)
    assert _run(versions, cwd=tmp_path) == theirs, "installing jmandril changed jax or flax"
    work.mkdir()
    # Nothing of the checkout on the path: the installed package and its data only.
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    jm = str(venv / "bin" / "jmandril")
    _run([jm, "data", "spriteworld", "--out", "data", "--train-tasks", "8", "--val-tasks", "4",
          "--test-tasks", "4", "--demos", "4"], cwd=work, env=env)
    _run([jm, "train", "--method", "mandril", "--config", "cpu", "--meta-steps", "2",
          "--data", "data", "--out", "run", "--set", "batch_size=4", "--set", "val_tasks=4",
          "--set", "eval_every=2", "--set", "task_chunk=2",
          "--set", "spriteworld.widths=[4,4,4,4]"], cwd=work, env=env)
    summary = json.loads((work / "run" / "summary.json").read_text())
    assert summary["finished_step"] == 2
    where = _run([str(venv / "bin" / "python"), "-c",
                  "import jmandril.config as c; print(c.config_dir()); print(c.available())"],
                 cwd=work, env=env)
    assert str(venv) in where and "'cpu'" in where and str(ROOT) not in where
