"""Bad input at the Python API, the gym adapters and the CLI's remaining options: each is
refused in one line that names it (beside tests/test_corpus.py's files)."""

import json

import jax
import numpy as np
import pytest

from jmandril import cli
from jmandril import prior as P
from jmandril.envs import gym as G


@pytest.mark.parametrize("call,match", [
    (lambda: G.from_toy_text(42, horizon=5),
     "env must be a gymnasium environment or its id .a str., got a int"),
    (lambda: G.from_minigrid(None, horizon=5),
     "env must be a gymnasium environment or its id .a str., got a NoneType"),
    (lambda: P.PriorConfig(inner_lr="0.1"), "PriorConfig.inner_lr must be a finite number"),
    (lambda: P.PriorConfig(outer_lr=True), "PriorConfig.outer_lr must be a finite number"),
    (lambda: P.PriorConfig(batch_size=True), "PriorConfig.batch_size must be an int >= 1"),
    (lambda: P.PriorConfig(clip_norm="1"), "PriorConfig.clip_norm must be None or a finite"),
    (lambda: P.fit_prior([], None, P.PriorConfig(), jax.random.key(0)),
     "a task family needs at least 2 tasks, got 0"),
])
def test_python_calls_refuse_bad_values_by_name(call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call()


def test_demos_back_to_trajectories_refuse_actions_out_of_range_or_not_integers():
    g = G.from_toy_text("FrozenLake-v1", horizon=5)
    states = np.zeros((1, 6), np.int64)
    for acts, match in (([[99, 0, 0, 0, 0]], r"demo 0, step 0: action 99 is not an action"),
                        ([[0, -1, 0, 0, 0]], r"demo 0, step 1: action -1 is not an action"),
                        ([[0.0, np.nan, 0, 0, 0]], "actions must hold integers")):
        with pytest.raises(G.TrajectoryError, match=match):
            G.to_trajectories(g, states, np.asarray(acts))


def test_a_task_with_nan_inputs_is_named_not_blamed_on_the_rates():
    import jax.numpy as jnp
    from flax import linen as nn

    from jmandril import mdp as mdp_lib

    mdp = mdp_lib.grid_mdp(3, 3, moves=4, horizon=2, stay=True, init=np.full(9, 1 / 9),
                           dtype=jnp.float32)
    demos = np.zeros((2, 3), np.int32)
    good = P.Task(mdp, jnp.ones((9, 2)), demos)
    bad = P.Task(mdp, jnp.ones((9, 2)).at[3, 1].set(jnp.nan), demos)
    with pytest.raises(ValueError, match="task 1's inputs hold a non-finite value"):
        P.fit_prior([good, bad], nn.Dense(1), P.PriorConfig(), jax.random.key(0))


def test_cli_options_out_of_range_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["serve", str(tmp_path), "--port", "70000"])
    assert info.value.code == 2
    assert "--port: must be an int in [0, 65535], got 70000" in capsys.readouterr().err
    assert cli.main(["bench", "meta-step", "--devices", ""]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("jmandril bench: error: --devices takes comma-separated counts such as "
                   "1,2,4,8, got ''.")
    run = tmp_path / "run"
    run.mkdir()
    (run / "run.json").write_text(json.dumps({"config": {"env": "spriteworld"}}))
    assert cli.main(["evaluate", str(run), "--scratch-config", "houses_cpu", "--out",
                     str(tmp_path / "eval")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["jmandril evaluate: error: --scratch-config is a houses config and the "
                   "runs are spriteworld runs; give a config of their environment."]
    assert not (tmp_path / "eval" / "results.json").exists()
