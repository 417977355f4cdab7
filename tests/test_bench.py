"""The benchmarks' plumbing: what they time is what they say (no figure is checked)."""

import importlib.util
from pathlib import Path

import pytest

from jmandril import bench

ROOT = Path(__file__).resolve().parents[1]


def _shim():
    path = ROOT / "experiments" / "bench" / "torch_peer_widths.py"
    spec = importlib.util.spec_from_file_location("torch_peer_widths", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_peer_shim_changes_the_cnn_widths_and_nothing_else():
    mod = _shim()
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
