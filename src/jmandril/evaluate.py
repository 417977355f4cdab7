"""Meta-test adaptation and scoring: adapt a reward net on a task's few demos, then
measure the expected value difference (EVD) of the learned reward's policy.

EVD is reported in the training environment (where the demos come from, the paper's
Fig. 7) and in the test environment (the same units at new positions, Figs. 4/5), for
the hard-optimal policy (the paper's metric) and for the soft (MaxEnt) policy.
"""

from __future__ import annotations

import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jmandril import irl, maml, methods, parallel, planning
from jmandril.config import Config
from jmandril.envs.spriteworld import task as task_lib
from jmandril.envs.spriteworld import terrain as terrain_lib

METRICS = ("evd_train_hard", "evd_test_hard", "evd_train_soft", "evd_test_soft")


def _score(fn, params, data: methods.DeviceSplit, i, inputs_for, test_only=False):
    """EVDs of one task's learned rewards in both environments (or only the test
    environment), dict of scalars."""
    mdp = task_lib.spriteworld_mdp()
    out = {}
    for env, name in ((1, "test"),) if test_only else ((0, "train"), (1, "test")):
        task_mdp = mdp.replace(init=data.init[i, env])
        reward = fn(params, inputs_for(env))
        true = -data.cost[i, env]
        # A diverged adaptation (non-finite reward) scores NaN (`irl.evd_of_reward`).
        out[f"evd_{name}_hard"] = irl.evd_of_reward(task_mdp, true, reward)
        out[f"evd_{name}_soft"] = irl.evd_of_reward(task_mdp, true, reward, soft=True)
    return out


def pick_step(evd: np.ndarray) -> int:
    """Returns the step count with the lowest mean EVD over tasks, evd [N, steps + 1].

    Step counts at which any task's adaptation diverged (NaN) are never picked.
    """
    means = np.asarray(evd, np.float64).mean(0)
    if not np.isfinite(means).any():
        raise ValueError("the adaptation diverged (non-finite rewards) at every step count; "
                         "lower the adaptation step size.")
    return int(np.nanargmin(means))


def pick_rate_and_step(evds: dict[float, np.ndarray]) -> tuple[float, int]:
    """Returns the (step size, step count) with the lowest mean EVD over tasks, from
    {step size: evd [N, steps + 1]}; ties go to the first step size given (all share
    step 0, the unadapted net). Step sizes that diverged at every count are skipped.
    """
    best = None
    for lr, evd in evds.items():
        means = np.asarray(evd, np.float64).mean(0)
        if not np.isfinite(means).any():
            continue
        step = int(np.nanargmin(means))
        if best is None or means[step] < best[0]:
            best = (means[step], lr, step)
    if best is None:
        raise ValueError(f"the adaptation diverged (non-finite rewards) at every step count "
                         f"and every step size {list(evds)}; lower the step sizes.")
    return best[1], best[2]


def adapt_and_score(
    method: str,
    cfg: Config,
    params,
    data: methods.DeviceSplit,
    *,
    num_demos: int,
    steps: int,
    lr: float,
    optimizer: str = "sgd",
    key: jax.Array | None = None,
    keep_rewards: bool = False,
    test_only: bool = False,
    score_steps: list[int] | None = None,
    adapt_start: str = "demos",
) -> dict[str, np.ndarray]:
    """Adapts on each task's first `num_demos` training-environment demos.

    Args:
      method: one of config.METHODS; conditional methods are scored without
        adaptation (their demos are an input).
      cfg: the run's config (net widths).
      params: the initial parameters (a meta-learned prior, pre-trained net, ...);
        None with `key` for learning from scratch (fresh Glorot init per task).
      data: the split on the device.
      num_demos: demos to adapt on (<= half the demos stored per environment).
      steps: gradient steps; metrics are recorded before the first and after each.
      lr: the step size; `optimizer` "sgd" (MandRIL's inner rule) or "adam".
      adapt_start: the start distribution of the adaptation loss's expected term
        (`adapt_target`): "demos" (the demos' own starts) or "init" (the
        environment's whole start distribution).

    Returns:
      dict metric -> [N, K] array, K = steps + 1 (before and after each step) or, with
      `score_steps` (increasing step counts), len(score_steps); conditional methods
      give [N, 1]. With `test_only`, only the test environment's metrics (half the
      scoring). With `keep_rewards` (non-conditional methods), also "reward_test"
      [N, K, S], the test environment's learned reward at the same step counts.
    """
    half = data.num_demos // 2
    if not 1 <= num_demos <= half:
        raise ValueError(f"num_demos must lie in [1, {half}] for this data, got {num_demos}.")
    n = data.num_tasks
    demos = data.demo_states[:, 0, :num_demos]  # [N, n, T+1]
    compiled = _compiled(method, cfg, float(lr), optimizer, adapt_start)

    if methods.is_conditional(method):
        out = compiled.score_conditional(params, data, demos, test_only)
        return {k: np.asarray(v)[:, None] for k, v in out.items()}

    if params is None:
        params = jax.vmap(lambda k: methods.init_params(method, cfg, k))(jax.random.split(key, n))
    else:
        params = jax.tree_util.tree_map(lambda p: jnp.broadcast_to(p, (n,) + p.shape), params)
    targets = compiled.targets(data, demos)
    opt_state = jax.vmap(compiled.tx.init)(params)
    metrics = tuple(m for m in METRICS if "_test_" in m) if test_only else METRICS
    history = {k: [] for k in metrics + (("reward_test",) if keep_rewards else ())}
    at = range(steps + 1) if score_steps is None else list(score_steps)
    if not at or list(at) != sorted(set(at)) or not 0 <= at[0] <= at[-1] <= steps:
        raise ValueError(f"score_steps must be increasing step counts in [0, {steps}], "
                         f"got {list(at)}.")
    for t in range(at[-1] + 1):
        if t:
            params, opt_state = compiled.step(params, opt_state, targets)
        if t not in at:
            continue
        for k, v in compiled.score(params, data, test_only).items():
            history[k].append(np.asarray(v))
        if keep_rewards:
            history["reward_test"].append(np.asarray(compiled.test_rewards(params, data)))
    return {k: np.stack(v, axis=1) for k, v in history.items()}


def reward_gaps(reward: np.ndarray, cost: np.ndarray) -> dict[str, np.ndarray]:
    """How a learned reward ranks SpriteWorld's cell classes, relative to dirt.

    The hard-optimal policy depends on the ranking: it fails when an obstacle cell
    (true cost 8) is worth more than dirt (cost 1), as it then parks there.

    Args:
      reward: [N, S] learned rewards; cost: [N, S] the true costs of the same cells.

    Returns:
      goal, obstacle, grass: [N], the class's mean reward minus dirt's (the true
        reward gives +1, -7, -1); obstacle_above_dirt: [N] bool, whether some
        obstacle cell's reward exceeds dirt's mean.
    """
    reward, cost = np.asarray(reward, np.float64), np.asarray(cost)
    if reward.shape != cost.shape or reward.ndim != 2:
        raise ValueError(f"reward and cost must both be [N, S], got {reward.shape} and "
                         f"{cost.shape}.")

    def mean(c):
        mask = np.isclose(cost, c)
        return (reward * mask).sum(1) / np.maximum(mask.sum(1), 1)

    grass_cost, dirt_cost = terrain_lib.CATEGORY_COST
    dirt = mean(dirt_cost)
    obstacle = np.isclose(cost, task_lib.OBSTACLE_COST)
    return {"goal": mean(task_lib.GOAL_COST) - dirt,
            "obstacle": mean(task_lib.OBSTACLE_COST) - dirt,
            "grass": mean(grass_cost) - dirt,
            "obstacle_above_dirt": (np.where(obstacle, reward, -np.inf).max(1) > dirt)}


def unit_margins(reward: np.ndarray, cost: np.ndarray, unit_cells: np.ndarray
                 ) -> np.ndarray:
    """Each unit's best cell minus the image's mean dirt cell, [N, 3].

    A unit with a positive margin is one the hard policy may park on (see
    `reward_gaps`).

    Args:
      reward: [N, S] learned rewards; cost: [N, S] the true costs (to find dirt);
      unit_cells: [N, 3, S] bool footprints (goal, obstacle, obstacle).

    Returns:
      The margins; NaN for a task without dirt.
    """
    reward, cost = np.asarray(reward, np.float64), np.asarray(cost)
    unit_cells = np.asarray(unit_cells)
    if reward.shape != cost.shape or unit_cells.shape != reward.shape[:1] + (3,) + reward.shape[1:]:
        raise ValueError(f"need reward and cost [N, S] and unit_cells [N, 3, S], got "
                         f"{reward.shape}, {cost.shape} and {unit_cells.shape}.")
    dirt = np.isclose(cost, terrain_lib.CATEGORY_COST[1])
    dirt_mean = (reward * dirt).sum(1) / np.where(dirt.any(1), dirt.sum(1), np.nan)
    return np.where(unit_cells, reward[:, None], -np.inf).max(-1) - dirt_mean[:, None]


def units_above_dirt(reward: np.ndarray, cost: np.ndarray, unit_cells: np.ndarray
                     ) -> np.ndarray:
    """Whether each unit's best cell beats the image's mean dirt cell, [N, 3]: 1.0 or
    0.0, NaN for a task without dirt (arguments as `unit_margins`)."""
    margin = unit_margins(reward, cost, unit_cells)
    return np.where(np.isnan(margin), np.nan, (margin > 0).astype(np.float64))


def _check_per_cell(reward, cost, init) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    reward, cost, init = (np.asarray(x, np.float32) for x in (reward, cost, init))
    if not reward.shape == cost.shape == init.shape or reward.ndim != 2:
        raise ValueError(f"reward, cost and init must all be [N, S], got {reward.shape}, "
                         f"{cost.shape} and {init.shape}.")
    return reward, cost, init


@jax.jit
def _hard_policy_visits(reward: jax.Array, init: jax.Array) -> jax.Array:
    """[N, S] expected steps t = 0 .. T-1 per cell under each reward's hard policy
    (jitted once at module level: the diagnostics below call it many times)."""
    mdp = task_lib.spriteworld_mdp()

    def one(r, d0):
        task_mdp = mdp.replace(init=d0)
        _, log_policy = planning.hard_value_iteration(task_mdp, r)
        visits = planning.state_visitations(task_mdp, log_policy)[:-1].sum(0)
        return jnp.where(jnp.isfinite(r).all(), visits, jnp.nan)

    return jax.vmap(one)(reward, init)


@jax.jit
def _hard_evds(reward: jax.Array, cost: jax.Array, init: jax.Array) -> jax.Array:
    mdp = task_lib.spriteworld_mdp()
    return jax.vmap(lambda r, c, d0: irl.evd_of_reward(mdp.replace(init=d0), -c, r))(
        reward, cost, init)


def hard_policy_steps(reward: np.ndarray, cost: np.ndarray, init: np.ndarray
                      ) -> dict[str, np.ndarray]:
    """Where the hard-optimal policy of a learned reward spends its T steps.

    The hard EVD is the true cost of those steps minus the optimum's, so this says
    what a bad EVD is made of: parking on an obstacle, or never finding the goal.

    Args:
      reward: [N, S] learned rewards; cost: [N, S] the true costs of the same cells;
      init: [N, S] the start distributions.

    Returns:
      goal, obstacle, grass, dirt: [N], the expected number of steps t = 0 .. T-1 on
      each class of cell (they sum to T); NaN for a non-finite reward.
    """
    reward, cost, init = _check_per_cell(reward, cost, init)
    visits = np.asarray(_hard_policy_visits(reward, init))
    grass_cost, dirt_cost = terrain_lib.CATEGORY_COST
    return {name: (visits * np.isclose(cost, c)).sum(1)
            for name, c in (("goal", task_lib.GOAL_COST), ("obstacle", task_lib.OBSTACLE_COST),
                            ("grass", grass_cost), ("dirt", dirt_cost))}


def evd_obstacles_capped(reward: np.ndarray, cost: np.ndarray, init: np.ndarray
                         ) -> np.ndarray:
    """Hard EVD [N] of learned rewards after capping every obstacle cell one unit below
    the reward's lowest non-obstacle cell: what the reward would score if it never
    preferred an obstacle, everything else (the goal it found, the terrain) unchanged.
    (One unit below, not at, the lowest cell: a tie would let argmax walk onto it.)

    Args:
      reward: [N, S] learned rewards; cost: [N, S] the true costs; init: [N, S] the
        start distributions.
    """
    reward, cost, init = _check_per_cell(reward, cost, init)
    obstacle = np.isclose(cost, task_lib.OBSTACLE_COST)
    floor = np.where(obstacle, np.inf, reward).min(1, keepdims=True) - 1.0
    capped = np.where(obstacle, np.minimum(reward, floor), reward)
    return np.asarray(_hard_evds(capped, cost, init))


ADAPT_STARTS = ("demos", "init")


def adapt_target(mdp, image: jax.Array, init: jax.Array, demos: jax.Array,
                 adapt_start: str = "demos") -> maml.IRLTarget:
    """The adaptation's MaxEnt target from a training environment's demos [n, T+1].

    Its gradient in the reward is E[mu | s_0 ~ start] - mu_D, with start the demos' own
    start states ("demos", the demos' likelihood) or the environment's start
    distribution `init` [S] ("init", Eq. 9 with the task's p(s_0): the form of the
    meta-trained inner loss on the cached expert visitations, of which the demos'
    counts are then an unbiased estimate).
    """
    if adapt_start not in ADAPT_STARTS:
        raise ValueError(f"adapt_start must be one of {ADAPT_STARTS}, got {adapt_start!r}.")
    target = maml.demo_target(mdp, image, demos)
    return target.replace(start=init) if adapt_start == "init" else target


@functools.cache
def _compiled(method: str, cfg: Config, lr: float, optimizer: str,
              adapt_start: str = "demos") -> types.SimpleNamespace:
    """Jitted adaptation and scoring functions, built once per (method, config, rule).

    Data, demos and targets are arguments, not closed-over constants, so evaluating
    more splits and demo counts reuses the compiled code (same shapes: no retrace).
    Tasks are batched as in training (cfg.task_map, cfg.task_chunk tasks per call,
    `parallel.chunked_task_map`): adapted parameters differ per task, and on XLA:CPU
    a vmap over them makes grouped convolutions, about 6 times slower than "unroll"
    (`jmandril bench batching`).
    """
    mdp = task_lib.spriteworld_mdp()
    fn = methods.reward_fn(method, cfg)
    tx = maml.inner_sgd(lr) if optimizer == "sgd" else optax.adam(lr)
    per_task = functools.partial(parallel.chunked_task_map, task_map=cfg.task_map,
                                 chunk=cfg.task_chunk)

    def one_step(_, x):
        p, s, t = x
        g = jax.grad(maml.irl_loss)(p, mdp, fn, t)
        upd, s = tx.update(g, s, p)
        return optax.apply_updates(p, upd), s

    step_tasks = per_task(one_step)

    def step(params, opt_state, targets):
        return step_tasks(None, (params, opt_state, targets))

    def scorer(test_only, conditional):
        def one(shared, x):
            if conditional:
                (params, data), (i, demos_i) = shared, x
                return _score(fn, params, data, i, lambda e: (data.image[i, e], demos_i),
                              test_only)
            data, (p, i) = shared, x
            return _score(fn, p, data, i, lambda e: data.image[i, e], test_only)
        return per_task(one)

    scorers = {(t, c): scorer(t, c) for t in (False, True) for c in (False, True)}

    def score(params, data, test_only):
        return scorers[test_only, False](data, (params, jnp.arange(data.num_tasks)))

    def score_conditional(params, data, demos, test_only):
        return scorers[test_only, True]((params, data), (jnp.arange(data.num_tasks), demos))

    @jax.jit
    def targets(data, demos):
        return jax.vmap(lambda i: adapt_target(mdp, data.image[i, 0], data.init[i, 0],
                                               demos[i], adapt_start))(
            jnp.arange(data.num_tasks))

    rewards = per_task(lambda data, x: fn(x[0], data.image[x[1], 1]))

    def test_rewards(params, data):
        return rewards(data, (params, jnp.arange(data.num_tasks)))

    return types.SimpleNamespace(tx=tx, step=step, score=score, test_rewards=test_rewards,
                                 score_conditional=score_conditional, targets=targets)


def reference_evds(data: methods.DeviceSplit, unit_cells: np.ndarray) -> dict[str, np.ndarray]:
    """EVDs of the reference rewards, [N] each, in both environments.

    Keys are `{reference}_{env}` (env "train" or "test") for the hard-optimal policy
    and `{reference}_{env}_soft` for the soft (MaxEnt) one, with references
      zero: the zero reward (a uniformly random policy).
      goal_unknown_oracle: the true costs with every unit, the goal included, treated
        as an obstacle: the best a perfect visual prior can do without the demos.
      true: the true reward (hard: 0 by definition, a check of the planner; soft: the
        expert's own EVD, what its randomness costs).

    Args:
      data: the split on the device.
      unit_cells: [N, E, 3, S] bool unit footprints (from the loaded split).
    """
    mdp = task_lib.spriteworld_mdp()
    cells = jnp.asarray(unit_cells[: data.num_tasks])

    def one(i):
        out = {}
        for env, name in ((0, "train"), (1, "test")):
            task_mdp = mdp.replace(init=data.init[i, env])
            true = -data.cost[i, env]
            oracle = jnp.where(cells[i, env].any(0), -task_lib.OBSTACLE_COST, true)
            for label, reward in (("zero", jnp.zeros_like(true)), ("goal_unknown_oracle", oracle),
                                  ("true", true)):
                out[f"{label}_{name}"] = irl.evd_of_reward(task_mdp, true, reward)
                out[f"{label}_{name}_soft"] = irl.evd_of_reward(task_mdp, true, reward,
                                                                soft=True)
        return out

    return {k: np.asarray(v) for k, v in jax.jit(jax.vmap(one))(jnp.arange(data.num_tasks)).items()}


def unit_value_sweep(data: methods.DeviceSplit, unit_cells: np.ndarray,
                     values) -> dict[str, np.ndarray]:
    """Scores the goal-agnostic priors "true terrain, every unit at reward -c".

    These are the rewards a perfect visual prior can express without the demos. For
    each c it gives the MaxEnt loss of the test environment's exact expert visitations
    (what MandRIL's outer loop minimises) and the hard-optimal policy's EVD (what the
    paper reports), to show where the two disagree.

    Args:
      data: the split on the device.
      unit_cells: [N, E, 3, S] bool unit footprints (from the loaded split).
      values: the costs c >= 0 to try, [V].

    Returns:
      nll: [V, N]; evd_hard: [V, N]; nll_true: [N], the loss of the true reward.
    """
    mdp = task_lib.spriteworld_mdp()
    cells = jnp.asarray(unit_cells[: data.num_tasks, 1]).any(1)  # [N, S], test env
    costs = jnp.asarray(values, jnp.float32)

    def one(i):
        task_mdp = mdp.replace(init=data.init[i, 1])
        true = -data.cost[i, 1]

        def at(c):
            reward = jnp.where(cells[i], -c, true)
            return (irl.maxent_nll_from_visitations(task_mdp, reward, data.expert_counts[i, 1]),
                    irl.evd_of_reward(task_mdp, true, reward))

        nll, evd = jax.vmap(at)(costs)
        nll_true = irl.maxent_nll_from_visitations(task_mdp, true, data.expert_counts[i, 1])
        return nll, evd, nll_true

    nll, evd, nll_true = jax.jit(jax.vmap(one))(jnp.arange(data.num_tasks))
    return {"nll": np.asarray(nll).T, "evd_hard": np.asarray(evd).T,
            "nll_true": np.asarray(nll_true)}


# A task "in the tail": above twice the goal-unknown oracle's ~7, where a hard policy
# parks on an obstacle for a few steps (each such step costs 7 more than dirt).
TAIL_EVD = 15.0


def meta_val_scores(method: str, cfg: Config, params, val: methods.DeviceSplit,
                    num_demos: int, lr: float | None = None,
                    adapt_start: str = "demos") -> dict:
    """Hard EVD in the held-out environment on meta-val after adapting on `num_demos`:
    mean +- 95% CI at the best step count, after cfg.inner_steps steps, and of the prior;
    and the `reward_gaps` and `hard_policy_steps` of the prior's and the best step's
    rewards there, averaged over tasks, and the best step's `evd_obstacles_capped`;
    and the tail at the best step, which a mean and CI over 32 tasks hide: the median,
    the worst task, the fraction of tasks above `TAIL_EVD`, and `per_task` lists (EVD
    before adapting and at the best step, the demos' steps on the goal, the best
    step's hard policy's steps on goal and obstacles, its goal and obstacle gaps to
    dirt). Floats and lists: the result is JSON-serialisable. The SGD step size is
    `lr`, or cfg.inner_lr when None; `adapt_start` as in `adapt_and_score`.
    """
    scores = adapt_and_score(method, cfg, params, val, num_demos=num_demos,
                             steps=cfg.adapt_steps, lr=cfg.inner_lr if lr is None else lr,
                             keep_rewards=True, adapt_start=adapt_start)
    evd = scores["evd_test_hard"]  # [tasks, steps + 1]
    best = pick_step(evd)
    cost, init = np.asarray(val.cost[:, 1]), np.asarray(val.init[:, 1])
    out = {"demos": num_demos, "best_step": best, "evd_best_step": mean_ci(evd[:, best]),
           "evd_inner_steps": mean_ci(evd[:, cfg.inner_steps]),
           "evd_prior": mean_ci(evd[:, 0]),
           "evd_best_step_median": float(np.median(evd[:, best])),
           "evd_best_step_max": float(evd[:, best].max()),
           "tail_best_step": float((evd[:, best] > TAIL_EVD).mean())}
    for when, step in (("prior", 0), ("best_step", best)):
        reward = scores["reward_test"][:, step]
        gaps, steps = reward_gaps(reward, cost), hard_policy_steps(reward, cost, init)
        out[f"gaps_{when}"], out[f"steps_{when}"] = _means(gaps), _means(steps)
    # (the loop's last gaps and steps are the best step's, kept per task below)
    out["evd_best_step_obstacles_capped"] = mean_ci(
        evd_obstacles_capped(scores["reward_test"][:, best], cost, init))
    # Per task, for looking at the tail: what the demos showed and what the hard policy
    # of the best step's reward did.
    goal_train = np.asarray(val.cost[:, 0]) == task_lib.GOAL_COST  # [N, S]
    demos = np.asarray(val.demo_states[:, 0, :num_demos])  # [N, n, T+1]
    out["per_task"] = {
        "evd_prior": evd[:, 0].tolist(), "evd_best_step": evd[:, best].tolist(),
        "demo_goal_steps": np.take_along_axis(
            goal_train[:, None], demos, axis=-1).sum((1, 2)).tolist(),
        "goal_steps": steps["goal"].tolist(), "obstacle_steps": steps["obstacle"].tolist(),
        "goal_gap": gaps["goal"].tolist(), "obstacle_gap": gaps["obstacle"].tolist(),
    }
    return out


def _means(per_task: dict[str, np.ndarray]) -> dict[str, float]:
    return {k: float(v.mean()) for k, v in per_task.items()}


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and the half-width of its 95% confidence interval (normal, 1.96 s.e.)."""
    x = np.asarray(x, np.float64)
    half = 1.96 * x.std(ddof=1) / np.sqrt(len(x)) if len(x) > 1 else float("nan")
    return float(x.mean()), float(half)


def adapted_rewards(
    method: str, cfg: Config, params, data: methods.DeviceSplit, task: int, *,
    num_demos: int, steps: int, lr: float, optimizer: str = "sgd", key=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns one task's test-environment reward [S] before and after adaptation.

    Uses the same rule as `adapt_and_score` (`params=None` with `key`: from scratch).
    """
    mdp = task_lib.spriteworld_mdp()
    fn = methods.reward_fn(method, cfg)
    if params is None:
        params = methods.init_params(method, cfg, key)
    target = maml.demo_target(mdp, data.image[task, 0], data.demo_states[task, 0, :num_demos])
    tx = maml.inner_sgd(lr) if optimizer == "sgd" else optax.adam(lr)
    state = tx.init(params)
    step = jax.jit(lambda p, s: _sgd_step(tx, p, s, mdp, fn, target))
    before = np.asarray(fn(params, data.image[task, 1]))
    for _ in range(steps):
        params, state = step(params, state)
    return before, np.asarray(fn(params, data.image[task, 1]))


def _sgd_step(tx, params, state, mdp, fn, target):
    grads = jax.grad(maml.irl_loss)(params, mdp, fn, target)
    updates, state = tx.update(grads, state, params)
    return optax.apply_updates(params, updates), state
