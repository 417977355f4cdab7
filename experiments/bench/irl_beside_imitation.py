"""Single-task MaxEnt IRL beside imitation's MCE IRL, on the same demos: do the two
learn the same occupancy?

    python3 -m venv /tmp/imitref && /tmp/imitref/bin/pip install torch==2.13.0 imitation==1.0.1
    .venv/bin/python experiments/bench/irl_beside_imitation.py --peer-python /tmp/imitref/bin/python

For FrozenLake-v1 (4x4, slippery) and CliffWalking-v1, as `envs.gym.from_toy_text`
makes them: an expert soft-optimal for a state reward (the environment's reward per
state, averaged over actions; FrozenLake's x10) gives N sampled demos. jmandril learns a
reward table by Adam on `maml.irl_loss` (float64); imitation's `MCEIRL` learns its
linear reward over one-hot states by Adam at the same rate for the same number of
iterations (experiments/bench/mceirl_peer.py, in the peer venv). Each learned reward's
occupancy D [T+1, S] is computed by its own library; the command prints the largest
difference between the two and each one's distance from the demos'.

Two cases per environment:
  * exact: the expert's exact occupancy instead of samples. Both objectives then have
    the same optimum (the expert's own occupancy), so both should reach it.
  * sampled: N demos. The objectives differ in one convention: imitation matches the
    occupancy of t = 0..T (the final state too), jmandril that of t = 0..T-1, the
    states whose reward the finite-horizon planner counts; so the two optima differ by
    about the demos' sampling noise in the final state.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import tempfile
import time

import jax

jax.config.update("jax_enable_x64", True)  # a float64 comparison with imitation's NumPy

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

from jmandril import maml, planning  # noqa: E402
from jmandril.envs import gym as G  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
ENVS = {"FrozenLake-v1": (20, 10.0), "CliffWalking-v1": (30, 1.0)}  # horizon, reward scale


def occupancy(mdp, reward) -> np.ndarray:
    """D [T+1, S] of the soft-optimal policy of a state reward [S]."""
    _, log_policy = planning.soft_value_iteration(mdp, reward)
    return np.asarray(planning.state_visitations(mdp, log_policy))


def fit(mdp, target: maml.IRLTarget, *, lr: float, iterations: int) -> np.ndarray:
    """MaxEnt IRL of a reward table [S] by Adam on the MaxEnt loss, from zeros."""
    identity = lambda params, inputs: params  # noqa: E731  the reward is the table
    tx = optax.adam(lr)

    @jax.jit
    def run(params):
        def step(carry, _):
            params, state = carry
            grads = jax.grad(maml.irl_loss)(params, mdp, identity, target)
            updates, state = tx.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), None

        (params, _), _ = jax.lax.scan(step, (params, tx.init(params)), None, iterations)
        return params

    return np.asarray(run(jnp.zeros(mdp.num_states, jnp.float64)))


def compare(name: str, peer_python: str, *, demos: int, lr: float, iterations: int,
            seed: int, tmp: pathlib.Path) -> list[dict]:
    horizon, scale = ENVS[name]
    g = G.from_toy_text(name, horizon=horizon, dtype=jnp.float64)
    mdp = g.mdp
    true = jnp.asarray(scale * g.reward.mean(1))
    _, log_policy = planning.soft_value_iteration(mdp, true)
    expert = np.asarray(planning.state_visitations(mdp, log_policy))  # [T+1, S]
    states, actions = planning.sample_trajectories(jax.random.key(seed), mdp, log_policy,
                                                   demos)
    states, actions = np.asarray(states), np.asarray(actions)
    P = np.asarray(mdp.transition)
    init = np.asarray(mdp.init)
    sampled = np.stack([np.bincount(states[:, t], minlength=mdp.num_states) / demos
                        for t in range(horizon + 1)])  # the demos' D [T+1, S]
    rows = []
    for case, target_d in (("exact", expert), ("sampled", sampled)):
        counts = target_d[:horizon].sum(0)  # jmandril's: t = 0..T-1
        target = maml.IRLTarget(inputs=None, start=jnp.asarray(target_d[0]),
                                counts=jnp.asarray(counts))
        t0 = time.perf_counter()
        ours = occupancy(mdp, fit(mdp, target, lr=lr, iterations=iterations))
        ours_s = time.perf_counter() - t0
        task = tmp / f"{name}-{case}.npz"
        extra = ({"occupancy": target_d.sum(0)} if case == "exact"
                 else {"states": states, "actions": actions})
        np.savez(task, transition=P, init=init, horizon=horizon, lr=lr,
                 iterations=iterations, seed=seed, **extra)
        out = tmp / f"{name}-{case}-D.npz"
        subprocess.run([peer_python, str(HERE / "mceirl_peer.py"), "--task", str(task),
                        "--out", str(out)], check=True)
        peer = np.load(out)
        theirs = peer["occupancy"]
        rows.append({
            "env": name, "case": case, "states": mdp.num_states, "horizon": horizon,
            "demos": None if case == "exact" else demos, "iterations": iterations, "lr": lr,
            "max_abs_diff_jmandril_vs_imitation": float(np.abs(ours - theirs).max()),
            "max_abs_diff_jmandril_vs_target_t_lt_T": float(
                np.abs(ours[:horizon] - target_d[:horizon]).max()),
            "max_abs_diff_imitation_vs_target_t_lt_T": float(
                np.abs(theirs[:horizon] - target_d[:horizon]).max()),
            "seconds_jmandril_incl_compile": ours_s, "seconds_imitation": float(peer["seconds"]),
        })
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--peer-python", required=True,
                   help="the python of a venv with torch==2.13.0 imitation==1.0.1")
    p.add_argument("--demos", type=int, default=50)
    p.add_argument("--lr", type=float, default=0.05)
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print one JSON line")
    args = p.parse_args(argv)
    if args.demos < 1 or args.iterations < 1 or not 0 < args.lr < float("inf"):
        raise SystemExit("irl_beside_imitation: error: --demos and --iterations must be "
                         ">= 1 and --lr a finite number > 0.")
    if not pathlib.Path(args.peer_python).is_file():
        raise SystemExit(f"irl_beside_imitation: error: --peer-python {args.peer_python} "
                         "does not exist; make the peer venv first (see --help).")
    with tempfile.TemporaryDirectory() as tmp:
        rows = [r for name in ENVS
                for r in compare(name, args.peer_python, demos=args.demos, lr=args.lr,
                                 iterations=args.iterations, seed=args.seed,
                                 tmp=pathlib.Path(tmp))]
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'env':16} {'case':8} {'jm vs imit':>11} {'jm vs D_t<T':>12} "
          f"{'imit vs D_t<T':>14} {'jm s':>6} {'imit s':>7}")
    for r in rows:
        print(f"{r['env']:16} {r['case']:8} {r['max_abs_diff_jmandril_vs_imitation']:11.2e} "
              f"{r['max_abs_diff_jmandril_vs_target_t_lt_T']:12.2e} "
              f"{r['max_abs_diff_imitation_vs_target_t_lt_T']:14.2e} "
              f"{r['seconds_jmandril_incl_compile']:6.2f} {r['seconds_imitation']:7.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
