"""Successive halving (protocol v2 rule 3), with a stand-in for training: which
candidates train at which rung, the edge extension, the pick, and the kept records."""

import json
from pathlib import Path

import pytest

from jmandril import config, tuning


def _fake_train(scores: dict, calls: list):
    """A train_fn whose best validation score is scores[(inner_lr, outer_lr, rung steps)]."""
    def train_fn(cfg, run_dir, start_from=None):
        # Rung 2 is offered the candidate's rung-1 run to continue.
        assert (start_from is None) == (Path(run_dir).name[:2] == "r1"), (run_dir, start_from)
        assert start_from is None or Path(start_from).name == "r1" + Path(run_dir).name[2:]
        calls.append((cfg.inner_lr, cfg.outer_lr, cfg.meta_steps, cfg.patience, run_dir))
        return {"best_val_evd_test_hard": scores(cfg), "best_step": cfg.meta_steps,
                "finished_step": cfg.meta_steps, "seconds": 0.0}
    return train_fn


BASE = config.Config().replace(meta_steps=4500, patience=1000, tune_rung_steps=500)


def test_next_rate_walks_the_half_decade_grid():
    assert tuning.next_rate(1e-3, "low") == 3e-4
    assert tuning.next_rate(3e-4, "low") == 1e-4
    assert tuning.next_rate(1e-3, "high") == 3e-3
    assert tuning.next_rate(3e-3, "high") == 1e-2
    assert tuning.next_rate(1.5e-3, "high") == pytest.approx(4.5e-3)  # off the grid: x3


def test_halving_trains_every_candidate_then_the_best_third_to_the_budget(tmp_path):
    calls = []
    # Lower inner_lr is better at rung 1; at the full budget the order flips.
    def score(cfg):
        return cfg.inner_lr * 1e3 if cfg.meta_steps == 500 else -cfg.inner_lr * 1e3
    grid = {"inner_lr": (1e-3, 3e-3, 1e-2), "outer_lr": (1e-4,)}
    out = tuning.successive_halving(BASE, "m", grid, keep=str(tmp_path / "keep"),
                                    out=str(tmp_path / "runs"),
                                    train_fn=_fake_train(score, calls), val_key="val_evd_test_hard",
                                    progress=False)
    rung1 = [(lr, o) for lr, o, steps, pat, _ in calls if steps == 500]
    # The grid, then the low edge extended twice (1e-3 -> 3e-4 -> 1e-4), no further.
    assert rung1 == [(1e-3, 1e-4), (3e-3, 1e-4), (1e-2, 1e-4), (3e-4, 1e-4), (1e-4, 1e-4)]
    assert all(pat == 0 for _, _, steps, pat, _ in calls if steps == 500)
    rung2 = [(lr, steps, pat) for lr, _, steps, pat, _ in calls if steps != 500]
    assert rung2 == [(1e-4, 4500, 1000), (3e-4, 4500, 1000)]  # ceil(5 / 3) = 2 finalists
    assert out["picked"] == {"inner_lr": 3e-4, "outer_lr": 1e-4}  # rung 2 decides
    assert out["at_limit"] is False  # 3e-4 is interior among the rates tried
    assert out["run"].endswith("r2-inner_lr0.0003-outer_lr0.0001")


def test_a_pick_on_an_edge_after_the_limit_is_at_limit(tmp_path):
    calls = []
    out = tuning.successive_halving(
        BASE, "m", {"outer_lr": (1e-3, 3e-3)}, keep=str(tmp_path), out=str(tmp_path / "r"),
        train_fn=_fake_train(lambda cfg: cfg.outer_lr, calls), val_key="val_evd_test_hard",
        progress=False)
    assert out["picked"] == {"outer_lr": 1e-4} and out["at_limit"] is True
    assert sorted(out["rungs"]["1"]) == sorted(
        ["outer_lr0.001", "outer_lr0.003", "outer_lr0.0003", "outer_lr0.0001"])


def test_kept_records_are_reused_and_a_changed_config_is_refused(tmp_path):
    calls = []
    kw = dict(keep=str(tmp_path / "keep"), out=str(tmp_path / "r"), val_key="val_evd_test_hard",
              progress=False)
    grid = {"outer_lr": (1e-4, 3e-4, 1e-3)}
    score = lambda cfg: abs(cfg.outer_lr - 3e-4)  # noqa: E731 (interior: no extension)
    first = tuning.successive_halving(BASE, "m", grid, train_fn=_fake_train(score, calls), **kw)
    assert len(calls) == 4  # 3 at rung 1, ceil(3 / 3) = 1 at rung 2
    again = tuning.successive_halving(BASE, "m", grid, train_fn=_fake_train(score, calls), **kw)
    assert len(calls) == 4 and again == first  # nothing trained twice
    record = json.loads((tmp_path / "keep" / "m" / "r2-outer_lr0.0003.json").read_text())
    assert record["config"]["meta_steps"] == 4500 and record["best_val"] == 0.0
    with pytest.raises(ValueError, match="made with another config"):
        tuning.successive_halving(BASE.replace(batch_size=8), "m", grid,
                                  train_fn=_fake_train(score, calls), **kw)
    (tmp_path / "keep" / "m" / "r1-outer_lr0.0001.json").write_text("{broken")
    with pytest.raises(ValueError, match="is not a tuning record"):
        tuning.successive_halving(BASE, "m", grid, train_fn=_fake_train(score, calls), **kw)
