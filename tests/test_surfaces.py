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


def _bad_counts():
    return [-1, -(2**40), 1.5, "3", None, True, float("nan"), float("inf"), [1],
            np.float32(2.0)]


def _bad_rates():
    return [0, 0.0, -0.1, float("nan"), float("inf"), "0.1", None, True, [0.1]]


def _bad_demos(mdp, demos, rng) -> list[tuple[str, object]]:
    """Demos [K, T+1] made bad: whole-array kinds, then seeded states out of range and
    seeded moves that no action makes."""
    out = [("float", demos.astype(np.float32)), ("bool", demos.astype(bool)),
           ("1-D", demos[0]), ("3-D", demos[None]), ("str", "x"), ("empty", demos[:0]),
           ("short", demos[:, :-1]), ("long", np.concatenate([demos, demos[:, :1]], 1)),
           ("nan", np.where(demos == 0, np.nan, demos)), ("ragged", [list(demos[0]), [4]])]
    K, T1 = demos.shape
    S = mdp.num_states
    nxt = np.asarray(mdp.next_state)
    for k in range(8):
        d = demos.copy()
        d[rng.integers(K), rng.integers(T1)] = rng.choice([-1, S, 99, -(2**31), 2**31 - 1])
        out.append((f"state out of range {k}", d))
    for k in range(8):
        d = demos.copy()
        i, t = rng.integers(K), 1 + rng.integers(T1 - 1)
        d[i, t] = rng.choice(np.setdiff1d(np.arange(S), nxt[d[i, t - 1]]))
        out.append((f"impossible move {k}", d))
    return out


def _refused(call, name: str) -> str:
    try:
        call()
    except (ValueError, TypeError) as err:
        return "" if "\n" not in str(err) and name in str(err) else f"{type(err).__name__}: {err}"
    return "accepted"


def test_a_seeded_corpus_of_bad_python_calls_is_refused_in_one_line_naming_the_argument():
    from flax import linen as nn

    from jmandril import mdp as mdp_lib

    rng = np.random.default_rng(0)
    mdp = mdp_lib.grid_mdp(3, 3, moves=4, horizon=2, stay=True, init=np.full(9, 1 / 9),
                           dtype=np.float32)
    inputs, demos, net = np.eye(9, dtype=np.float32), np.array([[0, 1, 2], [4, 4, 5]]), \
        nn.Dense(1)
    task = P.Task(mdp, inputs, demos)
    prior = P.Prior(reward_net=net, params=net.init(jax.random.key(0), inputs),
                    config=P.PriorConfig(), losses=np.zeros(0))
    one = P.PriorConfig(meta_steps=1, batch_size=2, train_demos=1)
    key = jax.random.key(0)
    calls = []
    for v in _bad_counts():
        calls.append((f"maxent_irl steps={v!r}", "steps",
                      lambda v=v: P.maxent_irl(net, task, key=key, steps=v)))
        if v is not None:  # adapt's None is its default, the prior's inner steps
            calls.append((f"adapt steps={v!r}", "steps",
                          lambda v=v: P.adapt(prior, task, steps=v)))
        calls += [(f"PriorConfig {f}={v!r}", f, lambda f=f, v=v: P.PriorConfig(**{f: v}))
                  for f in ("meta_steps", "batch_size", "inner_steps", "train_demos")]
        calls.append((f"from_toy_text horizon={v!r}", "horizon",
                      lambda v=v: G.from_toy_text("FrozenLake-v1", horizon=v)))
    for v in _bad_rates():
        calls.append((f"maxent_irl lr={v!r}", "lr",
                      lambda v=v: P.maxent_irl(net, task, key=key, lr=v)))
        if v is not None:
            calls.append((f"adapt lr={v!r}", "lr", lambda v=v: P.adapt(prior, task, lr=v)))
        calls += [(f"PriorConfig {f}={v!r}", f, lambda f=f, v=v: P.PriorConfig(**{f: v}))
                  for f in ("inner_lr", "outer_lr")]
    for what, d in _bad_demos(mdp, demos, rng):
        calls += [(f"adapt demos {what}", "demos", lambda d=d: P.adapt(prior, task, d)),
                  (f"fit_prior demos {what}", "task 1's demos", lambda d=d: P.fit_prior(
                      [task, P.Task(mdp, inputs, d)], net, one, key, progress=False))]
    g = G.from_toy_text("FrozenLake-v1", horizon=5)
    policy = G.policy(g, np.zeros(g.num_states, np.float32))
    for v in (-1, g.num_states, 1.5, "3", None, True, [0, 1], np.array([[0]])):
        calls.append((f"predict obs={v!r}", "obs", lambda v=v: policy.predict(v)))
    for v in (np.zeros(3), np.full(g.num_states, np.nan), "x", None,
              np.zeros((g.num_states, 9))):
        calls.append((f"policy reward {np.shape(v)}", "reward", lambda v=v: G.policy(g, v)))
    bad = {what: why for what, name, call in calls if (why := _refused(call, name))}
    assert not bad, bad
    assert len(calls) > 150


def test_a_seeded_corpus_of_bad_trajectories_is_refused_naming_the_trajectory_and_step():
    rng = np.random.default_rng(0)
    g = G.from_toy_text("CliffWalking-v1", horizon=6)
    P = np.asarray(g.mdp.transition)  # [S, A, S], deterministic here
    nxt = P.argmax(-1)
    obs, acts = [36], []  # the start; a walk of moves the dynamics make
    for _ in range(6):
        acts.append(int(rng.integers(4)))
        obs.append(int(nxt[obs[-1], acts[-1]]))
    G.demo_states(g, [(obs, acts)])  # the walk itself is a demo
    cases = []
    for k in range(30):
        o, a = list(obs), list(acts)
        t = int(rng.integers(len(a)))
        kind = k % 6
        if kind == 0:
            o[t] = int(rng.choice([-1, g.num_states, 10**6]))
        elif kind == 1:
            a[t] = rng.choice([-1, 4, 99, 1.5, float("nan")]).item()
        elif kind == 2:
            o[t + 1] = int(rng.choice(np.flatnonzero(P[o[t]].sum(0) == 0)))  # no action
        elif kind == 3:
            o = o[: t + 1]  # one observation short of the actions
        elif kind == 4:
            o, a = o + o[-1:], a + [0]  # beyond the horizon
        else:
            o[t] = ["x", None, 2.5, [1, 2]][rng.integers(4)]
        cases.append((f"case {k} (kind {kind}, step {t})", o, a))
    for what, o, a in cases:
        with pytest.raises(G.TrajectoryError) as info:
            G.demo_states(g, [(obs, acts), (o, a)])
        msg = str(info.value)
        assert msg.startswith("trajectory 1") and "\n" not in msg, (what, msg)
