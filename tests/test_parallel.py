"""Data-parallel training: 8 devices equal 1, checkpoints move between device counts,
and two processes equal one (`jmandril.parallel`). The runs happen in subprocesses,
because the forced device count must be set before JAX starts. And task batching
(`map_tasks`, `chunked_task_map`): every layout computes the same thing."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from jmandril import config, parallel, train
from jmandril.envs import spriteworld as sw
from jmandril.envs.spriteworld import methods

HERE = Path(__file__).parent
TOL = 1e-4  # float32 sums in another order, on values (gradients, Adam moments) of order 1-5


def _env(devices: int) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env.pop("JAX_ENABLE_X64", None)
    return env


@pytest.fixture(scope="module")
def eight_device_runs(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("parallel")
    proc = subprocess.run(
        [sys.executable, str(HERE / "multidevice_check.py"), str(data_dir), str(out)],
        env=_env(8), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # the subprocess with 8 forced devices
@pytest.mark.parametrize("method", ["mandril", "pretrain"])
def test_eight_devices_equal_one_and_checkpoints_resume_across_device_counts(
        eight_device_runs, method):
    _, diffs = eight_device_runs
    assert diffs[method]["moved"] > 100 * TOL  # training really changed the parameters
    for name in ("eight", "eight_then_one", "one_then_eight"):
        assert diffs[method][name] < TOL, (name, diffs[method])


@pytest.mark.slow
def test_two_processes_equal_one_process_with_eight_devices(eight_device_runs, data_dir,
                                                            tmp_path):
    out, _ = eight_device_runs
    cfg_file = tmp_path / "tiny.json"
    cfg_file.write_text(json.dumps({**json.loads(json.dumps(_multidevice_cfg())),
                                    "description": "tiny"}))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run = tmp_path / "two-hosts"
    procs = [subprocess.Popen(
        [sys.executable, str(HERE / "multihost_check.py"), "train", "--method", "mandril",
         "--config", str(cfg_file), "--data", str(data_dir), "--out", str(run),
         "--devices", "auto", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
         "--process-id", str(i)],
        env=_env(4), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)]
    outputs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, err[-3000:]
    assert "on 8 devices (2 processes)" in outputs[0][0]
    # Only the first process prints its summary (gloo's connection lines aside).
    assert "trained mandril" not in outputs[1][0]
    rows = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(r)["step"] for r in rows] == [1, 2, 3, 4]
    _, _, two = train.load_state(str(run), "latest")
    _, _, one = train.load_state(str(out / "mandril-eight"), "latest")
    # Parameters and optimiser state agree to float32 sums in another order. best_evd
    # is a hard-policy EVD, a step function of the parameters: a 1e-6 difference may
    # flip one validation task's argmax (0.08 apart has been seen in CI), so it is
    # checked against the run's own logged validation instead.
    pick = lambda s: (s["params"], s["opt_state"])  # noqa: E731
    for x, y in zip(jax.tree_util.tree_leaves(pick(two)), jax.tree_util.tree_leaves(pick(one)),
                    strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=TOL, rtol=TOL)
    assert float(two["best_evd"]) == pytest.approx(json.loads(rows[-1])["val_evd_test_hard"])


def _multidevice_cfg() -> dict:
    sys.path.insert(0, str(HERE))
    from multidevice_check import CFG

    return json.loads(json.dumps(CFG))


@pytest.mark.slow  # reads the 8-device subprocess's result
def test_impossible_device_counts_are_rejected_before_compiling(eight_device_runs):
    _, diffs = eight_device_runs
    assert "does not divide across 3 devices" in diffs["three_devices_error"]
    assert not diffs["three_devices_left_a_run_dir"]
    with pytest.raises(ValueError, match="this run has 1 device"):
        parallel.make_mesh(2, 16)
    with pytest.raises(ValueError, match="positive int or 'auto'"):
        parallel.make_mesh("two", 16)


def test_strata_cover_every_task_and_slots_shard_contiguously():
    rows = parallel.strata_rows(10, 4)
    assert rows.shape == (4, 3)
    assert set(rows.ravel()) == set(range(10))
    np.testing.assert_array_equal(rows[1], [1, 5, 9])
    mesh = parallel.make_mesh(1, 4)
    assert parallel.local_slot_range(mesh, 4) == (0, 4)


def test_training_strata_read_only_the_needed_rows(data_dir):
    cfg = config.from_dict({"batch_size": 4, "spriteworld": {"widths": [4, 4, 4, 4]}})
    strata = methods.load_train_strata(str(data_dir), cfg, parallel.make_mesh(1, 4))
    assert strata.image.shape[:2] == (4, 3)  # 12 tasks in 4 strata of 3
    full = methods.to_device(sw.load_split(str(data_dir), "meta_train"))
    rows = parallel.strata_rows(12, 4)
    np.testing.assert_array_equal(np.asarray(strata.image), np.asarray(full.image)[rows])
    np.testing.assert_array_equal(np.asarray(strata.expert_counts),
                                  np.asarray(full.expert_counts)[rows])


@pytest.mark.parametrize("task_map", parallel.TASK_MAPS)
@pytest.mark.parametrize("chunk", [0, 2, 3])
def test_chunked_task_map_equals_a_loop_over_tasks(task_map, chunk):
    # 5 tasks in chunks of 2 or 3 leave a shorter last chunk; `shared` reaches each.
    xs = {"a": np.arange(10.0).reshape(5, 2), "b": np.arange(5)}
    shared = np.float64(3.0)
    g = parallel.chunked_task_map(lambda s, x: (s * x["a"].sum(), x["b"] + 1),
                                  task_map=task_map, chunk=chunk)
    total, nxt = g(shared, xs)
    np.testing.assert_allclose(total, [3.0 * (2 * i + 2 * i + 1) for i in range(5)])
    np.testing.assert_array_equal(nxt, np.arange(5) + 1)
    with pytest.raises(ValueError, match="task_map must be"):
        parallel.map_tasks(lambda x: x, xs, "pmap")
    with pytest.raises(ValueError, match="no tasks"):
        g(shared, {"a": np.zeros((0, 2)), "b": np.zeros(0)})
    with pytest.raises(ValueError, match="chunk must be >= 0"):
        parallel.chunked_task_map(lambda s, x: x, task_map=task_map, chunk=-1)


def test_adaptation_is_the_same_however_its_tasks_are_batched(data_dir):
    # cfg.task_map / cfg.task_chunk change only how the per-task adaptations are laid
    # out (2 tasks per call; a shorter last chunk is checked above); every method,
    # scratch included. The learned rewards and the soft EVDs are compared: a hard EVD
    # may flip where two actions' values tie to float32 rounding.
    data = methods.to_device(sw.load_split(data_dir, "meta_val"))
    runs = {}
    for task_map, chunk in (("vmap", 0), ("unroll", 2)):
        cfg = config.from_dict({"spriteworld": {"widths": [4, 4, 4, 4]}, "batch_size": 4,
                                "task_map": task_map, "task_chunk": chunk})
        for method in ("mandril", "democond"):
            params = methods.init_params(method, cfg, jax.random.key(0))
            runs[task_map, method] = methods.adapt_and_score(
                method, cfg, params, data, num_demos=2, steps=2, lr=0.05,
                keep_rewards=method == "mandril")
        runs[task_map, "scratch"] = methods.adapt_and_score(
            "mandril", cfg, None, data, num_demos=1, steps=1, lr=0.05, key=jax.random.key(1),
            keep_rewards=True)
    for (task_map, method), out in runs.items():
        for k in [k for k in out if "hard" not in k]:
            np.testing.assert_allclose(out[k], runs["vmap", method][k], rtol=1e-4, atol=1e-4,
                                       err_msg=f"{task_map} {method} {k}")
    assert runs["unroll", "mandril"]["reward_test"].shape[:2] == (4, 3)
    assert not np.allclose(runs["unroll", "mandril"]["reward_test"][:, 0],
                           runs["unroll", "mandril"]["reward_test"][:, 2])  # it adapted


def test_auto_layout_unrolls_chunks_on_the_cpu_and_vmaps_elsewhere(monkeypatch):
    assert jax.default_backend() == "cpu"
    # Unrolled chunks of the given size, else 4, cut to the largest divisor of n.
    assert parallel.resolve_layout("auto", 0, 16) == ("unroll", 4)
    assert parallel.resolve_layout("auto", 0, 6) == ("unroll", 3)
    assert parallel.resolve_layout("auto", 8, 16) == ("unroll", 8)
    assert parallel.resolve_layout("auto", 0, 1) == ("unroll", 1)
    assert parallel.resolve_layout("vmap", 0, 16) == ("vmap", 0)  # explicit maps stay
    assert parallel.resolve_layout("unroll", 3, 6) == ("unroll", 3)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert parallel.resolve_layout("auto", 0, 16) == ("vmap", 0)
    assert parallel.resolve_layout("auto", 4, 16) == ("vmap", 4)
    # The shipped paper configs pick by themselves; the cpu ones keep their runs' layout.
    assert config.load("paper").task_map == config.load("houses_paper").task_map == "auto"
    assert config.Config().task_map == "auto"
