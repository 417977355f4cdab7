"""A property-based corpus of damaged data sets, from a small hand-rolled generator
(seeded, so a failure reproduces): manifests with keys dropped, types swapped and
values out of range or inconsistent with the arrays; npz members of the wrong dtype,
shape or range (the checksum updated, so the member checks themselves are exercised);
truncated and byte-flipped files. Each example goes through a command-line entry point
that reads the damaged file, and must end with exit status 2, one line on stderr that
names the data set and holds no traceback, and nothing new on disk.

`make test` runs 30 examples per entry point, drawn at random; the slow tier runs every
example the generators make."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from conftest import json_mutations
from jmandril import cli, io
from jmandril.envs.houses import dataset as houses_dataset


def member_mutations(arrays: dict[str, np.ndarray], ranged: dict[str, tuple]
                     ) -> list[tuple[str, callable]]:
    """Mutations of an npz's members: each dropped, cast to another dtype, cut by a row,
    given an extra axis, and (where a range applies) given one value outside it."""
    out = []
    for name, a in arrays.items():
        other = np.float64 if a.dtype.kind == "f" else np.int32 if a.dtype != np.int32 \
            else np.int64
        out += [(f"drop {name}", lambda d, n=name: d.pop(n)),
                (f"{name} as {np.dtype(other)}", lambda d, n=name, o=other: d.update(
                    {n: d[n].astype(o)})),
                (f"{name} short by a row", lambda d, n=name: d.update({n: d[n][:-1]})),
                (f"{name} with an extra axis", lambda d, n=name: d.update({n: d[n][..., None]}))]
        if name in ranged:
            for bad in ranged[name]:
                def put(d, n=name, b=bad):
                    a = d[n].copy()
                    a.flat[a.size // 2] = b
                    d[n] = a
                out.append((f"{name} holds {bad}", put))
    return out


_SW_RANGES = {"units": [-1, 999], "cost": [3.0, np.nan, 9.0], "init": [np.nan, 2.0, -0.5],
              "tiles": [-1, 99], "expert_values": [np.nan, np.inf],
              "expert_visitations": [np.nan, -0.5, 2.0], "demo_states": [-1, 400],
              "demo_actions": [-1, 8]}
_HOUSES_RANGES = {"house": [-1, 9999], "kind": [-1, 3], "obj": [-2, 99],
                  "init": [np.nan, 2.0, -0.5], "expert_success": [np.nan, 1.5],
                  "demo_states": [-1, 30000], "demo_actions": [-1, 5],
                  "cls": [61, 200], "room": [-2, 120], "room_types": [-2, 99],
                  "panorama": [61, 255]}


def file_mutations(raw: bytes, rng) -> list[tuple[str, callable]]:
    """A file truncated at a random length (0 included) and one random byte flipped."""
    cut = int(rng.integers(0, len(raw)))
    at = int(rng.integers(0, len(raw)))
    flipped = bytearray(raw)
    flipped[at] ^= 0xFF
    return [(f"truncated to {cut} bytes", lambda: raw[:cut]),
            (f"byte {at} flipped", lambda: bytes(flipped))]


# Entry points: (name, argv builder (data, sandbox, config) -> argv, files it reads).
_SW_ENTRIES = {
    "train": (lambda d, o, c: ["train", "--method", "mandril", "--config", c, "--data", d,
                               "--out", f"{o}/run"], ("meta_train.npz", "meta_val.npz")),
    "evaluate": (lambda d, o, c: ["evaluate", "--scratch-config", c, "--data", d, "--out",
                                  f"{o}/eval"],
                 ("meta_val.npz", "test_new_positions.npz", "test_new_sprites.npz")),
    "show": (lambda d, o, c: ["show", "spriteworld", d, "--split", "test_new_sprites",
                              "--tasks", "2", "--out", f"{o}/x.png"], ("test_new_sprites.npz",)),
}
_HOUSES_ENTRIES = {
    "train": (lambda d, o, c: ["train", "--method", "mandril", "--config", c, "--data", d,
                               "--out", f"{o}/run"], ("houses.npz", "train.npz")),
    "evaluate": (lambda d, o, c: ["evaluate", "--scratch-config", c, "--data", d, "--out",
                                  f"{o}/eval"],
                 ("houses.npz", "train.npz", "test.npz", "unseen.npz")),
    "show": (lambda d, o, c: ["show", "houses", d, "--split", "unseen", "--out", f"{o}/x.png"],
             ("houses.npz", "unseen.npz")),
}


def _set_digest(manifest: dict, file: str, digest: str) -> None:
    if "files" in manifest:  # Houses
        manifest["files"][file] = digest
    else:
        manifest["splits"][file.removesuffix(".npz")]["sha256"] = digest


def _examples(data: Path, entries: dict, shape_fields: set[str], ranged: dict, rng, count: int):
    """`count` examples per entry point, drawn without replacement where possible:
    (entry, label, apply(root)) with apply writing the damage into a copy of `data`."""
    manifest = json.loads((data / "manifest.json").read_text())
    for entry, (_, files) in entries.items():
        pool = []
        for label, mutate in json_mutations(manifest, shape_fields, files):
            def apply(root, mutate=mutate):
                broken = json.loads(json.dumps(manifest))
                mutate(broken)
                (root / "manifest.json").write_text(json.dumps(broken))
            pool.append((f"manifest: {label}", apply))
        for file in files:
            with np.load(data / file) as z:
                arrays = {k: z[k] for k in z.files}
            for label, mutate in member_mutations(arrays, ranged):
                def apply(root, file=file, mutate=mutate, arrays=arrays):
                    changed = dict(arrays)
                    mutate(changed)
                    digest = io.write_npz(root / file, changed)
                    fixed = json.loads(json.dumps(manifest))
                    _set_digest(fixed, file, digest)  # past the checksum, to the member checks
                    (root / "manifest.json").write_text(json.dumps(fixed))
                pool.append((f"{file}: {label}", apply))
        for file in (*files, "manifest.json"):
            for label, damaged in file_mutations((data / file).read_bytes(), rng):
                pool.append((f"{file}: {label}",
                             lambda root, f=file, d=damaged: (root / f).write_bytes(d())))
        for i in rng.permutation(len(pool))[:count]:
            yield entry, *pool[i]


def _run_corpus(data: Path, entries: dict, config_file: Path, shape_fields, ranged, tmp_path,
                capsys, count: int, seed: int) -> int:
    rng = np.random.default_rng(seed)
    root = tmp_path / "data"
    sandbox = tmp_path / "sandbox"
    sandbox.mkdir()
    n = 0
    for entry, label, apply in _examples(data, entries, shape_fields, ranged, rng, count):
        if root.exists():
            shutil.rmtree(root)
        shutil.copytree(data, root)
        apply(root)
        before = sorted(tmp_path.rglob("*"))
        argv = entries[entry][0](str(root), str(sandbox), str(config_file))
        code = cli.main(argv)
        err = capsys.readouterr().err
        case = (entry, label, err)
        assert code == 2, case
        assert err.count("\n") == 1 and "Traceback" not in err, case
        assert str(root) in err, case  # it names the data set, not an internal error
        assert sorted(tmp_path.rglob("*")) == before, case  # nothing written
        n += 1
    return n


def _tiny_sw_config(path: Path) -> Path:
    cfg = dict(batch_size=4, meta_steps=2, eval_every=2, checkpoint_every=1, val_tasks=4,
               spriteworld={"widths": [4, 4, 4, 4]})
    path.write_text(json.dumps(cfg))
    return path


def _tiny_houses_config(path: Path) -> Path:
    from jmandril import config

    base = config.load("houses_cpu").to_json()
    base.update(batch_size=2, meta_steps=2, eval_every=2, checkpoint_every=1, val_tasks=2,
                task_chunk=2, adapt_steps=2, scratch_steps=2)
    path.write_text(json.dumps(base))
    return path


@pytest.fixture(scope="module")
def houses_tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus") / "houses"
    houses_dataset.generate(root, seed=1, preset="tiny", progress=False)
    return root


_SW_SHAPES = {"num_tasks", "num_demos", "horizon", "grid"}
_HOUSES_SHAPES = {"num_envs", "num_houses", "house_size", "horizon", "num_demos",
                  "num_classes"}


def _sw(data_dir, tmp_path, capsys, count, seed):
    config_file = _tiny_sw_config(tmp_path.parent / f"{tmp_path.name}-sw.json")
    return _run_corpus(data_dir, _SW_ENTRIES, config_file, _SW_SHAPES, _SW_RANGES, tmp_path,
                       capsys, count, seed)


def _houses(data, tmp_path, capsys, count, seed):
    config_file = _tiny_houses_config(tmp_path.parent / f"{tmp_path.name}-houses.json")
    return _run_corpus(data, _HOUSES_ENTRIES, config_file, _HOUSES_SHAPES, _HOUSES_RANGES,
                       tmp_path, capsys, count, seed)


def test_damaged_spriteworld_data_is_refused_in_one_line_by_every_entry_point(
        data_dir, tmp_path, capsys):
    assert _sw(data_dir, tmp_path, capsys, count=30, seed=0) == 90


def test_damaged_houses_data_is_refused_in_one_line_by_every_entry_point(
        houses_tiny, tmp_path, capsys):
    assert _houses(houses_tiny, tmp_path, capsys, count=30, seed=0) == 90


@pytest.mark.slow
def test_every_example_of_the_corpus(data_dir, houses_tiny, tmp_path, capsys):
    (tmp_path / "sw").mkdir()
    (tmp_path / "houses").mkdir()
    # Every mutation the generators make, through every entry point that reads it.
    assert _sw(data_dir, tmp_path / "sw", capsys, count=10**6, seed=1) > 600
    assert _houses(houses_tiny, tmp_path / "houses", capsys, count=10**6, seed=1) > 900


@pytest.mark.slow  # one evaluation process per kind of checkpoint file
def test_every_truncated_checkpoint_file_is_refused_in_one_line_or_not_needed(data_dir, tmp_path):
    import re
    import subprocess
    import sys

    run = tmp_path / "run"
    config_file = _tiny_sw_config(tmp_path / "tiny.json")
    assert cli.main(["train", "--method", "mandril", "--config", str(config_file), "--data",
                     str(data_dir), "--out", str(run)]) == 0

    def evaluate(run_dir):  # -> the process; the numbers in OUT/results.json
        return subprocess.run(
            [sys.executable, "-m", "jmandril.cli", "evaluate", str(run_dir), "--no-scratch",
             "--data", str(data_dir), "--demos", "1", "--out", str(tmp_path / "eval")],
            capture_output=True, text=True, timeout=300)

    assert evaluate(run).returncode == 0
    def numbers():  # every method's figures, less the run's path
        methods = json.loads((tmp_path / "eval" / "results.json").read_text())["methods"]
        return {m: {k: v for k, v in r.items() if k != "run"} for m, r in methods.items()}

    intact = numbers()
    shutil.rmtree(tmp_path / "eval")
    # One file of each kind: the data files of one directory differ only by their hash.
    kinds = {}
    for p in sorted((run / "checkpoints" / "best").rglob("*")):
        if p.is_file() and p.stat().st_size > 16:
            kinds.setdefault((p.parent, re.sub(r"^[0-9a-f]{32}$", "<hash>", p.name)),
                             p.relative_to(run))
    refused = 0
    for name in kinds.values():
        damaged = tmp_path / "damaged"
        shutil.rmtree(damaged, ignore_errors=True)
        shutil.copytree(run, damaged)
        (damaged / name).write_bytes((damaged / name).read_bytes()[:10])
        proc = evaluate(damaged)
        lines = [x for x in proc.stderr.splitlines() if "evaluating" not in x]
        assert "Traceback" not in proc.stderr, (name, proc.stderr)  # not even at exit
        if proc.returncode == 0:  # a file the restore does not read: the same numbers
            assert numbers() == intact, name
            shutil.rmtree(tmp_path / "eval")
            continue
        assert proc.returncode == 2 and len(lines) == 1, (name, proc.stderr)
        assert f"{damaged}: the best checkpoint (step 2) cannot be read" in lines[0], lines
        assert not (tmp_path / "eval").exists()
        refused += 1
    assert refused >= 3, (refused, list(kinds.values()))  # the arrays and their metadata


def test_jmandril_debug_shows_the_traceback_for_a_bug_report(tmp_path, monkeypatch, capsys):
    argv = ["show", "spriteworld", str(tmp_path / "nowhere"), "--out", str(tmp_path / "x.png")]
    assert cli.main(argv) == 2
    assert "is not a SpriteWorld data set" in capsys.readouterr().err
    monkeypatch.setenv("JMANDRIL_DEBUG", "1")
    with pytest.raises(io.DataError, match="is not a SpriteWorld data set"):
        cli.main(argv)
