"""The multi-seed experiment (`experiment.train_runs`, `experiments/spriteworld/reproduce.py`):
tuning, kept seeds, packs."""

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from jmandril import config, evaluate, experiment, train
from jmandril.envs.spriteworld import methods
from spriteworld_helpers import fake_results, leaves, tiny_cfg


def test_train_runs_tunes_the_outer_rate_at_the_first_seed_and_names_every_run(
        tmp_path, monkeypatch):
    calls = []

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress, divergence):
        assert divergence == "stop"  # protocol v2 rule 4: a diverged run ends, its best stands
        calls.append((method, cfg.seed, cfg.outer_lr, cfg.spriteworld.d_tr, out))
        return {f"best_{methods.VAL_KEY}": 10.0 if cfg.outer_lr == 5e-4 else 7.0}

    monkeypatch.setattr(train, "train", fake_train)
    base = config.load("cpu")
    specs = methods.run_specs(base)
    assert [s.name for s in specs] == ["mandril_expert", "mandril_demos", "pretrain",
                                       "democond", "lstm"]
    runs = experiment.train_runs(base, specs, [1, 2], data_dir="d", out=str(tmp_path))
    # Tuned at the config's first seed (0) even when the seeds asked for are 1 and 2.
    tuned = [c for c in calls if c[1] == 0]
    assert sorted((c[0], c[2]) for c in tuned) == [("democond", 5e-4), ("democond", 1.5e-3),
                                                   ("lstm", 5e-4), ("lstm", 1.5e-3)]
    tuning = json.loads((tmp_path / "tuning.json").read_text())
    assert tuning["democond"]["picked"] == 1.5e-3 and tuning["lstm"]["seed"] == 0
    assert [Path(r).name for r in runs[2]] == ["mandril_expert", "mandril_demos", "pretrain",
                                               "democond-lr0.0015", "lstm-lr0.0015"]
    by_run = {Path(c[4]).relative_to(tmp_path).as_posix(): c for c in calls}
    assert by_run["seed1/mandril_demos"][3] == "demos"
    assert by_run["seed1/mandril_expert"][3] == by_run["seed1/pretrain"][3] == "expert"
    assert by_run["seed2/lstm-lr0.0015"][1:3] == (2, 1.5e-3)
    # Which form the tables call "mandril" is the config's D_tr; no run depends on it.
    assert methods.headline_names(base) == {"mandril_expert": "mandril"}
    flipped = base.replace(spriteworld=dataclasses.replace(base.spriteworld, d_tr="demos"))
    assert [(s.name, s.overrides) for s in methods.run_specs(flipped)] == \
        [(s.name, s.overrides) for s in specs]


def test_kept_seeds_complete_the_experiment_in_parts(tmp_path, monkeypatch):
    trained, evaluated = [], []

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress, divergence):
        assert divergence == "stop"  # protocol v2 rule 4: a diverged run ends, its best stands
        trained.append((cfg.seed, Path(out).name))
        return {f"best_{methods.VAL_KEY}": 10.0 if cfg.outer_lr == 5e-4 else 7.0}

    def fake_evaluate(runs, *, seed, **kw):
        evaluated.append(seed)
        return {**fake_results(seed, shift=1.0), "runs": runs}

    monkeypatch.setattr(train, "train", fake_train)
    monkeypatch.setattr(evaluate, "evaluate_runs", fake_evaluate)
    base = config.load("cpu")
    specs = methods.run_specs(base)
    keep = tmp_path / "keep"
    kw = dict(data_dir="d", specs=specs, demos=[1, 2], keep=str(keep), progress=False)
    # Part 1, on one machine: seed 0 (with the tuning runs) is kept.
    got = experiment.reproduce("cpu", out=str(tmp_path / "a"), seeds=[0], **kw)
    assert [r["seed"] for r in got] == [0] and evaluated == [0]
    assert {s for s, _ in trained} == {0} and len(set(trained)) == 7  # + 2 unpicked rates
    assert json.loads((keep / "tuning.json").read_text())["lstm"]["picked"] == 1.5e-3
    assert json.loads((keep / "seed0.json").read_text())["protocol"]["demos"] == [1, 2]
    # Part 2, elsewhere (a fresh OUT): seed 1 takes the kept picks, seed 0 is reused,
    # and the seeds returned (pooled) are both.
    trained.clear()
    got = experiment.reproduce("cpu", out=str(tmp_path / "b"), seeds=[1], **kw)
    assert [r["seed"] for r in got] == [0, 1] and evaluated == [0, 1]
    assert trained == [(1, "mandril_expert"), (1, "mandril_demos"), (1, "pretrain"),
                       (1, "democond-lr0.0015"), (1, "lstm-lr0.0015")]
    pooled = evaluate.pool_seeds(got)
    assert pooled["seeds"] == [0, 1]
    # Asking for a kept seed again recomputes nothing.
    trained.clear()
    experiment.reproduce("cpu", out=str(tmp_path / "c"), seeds=[0, 1], **kw)
    assert trained == [] and evaluated == [0, 1]
    # Kept results made otherwise are refused in one line, before any work.
    with pytest.raises(ValueError, match=r"seed0.json was made with another protocol "
                                         r"\(demos differ\)"):
        experiment.reproduce("cpu", out=str(tmp_path / "d"), seeds=[0], **{**kw, "demos": [1]})
    # A key added to the config since a seed was kept, at its default, changes nothing;
    # a kept seed made with another value of a key is refused, the key named.
    kept0 = json.loads((keep / "seed0.json").read_text())
    del kept0["protocol"]["config"]["spriteworld"]["lstm_hidden"]
    del kept0["protocol"]["config"]["l2"]
    del kept0["protocol"]["config"]["tune_inner_lrs"]  # a list-valued key, default []
    (keep / "seed0.json").write_text(json.dumps(kept0))
    evaluated.clear()
    experiment.reproduce("cpu", out=str(tmp_path / "c"), seeds=[0], **kw)
    assert evaluated == [] and trained == []  # reused, not recomputed
    kept0["protocol"]["config"]["inner_lr"] = 0.5
    (keep / "seed0.json").write_text(json.dumps(kept0))
    with pytest.raises(ValueError, match=r"another protocol \(config.inner_lr differ\)"):
        experiment.reproduce("cpu", out=str(tmp_path / "d"), seeds=[0], **kw)
    kept0["protocol"]["config"]["inner_lr"] = base.inner_lr
    (keep / "seed0.json").write_text(json.dumps(kept0))
    (keep / "seed1.json").write_text("{not json")
    with pytest.raises(ValueError, match="seed1.json is not a kept seed's results"):
        experiment.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    tuning = json.loads((keep / "tuning.json").read_text())
    tuning["lstm"]["picked"] = 0.1
    (keep / "tuning.json").write_text(json.dumps(tuning))
    (keep / "seed1.json").unlink()
    with pytest.raises(ValueError, match="holds no pick of 'lstm'"):
        experiment.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    assert trained == []
    # Damaged files are refused in one line too: the tuning, a seed's saved evaluation.
    (keep / "tuning.json").write_text("{not json")
    with pytest.raises(ValueError, match="tuning.json is not readable JSON; remove it to "
                                         "tune again"):
        experiment.reproduce("cpu", out=str(tmp_path / "d"), seeds=[1], **kw)
    (keep / "tuning.json").write_text(json.dumps({**tuning, "lstm": {
        **tuning["lstm"], "picked": 1.5e-3}}))
    saved = tmp_path / "f" / "seed1" / "eval" / "results.json"
    saved.parent.mkdir(parents=True)
    saved.write_text("[1, 2")
    with pytest.raises(ValueError, match="results.json is not readable JSON; remove it to "
                                         "evaluate that seed again"):
        experiment.reproduce("cpu", out=str(tmp_path / "f"), seeds=[1], **kw)


@pytest.mark.slow
def test_the_spriteworld_reproduce_command_trains_every_seed_pools_and_resumes(
        data_dir, tmp_path, capsys):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "experiments" / "spriteworld" / "reproduce.py"
    spec = importlib.util.spec_from_file_location("sw_reproduce", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "repro"
    sets = ["meta_steps=2", "batch_size=4", "val_tasks=2", "eval_every=2", "checkpoint_every=2",
            "adapt_steps=1", "scratch_steps=2", "scratch_score_steps=[0,1,2]", "task_chunk=2",
            "adapt_lrs=[0.001]", "scratch_lrs=[0.01]", "spriteworld.widths=[4,4,4,4]",
            "spriteworld.cond_demos=[1,2]", "spriteworld.lstm_hidden=4",
            "spriteworld.lstm_embedding=4", "spriteworld.cond_embedding=4"]
    argv = ["--data", str(data_dir), "--out", str(out), "--seeds", "0,1", "--demos", "1,2",
            "--keep", str(tmp_path / "keep"), "--page", str(tmp_path / "page.md")]
    argv += [x for item in sets for x in ("--set", item)]
    assert mod.main(argv) == 0
    assert sorted(p.name for p in (tmp_path / "keep").iterdir()) == [
        "seed0.json", "seed1.json", "tuning.json"]
    assert "[2] still to run" in (tmp_path / "page.md").read_text()  # the config has 0, 1, 2
    printed = capsys.readouterr().out
    assert "reproduce took" in printed and "the default is" in printed
    pooled = json.loads((out / "eval-all" / "results.json").read_text())
    assert pooled["seeds"] == [0, 1]
    assert set(pooled["methods"]) == {"mandril", "mandril_demos", "pretrain", "democond",
                                      "lstm", "scratch"}
    cell = pooled["methods"]["scratch"]["splits"]["test_new_positions"]["2"]
    assert len(cell["per_seed_evd_test_hard"]) == 2 and len(cell["tasks_evd_test_hard"]) == 2
    assert json.loads((out / "tuning.json").read_text())["lstm"]["seed"] == 0
    assert (out / "seed1" / "democond-lr0.0015").is_dir() != \
        (out / "seed1" / "democond-lr0.0005").is_dir()  # only the picked rate at seed 1
    for name in ("evd_test_env.png", "rewards.png"):
        assert (out / "eval-all" / name).stat().st_size > 0
    # A rerun reuses every run and every seed's evaluation, and gives the same pool.
    assert mod.main(argv) == 0
    rerun = capsys.readouterr().out
    assert not any(line.startswith("training ") for line in rerun.splitlines())  # none
    assert json.loads((out / "eval-all" / "results.json").read_text())["methods"] == \
        pooled["methods"]


def test_train_runs_trains_every_seed_with_the_v2_picks_and_reuses_the_first_seeds_run(
        tmp_path, monkeypatch):
    calls = []

    def fake_train(method, cfg, *, data_dir, out, resume, config_name, progress, divergence):
        assert divergence == "stop"  # protocol v2 rule 4: a diverged run ends, its best stands
        calls.append((Path(out).relative_to(tmp_path).as_posix(), cfg.seed, cfg.inner_lr,
                      cfg.inner_steps, cfg.outer_lr))
        return {f"best_{methods.VAL_KEY}": 1.0}

    monkeypatch.setattr(train, "train", fake_train)
    base = config.load("cpu_v2")
    specs = [s for s in methods.run_specs(base) if s.name.startswith("mandril")]
    picks = {"mandril_demos": {"picked": {"inner_lr": 3e-3, "inner_steps": 3, "outer_lr": 1.5e-3},
                               "run": str(tmp_path / "tune" / "r2-pick")}}
    experiment.train_runs(base, specs, [0, 1], data_dir="d", out=str(tmp_path), picks=picks)
    assert calls == [("seed0/mandril_expert", 0, base.inner_lr, 1, base.outer_lr),
                     ("tune/r2-pick", 0, 3e-3, 3, 1.5e-3),  # the pick's own rung-2 run
                     ("seed1/mandril_expert", 1, base.inner_lr, 1, base.outer_lr),
                     ("seed1/mandril_demos", 1, 3e-3, 3, 1.5e-3)]
    # The v2 config tunes both MandRIL forms on one grid and every other run's outer rate.
    grids = methods.tuning_grids(base)
    assert grids["mandril_demos"] == grids["mandril_expert"] == {
        "inner_lr": (3e-4, 1e-3, 3e-3), "inner_steps": (1, 3), "outer_lr": (5e-4, 1.5e-3)}
    assert sorted(grids) == sorted(s.name for s in methods.run_specs(base))
    assert grids["lstm_paper"] == {"outer_lr": (1e-4, 3e-4, 1e-3, 3e-3)}
    assert methods.tuning_grids(config.load("cpu")) == {}  # v1 tunes nothing this way


def test_a_packed_run_resumes_on_another_machine_as_if_never_moved(data_dir, tmp_path):
    cfg = tiny_cfg()
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(tmp_path / "a" / "m"),
                progress=False)
    out = tmp_path / "b"
    train.train("mandril", cfg, data_dir=str(data_dir), out=str(out / "seed0" / "m"),
                progress=False, stop_after=3)
    packed = experiment.pack_runs(str(out), str(tmp_path / "carried"))
    assert [p.relative_to(tmp_path).as_posix() for p in packed] == [
        "carried/seed0/m.tar.gz"]
    shutil.rmtree(out)  # the other machine has the pack alone
    carry = experiment.Carry(out, tmp_path / "carried")
    experiment._train_one("mandril", cfg, out / "seed0" / "m", str(data_dir), "", False, carry)
    _, _, pa = train.load_params(str(tmp_path / "a" / "m"), "latest")
    _, _, pb = train.load_params(str(out / "seed0" / "m"), "latest")
    for x, y in zip(leaves(pa), leaves(pb), strict=True):
        np.testing.assert_array_equal(x, y)
    # Finished now: packed only when asked for finished runs too, and the unfinished
    # state packed before is replaced by the finished run.
    assert experiment.pack_runs(str(out), str(tmp_path / "c")) == []
    assert not experiment._packed_finished(packed[0])
    assert experiment.pack_runs(str(out), str(tmp_path / "carried"), finished=True) == packed
    assert experiment._packed_finished(packed[0])
    assert len(experiment.pack_runs(str(out), str(tmp_path / "c"), finished=True)) == 1
    assert experiment.pack_runs(str(out), str(tmp_path / "c"), finished=True) == []  # kept
    # Of a run tuned already, only the pick's finished run is packed.
    tune = tmp_path / "t" / "seed0" / "tune" / "pretrain"
    for name in ("r1-a", "r2-a", "r2-b"):
        (tune / name).mkdir(parents=True)
        for f in ("run.json", "summary.json"):
            (tune / name / f).write_text("{}")
    packs = experiment.pack_runs(str(tmp_path / "t"), str(tmp_path / "tc"), finished=True,
                                 picked={"pretrain": str(tune / "r2-b")})
    assert [p.name for p in packs] == ["r2-b.tar.gz"]
    both = experiment.pack_runs(str(tmp_path / "t"), str(tmp_path / "td"), finished=True)
    assert [p.name for p in both] == ["r2-a.tar.gz", "r2-b.tar.gz"]  # not tuned yet: both
    # A damaged or hostile pack is refused in one line, naming it.
    from jmandril.io import DataError, unpack_dir

    bad = tmp_path / "bad.tar.gz"
    bad.write_bytes(b"not a tar")
    with pytest.raises(DataError, match="bad.tar.gz is not a packed run"):
        unpack_dir(bad, tmp_path / "x")
    import tarfile

    evil = tmp_path / "evil.tar.gz"
    with tarfile.open(evil, "w:gz") as tar:
        tar.add(tmp_path / "bad.tar.gz", arcname="../escape")
    with pytest.raises(DataError, match="members outside the run"):
        unpack_dir(evil, tmp_path / "y")
    assert not (tmp_path / "escape").exists() and not (tmp_path / "y").exists()



def test_a_longer_run_continues_a_finished_shorter_one_with_the_same_numbers(
        data_dir, tmp_path):
    from jmandril import train as train_lib

    short = tiny_cfg(meta_steps=4, eval_every=2, checkpoint_every=3)
    full = short.replace(meta_steps=8, patience=4)
    kw = dict(data_dir=str(data_dir), config_name="", progress=False)
    experiment._train_one("mandril", short, tmp_path / "r1", **kw)
    warm = experiment._train_one("mandril", full, tmp_path / "r2", **kw,
                                 start_from=str(tmp_path / "r1"))
    cold = experiment._train_one("mandril", full, tmp_path / "cold", **kw)
    rows = {name: (tmp_path / name / "metrics.jsonl").read_text() for name in ("r2", "cold")}
    assert rows["r2"] == rows["cold"] and len(rows["cold"].splitlines()) == 8
    assert {k: v for k, v in warm.items() if k != "seconds"} == {
        k: v for k, v in cold.items() if k != "seconds"}
    for which in ("best", "latest"):
        a, b = (train_lib.load_params(str(tmp_path / n), which)[2] for n in ("r2", "cold"))
        assert all((x == y).all() for x, y in zip(leaves(a), leaves(b), strict=True))
    # Not a shorter run of the same training: another rate, or one that stopped, or
    # whose last step is no validation step of the longer run, is not continued.
    other = full.replace(outer_lr=0.02)
    assert experiment._warm_start(tmp_path / "r1", tmp_path / "x", other) == 0
    assert experiment._warm_start(tmp_path / "r1", tmp_path / "x",
                                  full.replace(eval_every=3)) == 0
    assert experiment._warm_start(tmp_path / "cold", tmp_path / "x", full) == 0  # as long
    assert not (tmp_path / "x").exists()


def test_the_reproduce_commands_versus_table_is_checked_before_any_work(tmp_path, capsys):
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "experiments" / "spriteworld" / "reproduce.py"
    spec = importlib.util.spec_from_file_location("sw_reproduce_versus", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    data = tmp_path / "data"  # not generated: each refusal comes before any work
    (tmp_path / "bad.json").write_text("[1, 2")
    for argv, says in (
            (["--versus", str(tmp_path / "bad.json")], "--versus puts a table on the "
                                                       "results page: give --page too."),
            (["--versus", str(tmp_path / "bad.json"), "--page", str(tmp_path / "p.md")],
             f"--versus {tmp_path / 'bad.json'}: is not readable JSON."),
            (["--versus", str(tmp_path / "none.json"), "--page", str(tmp_path / "p.md")],
             f"--versus {tmp_path / 'none.json'}: cannot be read (No such file"),
            (["--ablation", "d_tset", "--keep", str(tmp_path / "k")],
             "--ablation: no ablation 'd_tset'; choose one of d_test."),
            (["--ablation", "d_test"], "--ablation keeps its results: give --keep DIR."),
            (["--only", "pretrain"], "--only goes with --tune-only or --train-only."),
            (["--check-cell", "mandril_demos", "--keep", str(tmp_path / "k")],
             "--check-cell takes RUN:DEMOS (e.g. mandril_demos:1) with --keep DIR, got "
             "'mandril_demos'."),
            (["--train-only", "--only", "pretrain,pretrian"],
             "--only: no run named ['pretrian']; the runs are mandril_expert, ")):
        with pytest.raises(SystemExit) as exc:
            mod.main(["--data", str(data), "--out", str(tmp_path / "out")] + argv)
        message = str(exc.value)
        assert message.startswith("spriteworld reproduce: error: " + says)
        assert "\n" not in message
    assert not data.exists() and not (tmp_path / "out").exists()


V2_TINY = ["meta_steps=4", "patience=2", "tune_rung_steps=2", "eval_every=2",
           "checkpoint_every=2", "batch_size=4", "val_tasks=2", "adapt_steps=1",
           "scratch_steps=2", "scratch_score_steps=[0,1,2]", "adapt_lrs=[0.001]",
           "scratch_lrs=[0.01]", "tune_inner_lrs=[0.001]", "tune_inner_steps=[1]",
           "tune_outer_lrs=[0.0005]", "baseline_outer_lrs=[0.001]", "task_chunk=2",
           "spriteworld.widths=[4,4,4,4]", "spriteworld.cond_demos=[1,2]",
           "spriteworld.val_demos=[1,2]", "spriteworld.lstm_hidden=4",
           "spriteworld.lstm_embedding=4", "spriteworld.cond_embedding=4",
           "spriteworld.paper_conditional=false"]


@pytest.mark.slow
def test_the_v2_experiment_tunes_trains_evaluates_and_writes_its_page_twice_alike(
        data_dir, tmp_path, capsys):
    """Protocol v2 end to end at a tiny size: tuning at seed 0 (successive halving with
    edge extension), the picks at seed 1, evaluation with rate and step extension, the
    pooled page with both MandRIL forms and v1's figures beside v2's; a rerun reuses
    every part and writes the same page and JSON, byte for byte."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "experiments" / "spriteworld" / "reproduce.py"
    spec = importlib.util.spec_from_file_location("sw_reproduce_v2", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    v1 = Path(__file__).resolve().parents[1] / "docs" / "results" / "spriteworld.json"
    page = tmp_path / "page.md"
    argv = ["--config", "cpu_v2", "--data", str(data_dir), "--out", str(tmp_path / "out"),
            "--seeds", "0,1", "--demos", "1,2", "--keep", str(tmp_path / "keep"),
            "--page", str(page), "--versus", str(v1)]
    argv += [x for item in V2_TINY for x in ("--set", item)]
    assert mod.main(argv) == 0
    picks = json.loads((tmp_path / "keep" / "tuning" / "picks.json").read_text())
    assert sorted(picks) == ["democond", "lstm", "mandril_demos", "mandril_expert", "pretrain"]
    assert sorted(p.name for p in (tmp_path / "keep").glob("seed*.json")) == [
        "seed0.json", "seed1.json"]
    text, head = page.read_text(), json.loads(page.with_name("page.json").read_text())
    assert "method minus mandril_expert" in text and "method minus mandril_demos" in text
    assert "## Protocol v1 beside v2" in text and "[2] still to run" in text
    assert "## What tuning picked" in text and "| pre-train + fine-tune | " in text
    assert f"`make check-v2 CELL={head['headline_mandril']}:1`" in text
    assert {c["method"] for c in head["cells"]} == {
        "mandril_expert", "mandril_demos", "pretrain", "democond", "lstm", "scratch"}
    assert head["headline_mandril"] in ("mandril_expert", "mandril_demos")
    # Every gradient method's picks say what was tried and under which step cap.
    assert {p["method"] for p in head["picks"]} == {"mandril_expert", "mandril_demos",
                                                    "pretrain", "scratch"}
    assert all(len(p["lrs_tried"]) >= 3 and p["steps_cap"] >= 1 for p in head["picks"])
    assert {(c["method"], c["seed"]) for c in head["training"]} >= {
        (m, s) for m in ("mandril_expert", "pretrain", "democond") for s in (0, 1)}
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in tmp_path.glob("page*")}
    assert mod.main(argv) == 0
    assert not any(line.startswith("training ") for line in capsys.readouterr().out.splitlines())
    assert {p.name: p.read_bytes() for p in tmp_path.glob("page*")} == before
    # The D_test ablation: the paper's MandRIL with mandril_demos' pick at seed 0, kept,
    # and printed beside mandril_demos task by task; a rerun trains nothing.
    ablation = argv + ["--ablation", "d_test"]
    for again in (False, True):
        assert mod.main(ablation) == 0
        printed = capsys.readouterr().out
        assert ("training mandril, seed 0" in printed) != again
        assert "mandril_demos_dtest_demos | " in printed and "method minus mandril_demos" in printed
    # The golden check of a kept cell: recomputed from its run's checkpoint, bitwise;
    # a kept file whose numbers this code does not make fails it.
    check = argv + ["--check-cell", "mandril_expert:2"]
    assert mod.main(check) == 0
    printed = capsys.readouterr().out
    assert printed.count("evd_test_hard bitwise equal") == 2 and "DIFFERS" not in printed
    seed0 = tmp_path / "keep" / "seed0.json"
    good = seed0.read_text()
    tampered = json.loads(good)
    cell = tampered["methods"]["mandril_expert"]["splits"]["test_new_sprites"]["2"]
    cell["tasks_evd_test_soft"][0] += 1e-3
    seed0.write_text(json.dumps(tampered))
    assert mod.main(check) == 1
    assert "test_new_sprites: " in (out := capsys.readouterr().out) and \
        "evd_test_soft DIFFERS" in out and "is NOT what this code makes" in out
    seed0.write_text(good)
    # Runs tuned already train a later seed alone while others may still be tuning.
    assert mod.main(argv + ["--train-only", "--only", "pretrain", "--seeds", "2"]) == 0
    assert [p.name for p in (tmp_path / "out" / "seed2").iterdir()] == ["pretrain"]
    kept = json.loads((tmp_path / "keep" / "ablations" / "mandril_demos_dtest_demos.json")
                      .read_text())
    assert kept["protocol"]["picked"] == picks["mandril_demos"]["picked"]
    assert kept["methods"]["mandril_demos_dtest_demos"]["config"]["spriteworld"]["d_test"] == \
        "other_env_demos"
