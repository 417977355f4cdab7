"""The benchmarks' plumbing: what they time is what they say (no figure is checked)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jmandril import bench

ROOT = Path(__file__).resolve().parents[1]


def _module(name: str):
    """experiments/bench/NAME.py, imported."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / "bench" /
                                                  f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_peer_shim_changes_the_cnn_widths_and_nothing_else():
    mod = _module("torch_peer_widths")
    if not mod.PEER.is_file():
        pytest.skip(f"the PyTorch peer is not at {mod.PEER}")
    text = mod.PEER.read_text()
    new = mod.patched_source(text, (64, 64, 32, 32))
    compile(new, str(mod.PEER), "exec")
    for layer in ("nn.Conv2d(C, 64, 8, 2, padding=3)", "nn.Conv2d(64, 64, 4, 2, padding=1)",
                  "nn.Conv2d(64, 32, 3, 1, 1)", "nn.Conv2d(32, 32, 3, 1, 1)",
                  "nn.Conv2d(32, 1, 1)"):
        assert new.count(layer) == 1, layer
    changed = [(a, b) for a, b in zip(text.splitlines(), new.splitlines(), strict=True)
               if a != b]
    assert len(changed) == 5 and all("nn.Conv2d" in a for a, _ in changed)
    # The paper's widths give the peer back unchanged; a peer of another shape stops it.
    assert mod.patched_source(text, mod.PAPER) == text
    with pytest.raises(SystemExit, match="expected the layer"):
        mod.patched_source(text.replace("nn.Conv2d(C, 256, 8, 2, padding=3)", "x"),
                           (64, 64, 32, 32))


def test_the_meta_step_benchmark_times_the_cnn_it_is_given():
    result = bench.bench_meta_step(tasks=2, widths=(8, 8, 4, 4), repeats=1, chunk=2)
    assert result["widths"] == [8, 8, 4, 4] and result["tasks"] == 2
    assert result["median_s"] > 0 and result["compile_s"] > 0


def test_side_by_side_reads_each_process_peak_memory_apart(tmp_path):
    # A child's peak starts at its launcher's resident memory (Linux carries it over
    # exec), so the launcher here is as light as side_by_side itself, not this pytest.
    grow = ("import json, os; b = bytearray({n} << 20); b[::4096] = b'x' * len(b[::4096]); "
            "print('noise'); print(json.dumps({{'mb': {n}, 'cache': "
            "os.environ.get('JMANDRIL_COMPILE_CACHE')}}))")
    launcher = tmp_path / "launch.py"
    launcher.write_text(
        "import json, sys\n"
        f"sys.path.insert(0, {str(ROOT / 'experiments' / 'bench')!r})\n"
        "import side_by_side as m\n"
        "env = {'JMANDRIL_COMPILE_CACHE': 'c'}\n"
        "runs = [m._run_json([sys.executable, '-c', sys.argv[1].format(n=n)], env)\n"
        "        for n in (300, 60)]\n"
        "print(json.dumps(runs))\n")
    out = subprocess.run([sys.executable, str(launcher), grow], capture_output=True,
                         text=True, check=True, timeout=60).stdout
    big, small = json.loads(out)
    assert big["mb"] == 300 and big["cache"] == "c"  # its last line, in the env given
    assert 0.3 < big["peak_rss_gb"] < 0.4  # each process's own peak, not a sum
    assert 0.06 < small["peak_rss_gb"] < 0.15
    mod = _module("side_by_side")
    with pytest.raises(subprocess.CalledProcessError, match="non-zero exit status 3"):
        mod._run_json([sys.executable, "-c", "raise SystemExit(3)"])


def test_the_planner_bench_compares_with_a_reference_in_float32_and_float64(tmp_path):
    # jmandril's own float64 visitations as the reference: the float64 difference is
    # rounding only, the float32 one float32's.
    with jax.enable_x64(True):
        mdp, reward = bench.imitation_reference_mdp(jnp.float64)
        ref = np.asarray(bench._solve(mdp, jnp.asarray(reward, jnp.float64)))
    np.save(tmp_path / "D.npy", ref)
    out = bench.bench_planner(tasks=2, repeats=1, imitation_occupancy=str(tmp_path / "D.npy"))
    assert out["max_abs_diff_vs_imitation_float64"] < 1e-12
    assert 0 < out["max_abs_diff_vs_imitation"] < 1e-5
    assert 0 < out["max_abs_diff_batched_vs_imitation"] < 1e-5
    np.save(tmp_path / "bad.npy", ref[1:])
    with pytest.raises(ValueError, match=r"shape \(15, 400\), expected \(16, 400\)"):
        bench.bench_planner(tasks=2, repeats=1, imitation_occupancy=str(tmp_path / "bad.npy"))
    (tmp_path / "text.npy").write_text("not an array")
    with pytest.raises(ValueError, match=r"text.npy: not a .npy array"):
        bench.bench_planner(tasks=2, repeats=1, imitation_occupancy=str(tmp_path / "text.npy"))


def test_xla_counts_a_matmuls_flops_as_two_per_multiply_add():
    a = jnp.ones((64, 48))
    b = jnp.ones((48, 32))
    assert bench.xla_flops(lambda a, b: a @ b, a, b) == 2 * 64 * 48 * 32


def test_the_floor_bench_reports_every_piece_against_the_peaks():
    r = bench.bench_floor(size=64, repeats=1)
    assert r["peak_matmul_gflops"] > 0 and r["peak_conv_gflops"] > 0
    for piece in ("train", "adapt", "score"):
        assert r[f"{piece}_gflop"] > 0 and r[f"{piece}_s"] > 0
        assert r[f"{piece}_gflops"] == pytest.approx(r[f"{piece}_gflop"] / r[f"{piece}_s"])
    # The meta-gradient holds an adaptation step's work and more (its second order).
    assert r["train_gflop"] > 2 * r["adapt_gflop"]
    assert r["train_step_gflops"] == pytest.approx(
        r["train_gflop"] * 32 / r["train_step_s"])  # the cpu config's 32 slots
