"""A prior over intent for a MiniGrid task family, fitted with `jmandril.prior`, beside
MaxEnt IRL from scratch: the example of docs/tutorials/minigrid.md.

    python -m jmandril.examples.minigrid           # a 60-task family, about 3.5 minutes on 2 cores
    python -m jmandril.examples.minigrid --train-tasks 300 --val-tasks 20 --test-tasks 40 \
        --meta-steps 1000 --out docs/tutorials     # the tutorial's figures

It needs gymnasium and minigrid (`pip install 'jmandril[gym]'`), and matplotlib for the
plot that --out writes (`pip install 'jmandril[plots]'`).

The family: a 7x7 MiniGrid room (5x5 inside) holding a red ball, a green key and a blue
box at random cells. A task's goal is one of the three, and it lives only in the
reward: the agent is rewarded for facing it. Nothing in the grid says which one it is;
a demonstration does. Each test task has two layouts of the same three objects: the
demos are drawn in one, and the learned reward is scored in the other, so a reward that
memorised cells rather than the object fails.

Every choice is fixed here before anything is scored: the meta-test step counts and
rates of both methods are picked on validation tasks (the highest mean success) from
the grids below, and the test tasks are scored once at the pick.
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from jmandril import planning, prior
from jmandril.envs import gym as G
from jmandril.io import atomic_path, require, write_text
from jmandril.stats import bootstrap_interval
from jmandril.tuning import next_rate

SIZE = 7  # the room with its walls
HORIZON = 10
EXPERT_SCALE = 3.0  # the expert's reward per step facing the goal (its soft-optimality)
OBJECTS = (("ball", "red"), ("key", "green"), ("box", "blue"))
DEMOS = (1, 5)
ADAPT_STEPS = (0, 1, 2, 3, 5, 10)
ADAPT_LRS = (0.03, 0.1, 0.3)
SCRATCH_STEPS = (0, 5, 10, 20, 50, 100, 200)
SCRATCH_LRS = (3e-3, 1e-2, 3e-2)


def make_env(seed: int):
    """The room with the three objects and the agent at random cells (seeded)."""
    require("minigrid", "gym")
    from minigrid.core.grid import Grid
    from minigrid.core.mission import MissionSpace
    from minigrid.core.world_object import Ball, Box, Key
    from minigrid.minigrid_env import MiniGridEnv

    kinds = {"ball": Ball, "key": Key, "box": Box}

    class Room(MiniGridEnv):
        def __init__(self):
            super().__init__(mission_space=MissionSpace(mission_func=lambda: "face the goal"),
                             grid_size=SIZE, max_steps=HORIZON, see_through_walls=True)

        def _gen_grid(self, width, height):
            self.grid = Grid(width, height)
            self.grid.wall_rect(0, 0, width, height)
            for kind, colour in OBJECTS:
                self.place_obj(kinds[kind](colour))
            self.place_agent()
            self.mission = "face the goal"

    return Room(), seed


def layout(seed: int) -> tuple[G.GymMDP, np.ndarray]:
    """One layout as an MDP (uniform starts) and each object's true reward [3, S]: 1 where
    the agent faces it."""
    env, seed = make_env(seed)
    g = G.from_minigrid(env, HORIZON, seed=seed, init="uniform")
    grid = env.unwrapped.grid
    dirs = np.array([(1, 0), (0, 1), (-1, 0), (0, -1)])  # MiniGrid's DIR_TO_VEC
    front = g.poses[:, :2] + dirs[g.poses[:, 2]]
    reward = np.zeros((len(OBJECTS), g.num_states))
    for k, (kind, colour) in enumerate(OBJECTS):
        for i, (x, y) in enumerate(front):
            cell = grid.get(int(x), int(y))
            reward[k, i] = float(cell is not None and cell.type == kind and cell.color == colour)
    return g, reward


def one_hot(inputs: np.ndarray) -> np.ndarray:
    """MiniGrid's encoding [S, W, H, 3] (type, colour, state) as one-hot channels:
    11 object types, 6 colours, and the agent's 4 directions at its cell."""
    from minigrid.core.constants import OBJECT_TO_IDX

    kind = np.eye(11, dtype=np.float32)[inputs[..., 0]]
    colour = np.eye(6, dtype=np.float32)[inputs[..., 1]]
    agent = (inputs[..., 0] == OBJECT_TO_IDX["agent"])[..., None]
    direction = np.eye(4, dtype=np.float32)[np.minimum(inputs[..., 2], 3)] * agent
    return np.concatenate([kind, colour, direction], -1)


class RewardNet(nn.Module):
    """Reads one state's grid [S, W, H, 21]: two 3x3 convolutions, a sum over cells, a
    linear reward. The same net for both methods."""

    features: int = 16

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Conv(self.features, (3, 3))(x))
        x = nn.relu(nn.Conv(self.features, (3, 3))(x))
        return nn.Dense(1)(x.sum((1, 2)))[:, 0]


@functools.partial(jax.jit, static_argnums=3)
def _expert_demos(key, mdp, reward, n: int):
    _, log_policy = planning.soft_value_iteration(mdp, EXPERT_SCALE * reward)
    return planning.sample_trajectories(key, mdp, log_policy, n)[0]


def expert_demos(key, g: G.GymMDP, reward: np.ndarray, n: int) -> np.ndarray:
    """n demos [n, T+1] of the expert, soft-optimal for EXPERT_SCALE * reward."""
    return np.asarray(_expert_demos(key, g.mdp, jnp.asarray(reward, jnp.float32), n))


_hard = jax.jit(planning.hard_value_iteration)


def success(g: G.GymMDP, true: np.ndarray, learned) -> float:
    """The share of start poses from which the learned reward's hard-optimal policy
    faces the goal at some step within the horizon."""
    _, log_policy = _hard(g.mdp, jnp.asarray(learned, jnp.float32))
    pi = np.asarray(log_policy).argmax(-1)  # [T, S]
    nxt = np.asarray(g.mdp.next_state)
    s = np.flatnonzero(np.asarray(g.mdp.init) > 0)
    hit = true[s] > 0
    for t in range(HORIZON):
        s = nxt[s, pi[t, s]]
        hit |= true[s] > 0
    return float(hit.mean())


def make_tasks(seed: int, n: int, demos: int):
    """n tasks: a goal, the demo layout with `demos` demos, and a second layout of the
    same goal (`test`, with its own demos: where meta-training scores an adaptation)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        goal = int(rng.integers(len(OBJECTS)))
        a, ra = layout(int(rng.integers(2**31)))
        b, rb = layout(int(rng.integers(2**31)))
        key_a, key_b = jax.random.split(jax.random.key(seed * 100_003 + i))
        test = prior.Task(b.mdp, one_hot(b.inputs), expert_demos(key_b, b, rb[goal], demos))
        task = prior.Task(a.mdp, one_hot(a.inputs), expert_demos(key_a, a, ra[goal], demos),
                          test=test)
        out.append({"goal": goal, "demo": task, "scored": (b, test.inputs, rb[goal])})
    return out


EXTENSIONS = 2  # how often a pick at a grid's edge widens it, per side (rates) and in steps


def pick(validate, lrs, steps) -> tuple[float, tuple[int, ...], bool, list[float]]:
    """The rate and step count of the highest mean validation success (ties: the
    smaller rate, the fewer steps). Where the pick is the smallest or largest rate tried,
    the next half-decade rate beyond (1e-2, 3e-2, 1e-1, ...; `tuning.next_rate`) is
    validated too; where it is the most steps,
    the step grid goes on to twice that; each at most EXTENSIONS times. Returns (rate,
    the step counts up to the picked one, whether an extension hit its limit with the
    pick still at that edge, the rates tried)."""
    lrs, steps = sorted(lrs), list(steps)
    scores = {lr: validate(lr, tuple(steps)) for lr in lrs}
    widened = {"low": 0, "high": 0, "steps": 0}
    while True:
        lr = max(lrs, key=lambda r: (scores[r].max(), -r))
        j = int(np.argmax(scores[lr]))  # first best: fewest steps
        side = "low" if lr == lrs[0] else "high" if lr == lrs[-1] else None
        if side and widened[side] < EXTENSIONS:
            widened[side] += 1
            new = next_rate(lr, side)
            lrs = sorted([*lrs, new])
            scores[new] = validate(new, tuple(steps))
        elif j == len(steps) - 1 and steps[-1] > 0 and widened["steps"] < EXTENSIONS:
            widened["steps"] += 1
            steps.append(2 * steps[-1])
            scores = {r: validate(r, tuple(steps)) for r in lrs}
        else:
            at_limit = bool((side and widened[side] >= EXTENSIONS) or (
                j == len(steps) - 1 and widened["steps"] >= EXTENSIONS))
            return lr, tuple(steps[: j + 1]), at_limit, lrs


def _reward(net, params, inputs):
    return np.asarray(net.apply(params, inputs))


def from_prior(p):
    """MandRIL's adaptation: `prior.adapt` of the fitted prior `p`."""
    def adapt(task, demos, *, steps, lr, on, key):
        del key  # deterministic
        return prior.adapt(p, task, demos, steps=steps, lr=lr, trace=True, on=on)[1]
    return adapt


def from_scratch(net):
    """Per-task MaxEnt IRL from a fresh init (`prior.maxent_irl`), keyed per task."""
    def adapt(task, demos, *, steps, lr, on, key):
        return prior.maxent_irl(net, task, demos, key=key, steps=steps, lr=lr, trace=True,
                                on=on)[1]
    return adapt


def curves(adapt, tasks, n: int, lr: float, steps: tuple[int, ...], key):
    """Success on each task's scored layout after each step count: [tasks, len(steps)].
    `adapt` (`from_prior`, `from_scratch`) adapts on the demo layout's first n demos and
    the reward is read on the scored one."""
    out = np.zeros((len(tasks), len(steps)))
    for i, t in enumerate(tasks):
        g, inputs, true = t["scored"]
        rewards = np.asarray(adapt(t["demo"], t["demo"].demos[:n], steps=max(steps), lr=lr,
                                   on=inputs, key=jax.random.fold_in(key, i)))
        out[i] = [success(g, true, rewards[k]) for k in steps]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jmandril.examples.minigrid",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="where minigrid.json and minigrid.png go (default: only "
                                  "print the table)")
    ap.add_argument("--train-tasks", type=int, default=60)
    ap.add_argument("--val-tasks", type=int, default=5)
    ap.add_argument("--test-tasks", type=int, default=15)
    ap.add_argument("--meta-steps", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--demos", default=",".join(map(str, DEMOS)),
                    help=f"the demo counts scored, each in 1..{max(DEMOS)}")
    ap.add_argument("--table", metavar="MINIGRID.json",
                    help="only print the table of results written before")
    ap.add_argument("--plot", metavar="MINIGRID.json",
                    help="only redraw the plot (minigrid.png in --out) from results written "
                         "before")
    args = ap.parse_args(argv)
    if args.plot and not args.out:
        raise SystemExit("minigrid: error: --plot needs --out DIR, where minigrid.png goes.")
    for name in ("table", "plot"):
        given = getattr(args, name)
        if not given:
            continue
        try:
            results = json.loads(Path(given).read_text())
            if name == "table":
                print(table(results))
            else:
                Path(args.out).mkdir(parents=True, exist_ok=True)
                _plot(results, Path(args.out) / "minigrid.png")
                print(f"wrote {Path(args.out) / 'minigrid.png'}")
        except ImportError as err:
            raise SystemExit(f"minigrid: error: {err}") from None
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SystemExit(f"minigrid: error: {given} is not this example's "
                             f"results ({type(err).__name__}: {err}).") from None
        return 0
    for name in ("train_tasks", "val_tasks", "test_tasks", "meta_steps"):
        if getattr(args, name) < (2 if name == "train_tasks" else 1):
            raise SystemExit(f"minigrid: error: --{name.replace('_', '-')} must be "
                             f">= {2 if name == 'train_tasks' else 1}, got "
                             f"{getattr(args, name)}.")
    try:
        demos = sorted({int(k) for k in args.demos.split(",")})
    except ValueError:
        demos = []
    if not demos or not all(1 <= k <= max(DEMOS) for k in demos):
        raise SystemExit(f"minigrid: error: --demos takes demo counts in 1..{max(DEMOS)} "
                         f"separated by commas, got {args.demos!r}.")
    try:
        require("minigrid", "gym")
        if args.out:
            require("matplotlib", "plots")
    except ImportError as err:
        raise SystemExit(f"minigrid: error: {err}") from None
    t0 = time.perf_counter()
    out = Path(args.out) if args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    print("building the task family ...", flush=True)
    train = make_tasks(args.seed, args.train_tasks, 5)
    val = make_tasks(args.seed + 1, args.val_tasks, max(DEMOS))
    test = make_tasks(args.seed + 2, args.test_tasks, max(DEMOS))
    net = RewardNet()
    cfg = prior.PriorConfig(meta_steps=args.meta_steps, batch_size=8, inner_steps=1,
                            inner_lr=0.1, outer_lr=3e-3, train_demos=1, clip_norm=10.0)
    key = jax.random.key(args.seed)
    p = prior.fit_prior([t["demo"] for t in train], net, cfg, key)
    results = {"config": vars(args), "demos": demos, "prior_config": cfg.__dict__,
               "objects": OBJECTS, "horizon": HORIZON, "cells": {}}
    for method, adapt, lrs, steps in (("mandril", from_prior(p), ADAPT_LRS, ADAPT_STEPS),
                                      ("scratch", from_scratch(net), SCRATCH_LRS,
                                       SCRATCH_STEPS)):
        for n in demos:
            def validate(lr, steps, adapt=adapt, n=n):
                return curves(adapt, val, n, lr, steps, jax.random.key(1)).mean(0)

            lr, steps_n, at_limit, tried = pick(validate, lrs, steps)
            col = curves(adapt, test, n, lr, steps_n, jax.random.key(2))[:, -1]
            lo, hi = bootstrap_interval(col)
            results["cells"][f"{method}/{n}"] = {"lr": lr, "steps": steps_n[-1],
                                                 "mean": float(col.mean()), "ci": [lo, hi],
                                                 "tasks": col.tolist(), "lrs_tried": tried,
                                                 "at_limit": at_limit}
            print(f"{method:8} {n} demo(s): lr {lr:g}, {steps_n[-1]:3d} steps"
                  f"{' (at the limit)' if at_limit else ''}: success "
                  f"{col.mean():.3f} [{lo:.3f}, {hi:.3f}]", flush=True)
    prior_col = np.array([success(t["scored"][0], t["scored"][2],
                                  _reward(net, p.params, t["scored"][1])) for t in test])
    results["prior"] = {"mean": float(prior_col.mean()), "ci": list(bootstrap_interval(prior_col))}
    expert = np.array([success(t["scored"][0], t["scored"][2], t["scored"][2]) for t in test])
    results["expert"] = {"mean": float(expert.mean())}  # the true reward's own success
    results["losses"] = p.losses.tolist()
    results["seconds"] = time.perf_counter() - t0
    if out is not None:
        write_text(out / "minigrid.json", json.dumps(results, indent=1) + "\n")  # atomic
        _plot(results, out / "minigrid.png")
    print(table(results))
    wrote = "" if out is None else f"; wrote {out / 'minigrid.json'} and {out / 'minigrid.png'}"
    print(f"prior alone: success {prior_col.mean():.3f}; the true reward: "
          f"{expert.mean():.3f}; took {results['seconds']:.0f} s{wrote}")
    return 0


def table(results: dict) -> str:
    """The page's table: each method's success per demo count, and MandRIL minus
    scratch paired over the same test tasks (mean, 95% bootstrap interval)."""
    rows = ["| demos | MandRIL (rate, steps) | from scratch (rate, steps) | MandRIL - scratch |",
            "|---|---|---|---|"]
    for n in results.get("demos", DEMOS):
        m, sc = results["cells"][f"mandril/{n}"], results["cells"][f"scratch/{n}"]
        diff = np.asarray(m["tasks"]) - np.asarray(sc["tasks"])
        lo, hi = bootstrap_interval(diff)
        cell = lambda c: (f"{c['mean']:.3f} [{c['ci'][0]:.3f}, {c['ci'][1]:.3f}] "  # noqa: E731
                          f"({c['lr']:g}, {c['steps']}{', at the limit' * c.get('at_limit', 0)})")
        rows.append(f"| {n} | {cell(m)} | {cell(sc)} | {diff.mean():+.3f} [{lo:+.3f}, "
                    f"{hi:+.3f}] |")
    pr = results["prior"]
    rows.append(f"| (none) | the prior alone: {pr['mean']:.3f} [{pr['ci'][0]:.3f}, "
                f"{pr['ci'][1]:.3f}] | | |")
    rows.append(f"| (true reward) | {results['expert']['mean']:.3f} | | |")
    return "\n".join(rows)


def _plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 3.4))
    demos = results.get("demos", DEMOS)
    x = np.arange(len(demos))
    for k, (method, label) in enumerate((("mandril", "MandRIL prior, adapted"),
                                         ("scratch", "MaxEnt IRL from scratch"))):
        cells = [results["cells"][f"{method}/{n}"] for n in demos]
        means = np.array([c["mean"] for c in cells])
        err = np.array([[m - c["ci"][0], c["ci"][1] - m] for m, c in zip(means, cells,
                                                                         strict=True)]).T
        ax.bar(x + (k - 0.5) * 0.38, means, 0.38, yerr=err, capsize=3, label=label)
    ax.axhline(results["prior"]["mean"], color="grey", ls="--", lw=1, label="prior alone")
    ax.set_xticks(x, [f"{n} demo{'s' * (n > 1)}" for n in demos])
    ax.set_ylabel("success on a new layout")
    ax.set_ylim(0, 1)
    # Below the panel, so that it covers no bar.
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3,
              frameon=False)
    ax.set_title("few-shot IRL, 95% CI over test tasks", fontsize=10)
    bx.plot(results["losses"], lw=0.8)
    bx.set_yscale("symlog")  # a spike would flatten the rest of the curve
    bx.set_xlabel("meta-step")
    bx.set_ylabel("meta-loss")
    bx.set_title("fitting the prior", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:  # no half-written picture if interrupted
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
