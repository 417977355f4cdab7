"""SpriteWorld as a training family: its methods as values (`Method`: net, training
loss, meta-test adaptation rule; `METHODS_BY_NAME`), meta-test adaptation and EVD scoring.

A split of the data set lives on the device as `DeviceSplit`. For training, the
meta-train split is laid out in strata [B, K, ...], one per batch slot, sharded over
devices (`jmandril.parallel`); each slot draws its task inside `jit` with its own key,
so no host round trip happens per step.

  mandril   Table 2 CNN on the image; MAML meta-objective (`maml.batch_meta_loss`).
  pretrain  the same CNN trained on every meta-train task's loss (averaged gradient),
            fine-tuned per test task with the same inner rule.
  democond  the CNN conditioned (FiLM) on an embedding of the demos' environment
            image and visitation map; no inner loop.
  lstm      the CNN conditioned (FiLM) on an LSTM's reading of the image features
            along the demos' paths in their environment; no inner loop.
  democond_paper, lstm_paper
            the appendix's literal forms: the demos' visitation map, or an LSTM's map
            of their (x, y) positions, as a fourth input channel of the same CNN; they
            never see the demos' environment.
  scratch   the same CNN from a fresh init per test task, adapted by Adam; not trained.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jmandril import family, irl, maml, nets, parallel, planning, prior
from jmandril.config import TRAINED, Config
from jmandril.envs.spriteworld import dataset as dataset_lib
from jmandril.envs.spriteworld import task as task_lib

ENV = "spriteworld"  # its configs' `env`, and their section's name
METHODS = TRAINED[ENV]
VAL_KEY = "val_evd_test_hard"  # meta-val hard EVD after the meta-trained inner steps


@struct.dataclass
class DeviceSplit:
    """A split on the device. N tasks, E = 2 environments, K demos.

    Attributes:
      image: [N, E, 80, 80, 3] uint8.
      init: [N, E, S] float32.
      cost: [N, E, S] float32.
      expert_counts: [N, E, S] float32, the expert's counts over t = 0..T-1.
      demo_states: [N, E, K, T+1] int32.
    """

    image: jax.Array
    init: jax.Array
    cost: jax.Array
    expert_counts: jax.Array
    demo_states: jax.Array

    @property
    def num_tasks(self) -> int:
        return self.image.shape[0]

    def check(self, prefix: tuple[int, ...] | None = None) -> None:
        """Asserts the fields' shapes agree, [*P, E, ...] with P = `prefix` (default: the
        image's leading axis); raises AssertionError naming the field otherwise."""
        p = self.image.shape[:-4] if prefix is None else tuple(prefix)
        chex.assert_shape(self.image, (*p, 2, task_lib.IMAGE_PX, task_lib.IMAGE_PX, 3))
        S = task_lib.GRID * task_lib.GRID
        chex.assert_shape([self.init, self.cost, self.expert_counts], (*p, 2, S))
        chex.assert_shape(self.demo_states, (*p, 2, None, task_lib.HORIZON + 1))
        chex.assert_type(self.demo_states, jnp.int32)

    @property
    def num_demos(self) -> int:
        return self.demo_states.shape[2]


def _device_fields(split: dataset_lib.Split) -> dict[str, np.ndarray]:
    return dict(
        image=split.image,
        init=split.init,
        cost=split.cost,
        expert_counts=split.expert_visitations[:, :, :-1].sum(2),
        demo_states=split.demo_states.astype(np.int32),
    )


def to_device(split: dataset_lib.Split, limit: int | None = None) -> DeviceSplit:
    """Puts a split (its first `limit` tasks) on the default device."""
    n = split.num_tasks if limit is None else min(limit, split.num_tasks)
    return DeviceSplit(**{k: jnp.asarray(v[:n]) for k, v in _device_fields(split).items()})


class Adaptation(NamedTuple):
    """A meta-test adaptation rule (`family.Scoring`'s per-method parts).

    Attributes:
      rates: cfg -> the step sizes validation tries (empty: scored once).
      step_cap: cfg -> the most steps validation scores.
      with_step_cap: (cfg, cap) -> cfg with that cap (`family.Scoring.with_step_cap`).
      score_grid: cfg -> the step counts validation scores (None: every step).
      adapt: (method, cfg, params, data, *, num_demos, lr, score_steps, seed,
        split_index, test_only, resume) -> {metric: [N, K]} (`family.Scoring.adapt`).
    """

    rates: Callable[[Config], list[float]]
    step_cap: Callable[[Config], int]
    with_step_cap: Callable[[Config, int], Config]
    score_grid: Callable[[Config], list[int] | None]
    adapt: Callable[..., dict]


class Method(NamedTuple):
    """A SpriteWorld method as a value (in the manner of optax's
    `GradientTransformation`): what its reward net is, how it is trained, and how
    meta-test adapts it. `METHODS_BY_NAME` holds them; configs, runs and results name
    them by `name`.

    Attributes:
      name: its name.
      net: cfg -> the flax module of its reward.
      conditional: whether the demos are an input of the net (no inner loop: meta-test
        scores it once, with the demos as its input).
      loss: (cfg, mdp, fn) -> loss(params, task, states, weights), one task's training
        loss (`task_loss`); None for a method that is not trained.
      adaptation: how meta-test adapts it (`Adaptation`).
    """

    name: str
    net: Callable[[Config], Any]
    conditional: bool
    loss: Callable | None
    adaptation: Adaptation


def get_method(method: str | Method) -> Method:
    """The method of a name (a `Method` is returned as it is)."""
    return family.method_of(METHODS_BY_NAME, method, "spriteworld")


def make_net(method: str | Method, cfg: Config):
    return get_method(method).net(cfg)


def is_conditional(method: str | Method) -> bool:
    return get_method(method).conditional


def cond_inputs(image: jax.Array, demo_image: jax.Array, demo_states: jax.Array,
                weights: jax.Array | None = None) -> tuple:
    """A conditional method's inputs: the scored environment's image [80, 80, 3], the
    demos' environment image [80, 80, 3] (uint8), its demos [N, T+1] and their weights
    [N] (None: uniform)."""
    return (image, demo_image, demo_states, nets.demo_weights(demo_states, weights))


def reward_fn(method: str | Method, cfg: Config):
    """Returns (params, inputs) -> reward [S] for the method's net."""
    m = get_method(method)
    return _reward_fn(m.net, m.conditional, cfg)


def _reward_fn(make: Callable[[Config], Any], conditional: bool, cfg: Config):
    net = make(cfg)
    if conditional:
        return lambda params, inputs: net.apply(
            params, nets.image_to_input(inputs[0]), nets.image_to_input(inputs[1]),
            inputs[2], inputs[3])
    return lambda params, image: net.apply(params, nets.image_to_input(image))


def init_params(method: str | Method, cfg: Config, key: jax.Array):
    net = make_net(method, cfg)
    image = jnp.zeros((80, 80, 3))
    if is_conditional(method):
        return net.init(key, image, image, jnp.zeros((1, task_lib.HORIZON + 1), jnp.int32),
                        jnp.ones((1,)))
    return net.init(key, image)


def _demo_mask(key: jax.Array, low: int, high: int, size: int) -> jax.Array:
    """Weights [size] of a demo count drawn uniformly from [low, high]: 1/n on the
    first n, zero after (the padding)."""
    n = jax.random.randint(key, (), low, high + 1)
    return jnp.where(jnp.arange(size) < n, 1.0 / n, 0.0).astype(jnp.float32)


def sample_slot(
    key: jax.Array, stratum: DeviceSplit, cfg: Config, method: str | Method = "mandril",
) -> tuple[maml.MetaTask, jax.Array, jax.Array]:
    """Draws one batch slot's task from its stratum (no host round trip; jittable).

    Args:
      key: the slot's key (`fold_in(step_key, slot)`).
      stratum: the slot's candidate tasks, leaves [K, ...].
      method: the method trained (its demo counts: D_tr's for MandRIL, cfg.train_demos
        to spriteworld.train_demos_max; the conditional models', spriteworld.cond_demos).

    Returns:
      task: MetaTask; train target per d_tr, test target per d_test (cfg.spriteworld).
      states: [K/2, T+1] the training environment's demos, in a random order, from
        which D_tr is taken (the conditional models' extra input).
      weights: [K/2] the demos' weights, 1/n on the first n drawn, 0 after.
    """
    stratum.check()
    mdp = task_lib.spriteworld_mdp()
    key_task, key_demos = jax.random.split(key)
    i = jax.random.randint(key_task, (), 0, stratum.num_tasks)
    sw = cfg.spriteworld
    half = stratum.num_demos // 2  # demos [0, half) adapt; [half, K) are disjoint, for D_test
    key_order, key_count = jax.random.split(key_demos)
    states = stratum.demo_states[i, 0][jax.random.permutation(key_order, half)]
    if is_conditional(method):
        low, high = sw.cond_demos
    else:
        low, high = cfg.train_demos, sw.train_demos_max or cfg.train_demos
    weights = _demo_mask(key_count, min(low, half), min(high, half), half)
    image0 = stratum.image[i, 0]
    if sw.d_tr == "demos":
        train = maml.demo_target(mdp, image0, states, weights)
    elif sw.d_tr == "expert_starts":
        train = expert_target_from_starts(mdp, image0, stratum.cost[i, 0],
                                          states[: cfg.train_demos, 0])
    else:
        train = maml.IRLTarget(image0, stratum.init[i, 0], stratum.expert_counts[i, 0])
    if sw.d_test == "same_env":
        test = maml.demo_target(mdp, image0, stratum.demo_states[i, 0][half:])
    elif sw.d_test == "other_env_demos":  # the paper's D_test
        test = maml.demo_target(mdp, stratum.image[i, 1], stratum.demo_states[i, 1])
    else:
        test = maml.IRLTarget(stratum.image[i, 1], stratum.init[i, 1],
                              stratum.expert_counts[i, 1])
    return maml.MetaTask(train=train, test=test), states, weights


def expert_target_from_starts(mdp, inputs, cost: jax.Array, starts: jax.Array
                              ) -> maml.IRLTarget:
    """The demos of `starts` in expectation: the expert's exact counts from them.

    What `maml.demo_target` of demos sampled from these start states estimates, without
    the sampling noise: the expert (the soft-optimal policy of the true reward, as the
    data's demos are drawn) is planned here and pushed forward from the starts.

    Args:
      cost: [S] the environment's true cost; starts: [n] int start states.
    """
    chex.assert_rank(starts, 1)
    start = jax.nn.one_hot(starts, mdp.num_states, dtype=cost.dtype).mean(0)
    task_mdp = mdp.replace(init=start)
    _, log_policy = planning.soft_value_iteration(task_mdp, -cost)
    return maml.IRLTarget(inputs, start, planning.visitation_counts(task_mdp, log_policy))


def _mandril_loss(cfg: Config, mdp, fn):
    def loss(params, task: maml.MetaTask, states: jax.Array, weights: jax.Array) -> jax.Array:
        return maml.meta_loss(params, mdp, fn, task, inner_steps=cfg.inner_steps,
                              inner_lr=cfg.inner_lr, first_order=cfg.first_order)
    return loss


def _pretrain_loss(cfg: Config, mdp, fn):
    def loss(params, task: maml.MetaTask, states: jax.Array, weights: jax.Array) -> jax.Array:
        # One net fitted to both of every task's environments.
        return 0.5 * (maml.irl_loss(params, mdp, fn, task.train)
                      + maml.irl_loss(params, mdp, fn, task.test))
    return loss


def _conditional_loss(cfg: Config, mdp, fn):
    def loss(params, task: maml.MetaTask, states: jax.Array, weights: jax.Array) -> jax.Array:
        # The training environment's image and demos are an input; the loss is
        # D_test's (the other environment's).
        inputs = cond_inputs(task.test.inputs, task.train.inputs, states, weights)
        return maml.irl_loss(params, mdp, fn, task.test.replace(inputs=inputs))
    return loss


def task_loss(method: str | Method, cfg: Config):
    """Returns loss(params, task, states, weights) -> scalar: one task's training loss."""
    m = get_method(method)
    if m.loss is None:
        raise ValueError(f"{m.name} is not trained; the trained methods are "
                         f"{', '.join(METHODS)}.")
    return m.loss(cfg, task_lib.spriteworld_mdp(), reward_fn(m, cfg))


def slot_loss(method: str | Method, cfg: Config) -> parallel.SlotLoss:
    """The loss of one meta-batch slot: sample its task, then `task_loss`."""
    loss = task_loss(method, cfg)

    def fn(params, key, stratum: DeviceSplit, slot):
        task, states, weights = sample_slot(jax.random.fold_in(key, slot), stratum, cfg,
                                            method)
        return loss(params, task, states, weights)

    return fn


def load_train_strata(data_dir: str, cfg: Config, mesh) -> DeviceSplit:
    """Loads this process's strata of meta-train as global [B, K, ...] arrays.

    Only the rows of the slots on this process's devices are read from disk.
    """
    manifest = dataset_lib.read_manifest(data_dir)
    num_tasks = manifest["splits"]["meta_train"]["num_tasks"]
    if cfg.batch_size > num_tasks:
        raise ValueError(f"batch_size {cfg.batch_size} exceeds the {num_tasks} meta-train "
                         "tasks.")
    rows = parallel.strata_rows(num_tasks, cfg.batch_size)
    start, stop = parallel.local_slot_range(mesh, cfg.batch_size)
    local = rows[start:stop]  # [B_local, K]
    wanted = np.unique(local)
    split = dataset_lib.load_split(data_dir, "meta_train", rows=wanted)
    where = np.searchsorted(wanted, local)  # position of each row in `wanted`
    fields = _device_fields(split)
    return DeviceSplit(**parallel.shard_slots(
        {k: v[where] for k, v in fields.items()}, mesh, cfg.batch_size))


# ---- Meta-test adaptation and scoring ---------------------------------------------

# EVD in the training environment (where the demos come from, the paper's Fig. 7) and
# in the test environment (the same units at new positions, Figs. 4/5), for the
# hard-optimal policy (the paper's metric) and for the soft (MaxEnt) policy.
METRICS = ("evd_train_hard", "evd_test_hard", "evd_train_soft", "evd_test_soft")


def _score(fn, params, data: DeviceSplit, i, inputs_for, test_only=False):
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


def adapt_and_score(
    method: str | Method,
    cfg: Config,
    params,
    data: DeviceSplit,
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
    resume: dict | None = None,
) -> dict[str, np.ndarray]:
    """Adapts on each task's first `num_demos` training-environment demos.

    Args:
      method: a `Method` or its name; conditional methods are scored without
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

    resume: a dict the caller keeps for one adaptation (these data, demos, start
      parameters, step size and rule) across calls with more steps: a call continues
      from the state the last one left there (its parameters, optimiser state and
      scores so far), and leaves its own. Steps are the same compiled calls in the same
      order, so the scores are bitwise those of adapting from step 0 (a step-cap
      doubling on validation need not redo the steps it has). A state that does not
      fit the call (other rule, fewer steps, other scored counts) is not used.

    A step whose gradient or parameters are not finite is not taken: that task keeps
    its last finite parameters (its last finite reward is scored) and is marked
    "diverged" from then on.

    Returns:
      dict metric -> [N, K] array, K = steps + 1 (before and after each step) or, with
      `score_steps` (increasing step counts), len(score_steps); conditional methods
      give [N, 1]. "diverged" [N, K] bool: whether the task has hit a non-finite
      step. With `test_only`, only the test environment's metrics (half the
      scoring). With `keep_rewards` (non-conditional methods), also "reward_test"
      [N, K, S], the test environment's learned reward at the same step counts.
    """
    data.check()
    m = get_method(method)
    half = data.num_demos // 2
    if not 1 <= num_demos <= half:
        raise ValueError(f"num_demos must lie in [1, {half}] for this data, got {num_demos}.")
    n = data.num_tasks
    demos = data.demo_states[:, 0, :num_demos]  # [N, n, T+1]
    # Keyed by the net, not the name: methods of one net share their programs.
    compiled = _compiled(m.net, m.conditional, _program_config(cfg), optimizer, adapt_start)
    rate = jnp.asarray(lr, jnp.float32)  # an argument: one compiled program for every rate

    if m.conditional:
        out = compiled.score_conditional(params, data, demos, test_only)
        return {k: np.asarray(v)[:, None] for k, v in out.items()}

    at = range(steps + 1) if score_steps is None else list(score_steps)
    if not at or list(at) != sorted(set(at)) or not 0 <= at[0] <= at[-1] <= steps:
        raise ValueError(f"score_steps must be increasing step counts in [0, {steps}], "
                         f"got {list(at)}.")
    metrics = tuple(m for m in METRICS if "_test_" in m) if test_only else METRICS
    rule = (m.name, optimizer, adapt_start, num_demos, float(lr), test_only, keep_rewards)
    state = (resume or {}).get("state")
    if state is not None and (state["rule"] != rule or state["t"] > at[-1]
                              or state["scored"] != [s for s in at if s <= state["t"]]):
        state = None  # made for another call: start again
    targets = compiled.targets(data, demos)
    if state is not None:
        t0, params, opt_state, diverged = state["t"] + 1, *state["carry"]
        history = {k: list(v) for k, v in state["history"].items()}
    else:
        if params is None:
            params = jax.vmap(lambda k: init_params(m, cfg, k))(jax.random.split(key, n))
        else:
            params = jax.tree_util.tree_map(lambda p: jnp.broadcast_to(p, (n,) + p.shape),
                                            params)
        opt_state = jax.vmap(compiled.make_tx(rate).init)(params)
        diverged = jnp.zeros((n,), bool)
        t0, history = 0, {k: [] for k in metrics + ("diverged",)
                          + (("reward_test",) if keep_rewards else ())}
    for t in range(t0, at[-1] + 1):
        if t:
            params, opt_state, diverged = compiled.step(rate, params, opt_state, targets,
                                                        diverged)
        if t not in at:
            continue
        for k, v in compiled.score(params, data, test_only).items():
            history[k].append(np.asarray(v))
        history["diverged"].append(np.asarray(diverged))
        if keep_rewards:
            history["reward_test"].append(np.asarray(compiled.test_rewards(params, data)))
    if resume is not None:
        resume["state"] = {"rule": rule, "t": at[-1], "scored": list(at),
                           "carry": (params, opt_state, diverged),
                           "history": {k: list(v) for k, v in history.items()}}
    return family.last_finite({k: np.stack(v, axis=1) for k, v in history.items()},
                              metrics)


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


def _program_config(cfg: Config) -> Config:
    """The fields of cfg that `_compiled`'s programs read (the nets' widths, the task
    batching), the rest left at their defaults: a step cap's doubling on validation, or
    another run's training knobs, reuse the programs already compiled (bitwise the same
    code) rather than compiling them again."""
    sw = cfg.spriteworld
    return Config(task_map=cfg.task_map, task_chunk=cfg.task_chunk, spriteworld=type(sw)(
        widths=sw.widths, lstm_hidden=sw.lstm_hidden, lstm_embedding=sw.lstm_embedding,
        cond_embedding=sw.cond_embedding))


@functools.cache
def _compiled(net: Callable[[Config], Any], conditional: bool, cfg: Config, optimizer: str,
              adapt_start: str = "demos") -> types.SimpleNamespace:
    """Jitted adaptation and scoring functions, built once per (net, nets' widths and
    batching, rule): `cfg` is a `_program_config`, and these programs read no other field.

    Data, demos, targets and the step size are arguments, not closed-over constants, so
    evaluating more splits, demo counts and step sizes reuses the compiled code (same
    shapes: no retrace); the outputs are bitwise those of a program compiled for one
    step size (`tests/test_train.py`, the golden files).
    Tasks are batched as in training (cfg.task_map, cfg.task_chunk tasks per call,
    `parallel.chunked_task_map`): adapted parameters differ per task, and on XLA:CPU
    a vmap over them makes grouped convolutions, about 6 times slower than "unroll"
    (`jmandril bench batching`).
    """
    mdp = task_lib.spriteworld_mdp()
    fn = _reward_fn(net, conditional, cfg)

    def make_tx(lr):
        return maml.inner_sgd(lr) if optimizer == "sgd" else optax.adam(lr)

    per_task = functools.partial(parallel.chunked_task_map, task_map=cfg.task_map,
                                 chunk=cfg.task_chunk)

    def one_step(lr, x):
        tx = make_tx(lr)
        p, s, t, bad = x
        g = jax.grad(maml.irl_loss)(p, mdp, fn, t)
        p, s, ok = maml.finite_step(tx, g, s, p)
        return p, s, bad | ~ok

    step_tasks = per_task(one_step)

    def step(lr, params, opt_state, targets, diverged):
        return step_tasks(lr, (params, opt_state, targets, diverged))

    def scorer(test_only, conditional):
        def one(shared, x):
            if conditional:
                (params, data), (i, demos_i) = shared, x
                return _score(fn, params, data, i, lambda e: cond_inputs(
                    data.image[i, e], data.image[i, 0], demos_i), test_only)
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

    return types.SimpleNamespace(make_tx=make_tx, step=step, score=score,
                                 test_rewards=test_rewards,
                                 score_conditional=score_conditional, targets=targets)


def reference_evds(data: DeviceSplit, unit_cells: np.ndarray) -> dict[str, np.ndarray]:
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


def adapted_rewards(
    method: str, cfg: Config, params, data: DeviceSplit, task: int, *,
    num_demos: int, steps: int, lr: float, optimizer: str = "sgd", key=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Returns one task's test-environment reward [S] before and after adaptation.

    Uses the same rule as `adapt_and_score` (`params=None` with `key`: from scratch).
    """
    mdp = task_lib.spriteworld_mdp()
    fn = reward_fn(method, cfg)
    if params is None:
        params = init_params(method, cfg, key)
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


def val_demo_counts(method: str, cfg: Config, most: int) -> list[int]:
    """The demo counts (at most `most`) whose mean meta-val EVD is the validation score:
    spriteworld.val_demos for every method (protocol v2), else v1's: `train_demos` for
    MandRIL and pre-training, the ends of spriteworld.cond_demos for the conditional
    models."""
    sw = cfg.spriteworld
    counts = sw.val_demos or (sw.cond_demos if is_conditional(method) else (cfg.train_demos,))
    return sorted({min(n, most) for n in counts})


def validate(method: str, cfg: Config, params, val: DeviceSplit) -> float:
    """Meta-val's mean hard EVD in the test environments after the meta-trained
    adaptation on each of `val_demo_counts` demos (MandRIL and pre-training:
    `inner_steps` SGD steps at inner_lr; the conditional models: the demos as input),
    averaged over the counts."""
    steps = 0 if is_conditional(method) else cfg.inner_steps
    return float(np.mean([
        adapt_and_score(method, cfg, params, val, num_demos=n, steps=steps, lr=cfg.inner_lr,
                        test_only=True, score_steps=[steps])["evd_test_hard"][:, -1].mean()
        for n in val_demo_counts(method, cfg, val.num_demos // 2)]))


def load_val(data_dir: str, cfg: Config) -> DeviceSplit:
    return to_device(dataset_lib.load_split(data_dir, "meta_val"), cfg.val_tasks)


# D_tr forms of MandRIL that the experiment trains side by side.
MANDRIL_FORMS = ("expert", "demos")


def run_specs(cfg: Config) -> list[family.RunSpec]:
    """The runs of the SpriteWorld experiment (`experiment.reproduce`): MandRIL with each
    D_tr form ("mandril_expert": the exact expert visitations; "mandril_demos": the
    paper's sampled demos, train_demos..train_demos_max of them), pre-training, and the
    conditional baselines with their outer rate tuned over spriteworld.cond_outer_lrs.

    Every run names its D_tr, so the config's default (which MandRIL run the tables
    call "mandril", `headline_names`) changes no run.
    """
    pin = {"spriteworld": {"d_tr": "expert"}}  # the others do not read D_tr's form
    specs = [family.RunSpec(f"mandril_{form}", "mandril", {"spriteworld": {"d_tr": form}})
             for form in MANDRIL_FORMS]
    specs.append(family.RunSpec("pretrain", "pretrain", pin))
    paper = cfg.spriteworld.paper_conditional
    specs += [family.RunSpec(m, m, pin, outer_lrs=tuple(cfg.spriteworld.cond_outer_lrs))
              for m in METHODS if is_conditional(m) and (paper or not m.endswith("_paper"))]
    return specs


def ablation_specs() -> dict[str, tuple[family.RunSpec, str]]:
    """The ablations of docs/ablations.md that `reproduce --ablation NAME` runs: NAME ->
    (the run, the run whose tuned pick it trains with and is compared with).

      d_test  the paper's own MandRIL: D_tr and D_test both sampled demos (D_test the
              other environment's), beside "mandril_demos", whose D_test is that
              environment's exact expert visitations.
    """
    return {"d_test": (family.RunSpec(
        "mandril_demos_dtest_demos", "mandril",
        {"spriteworld": {"d_tr": "demos", "d_test": "other_env_demos"}}), "mandril_demos")}


def tuning_grids(cfg: Config) -> dict[str, dict]:
    """Protocol v2's tuning grids (rule 3), {run name: {config key: values}}: MandRIL's
    beta x inner steps x outer rate, the same for both D_tr forms; the outer rate of
    pre-training and of the conditional models. Empty where the config tunes nothing."""
    mandril = {"inner_lr": cfg.tune_inner_lrs, "inner_steps": cfg.tune_inner_steps,
               "outer_lr": cfg.tune_outer_lrs}
    grids = {f"mandril_{form}": mandril for form in MANDRIL_FORMS} if any(
        mandril.values()) else {}
    if cfg.baseline_outer_lrs:
        grids.update({spec.name: {"outer_lr": cfg.baseline_outer_lrs}
                      for spec in run_specs(cfg) if get_method(spec.method) is not MANDRIL})
    return grids


def prior_tasks(split: dataset_lib.Split) -> list[prior.Task]:
    """A split's tasks as a `jmandril.prior` task family: each task's training
    environment (its image in [0, 1] and its demos) with the test environment, the same
    units elsewhere, as its `test`. `prior.fit_prior(tasks, nets.RewardCNN(...), ...)`
    then meta-trains MandRIL with the paper's D_tr (sampled demos) and a demo D_test."""
    def env(i: int, e: int) -> prior.Task:
        return prior.Task(task_lib.spriteworld_mdp(split.init[i, e]),
                          nets.image_to_input(jnp.asarray(split.image[i, e])),
                          jnp.asarray(split.demo_states[i, e], jnp.int32))

    return [env(i, 0).replace(test=env(i, 1)) for i in range(split.num_tasks)]


def headline_names(cfg: Config) -> dict[str, str]:
    """Run name -> the name the tables give it: the config's D_tr form is "mandril"."""
    return {f"mandril_{cfg.spriteworld.d_tr}": "mandril"}


# ---- The scoring protocol (`family.Scoring`) --------------------------------------

TEST_SPLITS = ("test_new_positions", "test_new_sprites")


def _load_eval(data_dir: str, split: str, cfg: Config, limit: int = 0) -> DeviceSplit:
    del cfg
    return to_device(dataset_lib.load_split(data_dir, split), limit or None)


def _every_step(cfg: Config) -> None:
    return None


def _scratch_score_grid(cfg: Config) -> list[int] | None:
    """Learning from scratch's scored step counts, cfg.scratch_score_steps (None: every
    step)."""
    return list(cfg.scratch_score_steps) if cfg.scratch_score_steps else None


def _scratch_with_step_cap(cfg: Config, cap: int) -> Config:
    """cfg with `cap` steps from scratch; the scored counts go on past the old cap at a
    third of it apart (300 -> 400, 500, 600)."""
    old = cfg.scratch_steps
    more = tuple(range(old + old // 3, cap + 1, old // 3)) if old >= 3 else ()
    counts = cfg.scratch_score_steps and tuple(cfg.scratch_score_steps) + tuple(
        t for t in more if t > old) + ((cap,) if not more or more[-1] != cap else ())
    return cfg.replace(scratch_steps=cap, scratch_score_steps=counts)


def _sgd_adapt(method: Method, cfg: Config, params, data: DeviceSplit, *, num_demos: int,
               lr: float | None, score_steps=None, seed: int = 0, split_index: int = 0,
               test_only: bool = False, resume: dict | None = None):
    """SGD on `params` (the inner rule); lr None: a conditional method, scored once (its
    demos are an input)."""
    del seed, split_index
    return adapt_and_score(method, cfg, params, data, num_demos=num_demos,
                           steps=cfg.adapt_steps, lr=cfg.inner_lr if lr is None else lr,
                           score_steps=score_steps, test_only=test_only, resume=resume)


def _scratch_adapt(method: Method, cfg: Config, params, data: DeviceSplit, *,
                   num_demos: int, lr: float, score_steps=None, seed: int = 0,
                   split_index: int = 0, test_only: bool = False,
                   resume: dict | None = None):
    """Adam from a Glorot init per task, keyed by `seed` (meta-val) or `seed + 1`
    (meta-test); `params` is not read."""
    del params
    key = jax.random.key(seed if split_index < 0 else seed + 1)
    return adapt_and_score(method, cfg, None, data, num_demos=num_demos,
                           steps=cfg.scratch_steps, lr=lr, optimizer="adam", key=key,
                           score_steps=score_steps, test_only=test_only, resume=resume)


# Meta-test's three adaptation rules.
SGD_FROM_PRIOR = Adaptation(
    rates=lambda cfg: list(cfg.adapt_lrs or (cfg.inner_lr,)),
    step_cap=lambda cfg: cfg.adapt_steps,
    with_step_cap=lambda cfg, cap: cfg.replace(adapt_steps=cap),
    score_grid=_every_step, adapt=_sgd_adapt)
ADAM_FROM_SCRATCH = Adaptation(
    rates=lambda cfg: list(cfg.scratch_lrs or (cfg.scratch_lr,)),
    step_cap=lambda cfg: cfg.scratch_steps,
    with_step_cap=_scratch_with_step_cap, score_grid=_scratch_score_grid,
    adapt=_scratch_adapt)
DEMOS_AS_INPUT = SGD_FROM_PRIOR._replace(rates=lambda cfg: [])  # scored once


def _cnn(cfg: Config):
    return nets.RewardCNN(tuple(cfg.spriteworld.widths))


def _democond(cfg: Config):
    return nets.DemoConditionalCNN(tuple(cfg.spriteworld.widths),
                                   embedding=cfg.spriteworld.cond_embedding)


def _lstm(cfg: Config):
    sw = cfg.spriteworld
    return nets.LSTMConditionalCNN(tuple(sw.widths), hidden=sw.lstm_hidden,
                                   embedding=sw.lstm_embedding)


def _democond_paper(cfg: Config):
    return nets.DemoMapCNN(tuple(cfg.spriteworld.widths))


def _lstm_paper(cfg: Config):
    sw = cfg.spriteworld
    return nets.LSTMMapCNN(tuple(sw.widths), hidden=sw.lstm_hidden,
                           embedding=sw.lstm_embedding)


MANDRIL = Method("mandril", _cnn, False, _mandril_loss, SGD_FROM_PRIOR)
PRETRAIN = Method("pretrain", _cnn, False, _pretrain_loss, SGD_FROM_PRIOR)
SCRATCH = Method("scratch", _cnn, False, None, ADAM_FROM_SCRATCH)
DEMOCOND = Method("democond", _democond, True, _conditional_loss, DEMOS_AS_INPUT)
LSTM = Method("lstm", _lstm, True, _conditional_loss, DEMOS_AS_INPUT)
DEMOCOND_PAPER = Method("democond_paper", _democond_paper, True, _conditional_loss,
                        DEMOS_AS_INPUT)
LSTM_PAPER = Method("lstm_paper", _lstm_paper, True, _conditional_loss, DEMOS_AS_INPUT)
METHODS_BY_NAME = {m.name: m for m in (MANDRIL, PRETRAIN, SCRATCH, DEMOCOND, LSTM,
                                       DEMOCOND_PAPER, LSTM_PAPER)}
assert set(METHODS) == {n for n, m in METHODS_BY_NAME.items() if m.loss is not None}


def _adapt(method: str, cfg: Config, params, data: DeviceSplit, **kw):
    """`adapt_and_score` by the method's rule (`Method.adaptation`)."""
    m = get_method(method)
    return m.adaptation.adapt(m, cfg, params, data, **kw)


def _references(data_dir: str, split: str, data: DeviceSplit) -> dict[str, np.ndarray]:
    cells = dataset_lib.load_split(data_dir, split).unit_cells
    return reference_evds(data, cells)


SCORING = family.Scoring(
    val_split="meta_val", test_splits=TEST_SPLITS, metrics=METRICS,
    picks={"hard": "evd_test_hard", "soft": "evd_test_soft"},
    metric_kind={m: m.split("_")[2] for m in METRICS}, higher_is_better=False,
    baselines=("scratch",), load=_load_eval, max_demos=lambda data: data.num_demos // 2,
    rates=lambda method, cfg: get_method(method).adaptation.rates(cfg), adapt=_adapt,
    references=_references, groups=lambda data: {},
    score_grid=lambda method, cfg: get_method(method).adaptation.score_grid(cfg),
    step_cap=lambda method, cfg: get_method(method).adaptation.step_cap(cfg),
    with_step_cap=lambda method, cfg, cap: get_method(method).adaptation.with_step_cap(
        cfg, cap),
    default_demos=(1, 2, 3, 5, 10, 20))

def check_data(data_dir: str, splits: tuple[str, ...]) -> None:
    for split in splits:
        dataset_lib.load_split(data_dir, split)


FAMILY = family.Family(
    name=ENV, methods=METHODS, val_key=VAL_KEY, default_data="data/spriteworld",
    read_manifest=dataset_lib.read_manifest, load_train_strata=load_train_strata,
    load_val=load_val, init_params=init_params, slot_loss=slot_loss, validate=validate,
    scoring=SCORING, check_data=check_data)
