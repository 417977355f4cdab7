"""Configs: the shipped ones load, and bad ones are refused by key, in one line."""

import dataclasses
import json

import pytest

from jmandril import config


def test_shipped_configs_load_and_bad_configs_are_rejected_by_key(tmp_path):
    assert {"cpu", "paper", "houses_cpu", "houses_paper"} <= set(config.available())
    assert config.load("paper").spriteworld.widths == (256, 128, 64, 64)
    assert config.load("cpu", meta_steps=5).meta_steps == 5
    assert config.load("cpu", spriteworld={"d_tr": "demos"}).spriteworld.d_tr == "demos"
    assert config.load("cpu", spriteworld={"d_tr": "demos"}).spriteworld.widths == (64, 64, 32, 32)
    for name in config.available():  # a description says what it is for, briefly
        assert 0 < len(config.load(name).description) < 600
    cases = {
        "unknown config": lambda: config.load("nope"),
        r"unknown keys \['innr_steps'\]": lambda: config.from_dict({"innr_steps": 2}),
        r"section keys are written \['spriteworld.widths'\]":
            lambda: config.from_dict({"widths": [4, 4, 4, 4], "spriteworld": {}}),
        r"unknown keys \['spriteworld.width'\]":
            lambda: config.from_dict({"spriteworld": {"width": 4}}),
        "spriteworld.d_tr must be one of": lambda: config.from_dict({"spriteworld": {"d_tr": "x"}}),
        "section 'spriteworld' is for env 'spriteworld'":
            lambda: config.from_dict({"env": "houses", "spriteworld": {}}),
        "batch_size must be an int, got '8'": lambda: config.from_dict({"batch_size": "8"}),
        "batch_size must be an int, got 8.5": lambda: config.from_dict({"batch_size": 8.5}),
        "first_order must be true or false, got 'no'":
            lambda: config.from_dict({"first_order": "no"}),
        "inner_lr must be a finite number > 0, got inf":
            lambda: config.from_dict({"inner_lr": float("inf")}),
        r"spriteworld.widths must be a list of 4 ints":
            lambda: config.from_dict({"spriteworld": {"widths": [4, 4]}}),
        "houses must be a section": lambda: config.from_dict({"env": "houses", "houses": 3}),
        "a config is a JSON object": lambda: config.from_dict([1, 2]),
        r"sets \['param_ema'\], removed from jmandril":
            lambda: config.from_dict({"param_ema": 0.9, "widths": [4, 4, 4, 4]}),
        "adapt_lrs must be a list of numbers": lambda: config.from_dict({"adapt_lrs": 0.01}),
        r"seeds must be distinct ints >= 0, got \[1, 1\]":
            lambda: config.from_dict({"seeds": [1, 1]}),
        "seeds must be a list of ints": lambda: config.from_dict({"seeds": 3}),
        r"scratch_score_steps must be increasing step counts in \[0, scratch_steps = 20\]":
            lambda: config.from_dict({"scratch_steps": 20, "scratch_score_steps": [0, 30]}),
        "scratch_score_steps must be increasing":
            lambda: config.from_dict({"scratch_score_steps": [5, 2]}),
        r"train_demos_max \(2\) must be 0 or >= train_demos \(3\)":
            lambda: config.from_dict({"train_demos": 3, "spriteworld": {"train_demos_max": 2}}),
        r"cond_demos must be \[min, max\] with 1 <= min <= max, got \[5, 2\]":
            lambda: config.from_dict({"spriteworld": {"cond_demos": [5, 2]}}),
        "cond_demos must be a list of 2 ints":
            lambda: config.from_dict({"spriteworld": {"cond_demos": [1, 2, 3]}}),
        "cond_outer_lrs must be distinct finite step sizes":
            lambda: config.from_dict({"spriteworld": {"cond_outer_lrs": [1e-3, 1e-3]}}),
    }
    assert config.load("cpu").train_seeds == (0, 1, 2)
    assert config.from_dict({"seed": 7}).train_seeds == (7,)
    for message, make in cases.items():
        with pytest.raises(config.ConfigError, match=message):
            make()
    for bad_rates in ([0.01, 0.01], [0.0], [float("nan")]):
        with pytest.raises(ValueError, match="scratch_lrs must be distinct finite step sizes"):
            config.from_dict({"scratch_lrs": bad_rates})
    with pytest.raises(ValueError, match="scratch_lrs must be a list of numbers"):
        config.from_dict({"scratch_lrs": [True]})
    # A run.json written before sections (flat keys at their defaults for removed knobs)
    # still reads as the same config.
    old = {"widths": [8, 8, 4, 4], "d_tr": "expert", "param_ema": 0.0, "augment": "none",
           "momentum": 0.5, "batch_size": 4}
    cfg = config.from_dict(old)
    assert cfg.spriteworld.widths == (8, 8, 4, 4) and cfg.spriteworld.d_tr == "expert"
    assert cfg.houses == config.HousesConfig() and cfg.batch_size == 4
    assert config.from_dict(cfg.to_json()) == cfg and "houses" not in cfg.to_json()
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        config.load(str(bad))
    bad.write_text("[1]")
    with pytest.raises(ValueError, match="a config is a JSON object"):
        config.load(str(bad))
    assert config.parse_overrides(["spriteworld.widths=[8,8,4,4]", "seed=3", "env=houses"]) == {
        "spriteworld": {"widths": [8, 8, 4, 4]}, "seed": 3, "env": "houses"}


def _bad_values(tp) -> list:
    """Values of the wrong type for a config field of type `tp` (every one must be
    refused), from a small hand-rolled generator: the corpus of type errors."""
    import typing

    if typing.get_origin(tp) is tuple:
        return [3, "x", ["x"], [True], {"a": 1}]
    return {int: ["x", 1.5, True, [1], None], float: ["x", True, [0.1], None],
            bool: ["no", 1, 0.0, None], str: [3, True, ["x"], None]}[tp]


def test_every_config_key_refuses_values_of_the_wrong_type_in_one_line(tmp_path, capsys):
    import typing

    from jmandril import cli

    cases = []
    for cls, prefix in ((config.Config, ""), (config.SpriteWorldConfig, "spriteworld."),
                        (config.HousesConfig, "houses.")):
        for name, tp in typing.get_type_hints(cls).items():
            if dataclasses.is_dataclass(tp):
                continue
            cases += [(prefix + name, bad) for bad in _bad_values(tp)]
    # And values of the right type out of range, per key that has a range.
    cases += [("batch_size", 0), ("meta_steps", -1), ("outer_lr", 0.0), ("inner_lr", 1e999),
              ("l2", -0.1), ("clip_norm", float("nan")), ("task_chunk", 3), ("env", "gym"),
              ("task_map", "pmap"), ("seeds", [0, 0]), ("seeds", [-1]),
              ("scratch_score_steps", [0, 999]), ("adapt_lrs", [0.1, -0.1]),
              ("spriteworld.widths", [4, 4, 0, 4]), ("spriteworld.d_tr", "all"),
              ("spriteworld.cond_demos", [0, 3]), ("spriteworld.train_demos_max", -1),
              ("houses.momentum", 1.0), ("houses.bc_lr", 0.0), ("seed", -1)]
    assert len(cases) > 150
    out = tmp_path / "run"
    for key, bad in cases:
        value = json.dumps(bad) if bad is not None else "null"
        name = "houses_cpu" if key.startswith("houses.") else "cpu"
        code = cli.main(["train", "--method", "mandril", "--config", name, "--data",
                         str(tmp_path), "--out", str(out), "--set", f"{key}={value}"])
        err = capsys.readouterr().err
        assert code == 2, (key, bad)
        assert err.count("\n") == 1 and "Traceback" not in err, (key, bad, err)
        assert key.split(".")[-1] in err, (key, bad, err)  # the message names the key
        assert not out.exists(), (key, bad)

