"""A prior over intent for your own task family, in the shape of optax and imitation:
plain functions, parameters in and out.

  tasks = [prior.Task(mdp, inputs, demos), ...]     # a task family
  p = prior.fit_prior(tasks, reward_net, prior.PriorConfig(), key)   # MandRIL
  params, reward = prior.adapt(p, new_task, demos, steps=5)          # few-shot IRL
  params, reward = prior.maxent_irl(reward_net, new_task, demos, key)  # from scratch
  print(prior.evaluate(p, new_tasks, true_rewards, key=key))   # EVD beside both baselines

A task is an MDP, what the reward net reads per state (`inputs` [S, ...]) and its
demonstrations (states [K, T+1], e.g. from `envs.gym.demo_states`). MandRIL meta-trains
the net's initialisation so that `inner_steps` of SGD on `train_demos` demos minimise
the MaxEnt loss of the task's other demos (second-order MAML through the planner), of
a test environment's demos, or of the expert's exact visitations where a task has them.
SpriteWorld and Houses are families of this kind (`envs.*.methods.prior_tasks`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn
from flax import struct
from tqdm.auto import tqdm

from jmandril import irl, maml, parallel
from jmandril.io import DataError, atomic_path
from jmandril.mdp import TabularMDP
from jmandril.stats import mean_ci


@struct.dataclass
class Task:
    """One task of a family. A pytree (batching maps over its leaves), so it is checked
    where it is used (`fit_prior`, `adapt`, `evaluate`), not when it is made.

    Attributes:
      mdp: its MDP (S states, horizon T).
      inputs: what the reward net reads, giving [S] rewards: [S, ...] rows, one per state
        (MiniGrid's grids), one observation of the whole environment (SpriteWorld's
        image), or any pytree the net takes (Houses' `patches.PatchCode`).
      demos: [K, T+1] int demonstration states.
      test: optional, the same task in another environment (a new layout of the same
        intent, as SpriteWorld's test environments): a Task of the same S and T, without
        its own `test`. With it, `fit_prior` scores each adaptation on that
        environment's demos, so the prior learns what carries over (the paper's
        D_test); without it, on the task's own demos after the first `train_demos`.
      expert_counts: optional [S], the expert's discounted visitation counts over
        t = 0..T-1 from the MDP's start distribution (`planning.visitation_counts`).
        Where the scored environment (`test`, else the task) has them, the adaptation
        is scored on these exact visitations instead of demos: a D_test that cannot be
        overfitted (Houses' MandRIL), and all K demos may then go to `train_demos`.
    """

    mdp: TabularMDP
    inputs: Any
    demos: jax.Array
    test: Task | None = None
    expert_counts: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class PriorConfig:
    """MandRIL's settings for `fit_prior`: the inner rule (SGD at inner_lr for
    inner_steps on the first train_demos demos of a task), the outer Adam rate (and an
    optional clip of the meta-gradient's global norm), the meta-batch and the number of
    meta-steps."""

    meta_steps: int = 300
    batch_size: int = 8
    inner_steps: int = 1
    inner_lr: float = 0.1
    outer_lr: float = 1e-3
    train_demos: int = 1
    task_map: str = "auto"  # parallel.map_tasks: unrolled on the CPU, vmap elsewhere
    clip_norm: float | None = None  # clip each meta-gradient to this global norm

    def __post_init__(self):
        if self.task_map not in parallel.TASK_MAPS:
            raise ValueError(f"PriorConfig.task_map must be one of {parallel.TASK_MAPS}, "
                             f"got {self.task_map!r}.")
        for name in ("meta_steps", "batch_size", "inner_steps", "train_demos"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 1):
                raise ValueError(f"PriorConfig.{name} must be an int >= 1, got "
                                 f"{getattr(self, name)!r}.")
        if self.clip_norm is not None and (
                isinstance(self.clip_norm, bool) or not isinstance(self.clip_norm, (int, float))
                or not 0 < self.clip_norm < float("inf")):
            raise ValueError(f"PriorConfig.clip_norm must be None or a finite number > 0, "
                             f"got {self.clip_norm!r}.")
        for name in ("inner_lr", "outer_lr"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (
                    0 < value < float("inf")):
                raise ValueError(f"PriorConfig.{name} must be a finite number > 0, got "
                                 f"{getattr(self, name)!r}.")


@dataclasses.dataclass(frozen=True)
class Prior:
    """A fitted prior: the net, its meta-learned parameters, the config, the losses."""

    reward_net: nn.Module
    params: Any
    config: PriorConfig
    losses: np.ndarray  # [steps] meta-loss per step taken
    # [V, 2] (steps taken, mean validation meta-loss) at each validation of `fit_prior`'s
    # val_tasks; with them, `params` are those of the lowest, taken at `best_step`.
    val_losses: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2)))
    best_step: int | None = None


def _make_fns(net: nn.Module):
    def reward_fn(params, inputs):
        r = net.apply(params, inputs)
        return r.reshape(r.shape[0]) if r.ndim == 2 and r.shape[1] == 1 else r

    grad = jax.jit(lambda p, mdp, target: jax.grad(maml.irl_loss)(p, mdp, reward_fn, target))
    return reward_fn, jax.jit(reward_fn), grad


@functools.partial(jax.jit, static_argnums=0)
def _update(make_tx, grads, state, params, lr):
    """One optimiser step of `make_tx(lr)` (optax.sgd, optax.adam), compiled: eager optax
    runs a dispatch per leaf and per op, most of a small net's adaptation time."""
    updates, state = make_tx(lr).update(grads, state, params)
    return optax.apply_updates(params, updates), state


_FNS: dict = {}  # net (or its id, where a field does not hash) -> (net, compiled set)
_FNS_MAX = 32  # bounded: a program that makes many nets does not keep every compilation


def _fns(net: nn.Module):
    """The net's reward function, its jitted form and the jitted IRL gradient, made once
    per net (so that adapting many tasks compiles once). Linen modules hash by their
    fields, so equal nets share one set; a net with an unhashable field (a list) is
    kept by identity, the stored net keeping its id from being reused."""
    try:
        hash(net)
        key = net
    except TypeError:
        key = ("id", id(net))
    if key not in _FNS:
        if len(_FNS) >= _FNS_MAX:
            _FNS.pop(next(iter(_FNS)))  # the oldest
        _FNS[key] = (net, _make_fns(net))
    return _FNS[key][1]


def _reward_fn(net: nn.Module):
    return _fns(net)[0]


def _shapes(inputs) -> Any:
    """The inputs' shape (a pytree's: its structure with each leaf's shape)."""
    if isinstance(inputs, (jax.Array, np.ndarray)):
        return np.shape(inputs)
    return jax.tree_util.tree_map(np.shape, inputs)


def _stack(tasks: Sequence[Task], need_demos: int) -> Task:
    if len(tasks) < 2:
        raise ValueError(f"a task family needs at least 2 tasks, got {len(tasks)}.")
    first = tasks[0]
    for i, t in enumerate(tasks):
        if not isinstance(t, Task):
            raise TypeError(f"task {i} is a {type(t).__name__}, not a prior.Task.")
        if (t.test is None) != (first.test is None):
            raise ValueError(f"task {i} {'has no' if t.test is None else 'has a'} test "
                             f"environment and task 0 {'has' if t.test is None else 'has not'}"
                             ": give every task one, or none.")
        if (t.expert_counts is None) != (first.expert_counts is None):
            raise ValueError(f"task {i} {'has no' if t.expert_counts is None else 'has'} "
                             f"expert_counts and task 0 "
                             f"{'has' if t.expert_counts is None else 'has not'}: give every "
                             "task them, or none.")
    if first.test is not None:
        if any(t.test.test is not None for t in tasks):
            raise ValueError("a task's test environment cannot have its own test.")
        tests = _stack([t.test for t in tasks], 1)
        own = _stack([t.replace(test=None) for t in tasks], need_demos)
        if (tests.mdp.num_states, tests.mdp.horizon) != (own.mdp.num_states, own.mdp.horizon) \
                or _shapes(tests.inputs) != _shapes(own.inputs):
            raise ValueError("the test environments' S, T or inputs differ from the tasks'.")
        return own.replace(test=tests)
    for i, t in enumerate(tasks):
        S = t.mdp.num_states
        if (S, t.mdp.horizon) != (first.mdp.num_states, first.mdp.horizon):
            raise ValueError(f"task {i} has {S} states and T = {t.mdp.horizon}; task 0 has "
                             f"{first.mdp.num_states} and T = {first.mdp.horizon}: a family "
                             "shares its state space and horizon.")
        if any(not np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(t.inputs)
               if np.issubdtype(np.asarray(x).dtype, np.floating)):
            raise ValueError(f"task {i}'s inputs hold a non-finite value (NaN or inf); the "
                             "reward net would give NaN rewards.")
        if _shapes(t.inputs) != _shapes(first.inputs):
            raise ValueError(f"task {i}'s inputs are {_shapes(t.inputs)}; they must be "
                             f"shaped like task 0's {_shapes(first.inputs)} (e.g. [S = {S}, "
                             "...] rows, one image, or pytrees padded to one shape).")
        if t.expert_counts is not None and np.shape(t.expert_counts) != (S,):
            raise ValueError(f"task {i}'s expert_counts are {np.shape(t.expert_counts)}; "
                             f"they must be [S = {S}].")
        # Shape and dtype, states in range, moves possible; then enough of them.
        demos = check_demos(t.mdp, t.demos, f"task {i}'s demos")
        if demos.shape[0] < need_demos:
            raise ValueError(f"task {i}'s demos are {demos.shape}; they must be [K, "
                             f"T+1 = {t.mdp.horizon + 1}] with K >= {need_demos}.")
    K = min(np.shape(t.demos)[0] for t in tasks)
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x),
                                  *[t.replace(demos=jnp.asarray(t.demos[:K])) for t in tasks])


def meta_loss(params, reward_fn, task: Task, config: PriorConfig) -> jax.Array:
    """One task's MandRIL loss: adapt on its first `train_demos` demos in its own MDP,
    then the MaxEnt loss of the test environment's demos in *that* environment's MDP
    (or of the task's other demos, without one). A scalar."""
    k = config.train_demos
    where = task if task.test is None else task.test
    if where.expert_counts is not None:
        target = maml.IRLTarget(where.inputs, where.mdp.init, where.expert_counts)
    else:
        demos = task.demos[k:] if task.test is None else task.test.demos
        target = maml.demo_target(where.mdp, where.inputs, demos)
    meta_task = maml.MetaTask(train=maml.demo_target(task.mdp, task.inputs, task.demos[:k]),
                              test=target)
    # The test demos are scored in their own MDP: a new layout has other dynamics, where
    # the first layout's would make the demos infeasible (and the loss unbounded below).
    return maml.meta_loss(params, task.mdp, reward_fn, meta_task,
                          inner_steps=config.inner_steps, inner_lr=config.inner_lr,
                          test_mdp=where.mdp)


def fit_prior(tasks: Sequence[Task], reward_net: nn.Module, config: PriorConfig,
              key: jax.Array, *, progress: bool = True, val_tasks: Sequence[Task] = (),
              val_every: int = 50, callback=None) -> Prior:
    """Meta-trains `reward_net`'s initialisation over the task family (MandRIL).

    Each meta-step draws `batch_size` tasks; each adapts on its first `train_demos`
    demos and is scored on its test environment's demos where tasks have one, else on
    its own other demos (then every task needs train_demos + 1; tasks with more demos
    than the fewest any task has use only that many, so that they stack), or on the
    scored environment's `expert_counts` where tasks give them.

    Args:
      val_tasks: held-out tasks of the same family (at least 2). Every `val_every`
        steps and after the last, their mean meta-loss (the same adaptation and
        score, no update) is recorded in `Prior.val_losses`, and the prior returned is
        the parameters of the lowest (`Prior.best_step`): the checkpoint rule of
        `jmandril train`.
      callback: called after every step as callback(step, loss, val_loss), step the
        steps taken, val_loss None where no validation ran; returning True stops the
        fitting there (the prior is then picked among the validations so far, or is
        the last parameters without val_tasks).
    """
    if isinstance(val_every, bool) or not isinstance(val_every, int) or val_every < 1:
        raise ValueError(f"val_every must be an int >= 1, got {val_every!r}.")
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable, got a {type(callback).__name__}.")
    tasks = list(tasks)
    if len(tasks) < 2 or not isinstance(tasks[0], Task):
        _stack(tasks, 1)  # says what is wrong: too few tasks, or not Tasks
    scored = tasks[0] if tasks[0].test is None else tasks[0].test
    need = config.train_demos + (tasks[0].test is None and scored.expert_counts is None)
    family = _stack(tasks, need)
    N = family.demos.shape[0]
    val_family = None
    if len(val_tasks):
        try:
            _stack([tasks[0], *val_tasks], need)  # shaped like the training tasks
            val_family = _stack(val_tasks, need)
        except (TypeError, ValueError) as err:
            raise type(err)(f"val_tasks: {err}") from None
    key_init, key_steps = jax.random.split(key)
    params = reward_net.init(key_init, tasks[0].inputs)
    reward_fn = _reward_fn(reward_net)
    r = reward_fn(params, tasks[0].inputs)
    if r.shape != (tasks[0].mdp.num_states,):
        raise ValueError(f"reward_net maps inputs {np.shape(tasks[0].inputs)} to {r.shape}; "
                         f"it must give one reward per state, [{tasks[0].mdp.num_states}].")
    tx = optax.adam(config.outer_lr)
    if config.clip_norm is not None:  # second-order steps can spike; clipping tames them
        tx = optax.chain(optax.clip_by_global_norm(config.clip_norm), tx)
    opt_state = tx.init(params)

    def task_loss(params, t: Task):
        return meta_loss(params, reward_fn, t, config)

    @jax.jit
    def val_loss(params):
        return jnp.mean(parallel.map_tasks(lambda t: task_loss(params, t), val_family,
                                           config.task_map))

    @jax.jit
    def step(params, opt_state, key):
        idx = jax.random.choice(key, N, (min(config.batch_size, N),), replace=False)
        batch = jax.tree_util.tree_map(lambda x: x[idx], family)
        loss, grads = jax.value_and_grad(lambda p: jnp.mean(parallel.map_tasks(
            lambda t: task_loss(p, t), batch, config.task_map)))(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    losses, validations, best = [], [], (float("inf"), None, None)  # (loss, step, params)
    bar = tqdm(range(config.meta_steps), desc="fitting the prior", disable=not progress)
    for i in bar:
        params, opt_state, loss = step(params, opt_state, jax.random.fold_in(key_steps, i))
        losses.append(float(loss))
        if not np.isfinite(losses[-1]):
            raise FloatingPointError(f"the meta-loss is {losses[-1]} at step {i}; lower "
                                     "inner_lr or outer_lr.")
        done, val = i + 1, None
        if val_family is not None and (done % val_every == 0 or done == config.meta_steps):
            val = float(val_loss(params))
            validations.append((done, val))
            if val < best[0]:  # a non-finite validation is never the best
                best = (val, done, params)
            bar.set_postfix(val=f"{val:.4g}")
        if callback is not None and callback(done, losses[-1], val) is True:
            break
    if val_family is not None and best[2] is None and validations:
        raise FloatingPointError("every validation meta-loss is non-finite; lower inner_lr "
                                 "or outer_lr.")
    if best[2] is not None:
        params = best[2]
    return Prior(reward_net=reward_net, params=params, config=config,
                 losses=np.asarray(losses), val_losses=np.asarray(validations,
                                                                  np.float64).reshape(-1, 2),
                 best_step=best[1])


def check_demos(mdp: TabularMDP, demos, name: str = "demos") -> np.ndarray:
    """Demonstrations as [K, T+1] int32 states, checked: an array of integer states, or
    the (states, actions) pair that `envs.gym.demo_states` returns; each state in
    [0, S) and each move one the MDP can make (some allowed action reaches it with
    positive probability). Raises ValueError naming `name` and what it takes."""
    if isinstance(demos, tuple) and len(demos) == 2:
        demos = demos[0]  # (states, actions): the states are what the loss reads
    T1, S = mdp.horizon + 1, mdp.num_states
    try:
        arr = np.asarray(demos)
    except ValueError:  # ragged nested lists
        raise ValueError(f"{name} must be [K, T+1 = {T1}] states; got rows of different "
                         "lengths.") from None
    if arr.ndim != 2 or arr.shape[1] != T1:
        raise ValueError(f"{name} must be [K, T+1 = {T1}] states (or the (states, actions) "
                         f"pair of envs.gym.demo_states), got shape {arr.shape}.")
    if arr.shape[0] < 1:
        raise ValueError(f"{name} holds no demonstration (K = 0).")
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must hold integer states, got dtype {arr.dtype}.")
    bad = (arr < 0) | (arr >= S)
    if bad.any():
        k, t = map(int, np.argwhere(bad)[0])
        raise ValueError(f"{name}[{k}, {t}] = {int(arr[k, t])} is not a state of this MDP "
                         f"(0 .. {S - 1}).")
    s, s_next = arr[:, :-1], arr[:, 1:]
    if mdp.is_deterministic:
        reach = np.asarray(mdp.next_state)[s] == s_next[..., None]  # [K, T, A]
    else:
        reach = np.asarray(mdp.transition)[s, :, s_next] > 0
    if mdp.action_mask is not None:
        reach &= np.asarray(mdp.action_mask)[s]
    impossible = ~reach.any(-1)
    if impossible.any():
        k, t = map(int, np.argwhere(impossible)[0])
        raise ValueError(f"{name}[{k}] moves from state {int(s[k, t])} to {int(s_next[k, t])} "
                         f"at step {t}, which no allowed action of this MDP can do.")
    return arr.astype(np.int32)


def _check_rule(steps, lr) -> None:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be an int >= 0, got {steps!r}.")
    if isinstance(lr, bool) or not isinstance(lr, (int, float, np.floating)) or not (
            0 < lr < float("inf")):
        raise ValueError(f"lr must be a finite number > 0, got {lr!r}.")


def _fit(params, net: nn.Module, task: Task, demos, steps: int, make_tx, lr: float,
         trace: bool = False, on=None):
    _, reward_fn, grad = _fns(net)
    S = task.mdp.num_states
    r = jax.eval_shape(reward_fn, params, task.inputs)
    if r.shape != (S,):
        raise ValueError(f"the task's inputs are {np.shape(task.inputs)}; the reward net "
                         f"gives {r.shape} from them, not one reward per state [S = {S}].")
    if on is not None:
        if isinstance(task.inputs, (jax.Array, np.ndarray)):
            if np.shape(on)[1:] != np.shape(task.inputs)[1:]:
                raise ValueError(f"`on` inputs are {np.shape(on)}; they must be [S', "
                                 f"{', '.join(map(str, np.shape(task.inputs)[1:]))}] like "
                                 "the task's.")
        elif jax.tree_util.tree_structure(on) != jax.tree_util.tree_structure(task.inputs):
            raise ValueError(f"`on` inputs are a {type(on).__name__}; they must be the same "
                             f"kind of pytree as the task's {type(task.inputs).__name__}.")
    scored = task.inputs if on is None else on
    demos = check_demos(task.mdp, task.demos if demos is None else demos)
    target = maml.demo_target(task.mdp, task.inputs, jnp.asarray(demos))
    state = make_tx(lr).init(params)
    lr = jnp.float32(lr)
    rewards = [reward_fn(params, scored)] if trace else []
    for _ in range(steps):
        params, state = _update(make_tx, grad(params, task.mdp, target), state, params, lr)
        if trace:
            rewards.append(reward_fn(params, scored))
    return params, (jnp.stack(rewards) if trace else reward_fn(params, scored))


def adapt(prior: Prior, task: Task, demos=None, *, steps: int | None = None,
          lr: float | None = None, trace: bool = False, on=None):
    """Few-shot IRL from the prior: `steps` (default: the inner steps) of SGD at `lr`
    (default: the inner rate) on `demos` [K, T+1] (default: the task's). Returns the
    adapted parameters and the reward [S] (with `trace`: after every step, [steps+1, S]).

    `on` [S', ...] (inputs of another environment, e.g. a new layout of the same task)
    gives the reward there instead: what the adapted net says where it never saw a demo.
    """
    cfg = prior.config
    steps = cfg.inner_steps if steps is None else steps
    lr = cfg.inner_lr if lr is None else lr
    _check_rule(steps, lr)
    return _fit(prior.params, prior.reward_net, task, demos, int(steps), maml.inner_sgd,
                lr, trace, on)


def maxent_irl(reward_net: nn.Module, task: Task, demos=None, *, key: jax.Array,
               steps: int = 100, lr: float = 1e-2, trace: bool = False, on=None):
    """MaxEnt IRL from scratch (the net's own init), by Adam: the baseline a prior must
    beat. Returns the parameters and the reward [S] (with `trace`, [steps+1, S]; with
    `on`, of those inputs, as in `adapt`)."""
    _check_rule(steps, lr)
    params = reward_net.init(key, task.inputs)
    return _fit(params, reward_net, task, demos, int(steps), optax.adam, lr, trace, on)


# EVD of the hard- (False) and soft-optimal (True) policy, compiled once per process.
_EVD = {soft: jax.jit(functools.partial(irl.evd_of_reward, soft=soft))
        for soft in (False, True)}


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """EVDs of few-shot IRL on held-out tasks (lower is better; 0: the expert's return).

    Attributes:
      demos: the demo counts, D of them.
      evd: method -> [D, N] per-task EVD: "mandril" (the prior adapted), "scratch"
        (MaxEnt IRL from the net's own init) and "zero" (the zero reward: a uniformly
        random policy, the same at every demo count).
    """

    demos: tuple[int, ...]
    evd: dict[str, np.ndarray]

    def summary(self) -> dict[str, dict[int, tuple[float, float, float]]]:
        """method -> demo count -> (mean, low, high), the 95% interval over tasks."""
        out = {}
        for method, x in self.evd.items():
            out[method] = {}
            for n, row in zip(self.demos, x, strict=True):
                mean, half = mean_ci(row)
                out[method][n] = (mean, mean - half, mean + half)
        return out

    def __str__(self) -> str:
        rows = [f"{'demos':>6} " + " ".join(f"{m:>24}" for m in self.evd)]
        summary = self.summary()
        for n in self.demos:
            cells = (f"{a:8.3f} [{b:6.3f}, {c:6.3f}]" for a, b, c in
                     (summary[m][n] for m in self.evd))
            rows.append(f"{n:>6} " + " ".join(f"{c:>24}" for c in cells))
        return "\n".join(rows)


def evaluate(prior: Prior, tasks: Sequence[Task], true_rewards, *, key: jax.Array,
             demos: Sequence[int] = (1, 5), steps: int | None = None, lr: float | None = None,
             scratch_steps: int = 100, scratch_lr: float = 1e-2,
             soft: bool = False) -> Evaluation:
    """Few-shot IRL on held-out tasks, scored by EVD beside learning from scratch and the
    zero reward.

    For each demo count n, each task's first n demos adapt the prior (`adapt`, with
    `steps` and `lr`) and, separately, a fresh net (`maxent_irl`, `scratch_steps` of Adam
    at `scratch_lr`, its init keyed by `key` and the task); the learned reward is scored
    where the task is scored: on its `test` environment when it has one (the reward read
    there, in that environment's MDP), else on itself. EVD is the true reward's optimal
    return minus that of the learned reward's optimal policy (`soft`: its MaxEnt policy).

    Args:
      true_rewards: [N, S] the true reward of each task's scored environment.
    """
    tasks = list(tasks)
    r_true = np.asarray(true_rewards)
    demos = tuple(demos)
    if not tasks:
        raise ValueError("evaluate needs at least one task.")
    S = tasks[0].mdp.num_states
    if r_true.shape != (len(tasks), S):
        raise ValueError(f"true_rewards must be [N = {len(tasks)}, S = {S}], got shape "
                         f"{r_true.shape}.")
    if not np.isfinite(r_true).all():
        raise ValueError("true_rewards hold a non-finite value.")
    if not demos or any(isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1
                        for n in demos):
        raise ValueError(f"demos must be demo counts >= 1, got {demos}.")
    _check_rule(scratch_steps, scratch_lr)
    for i, t in enumerate(tasks):
        if not isinstance(t, Task):
            raise TypeError(f"task {i} is a {type(t).__name__}, not a prior.Task.")
        if np.shape(t.demos)[0] < max(demos):
            raise ValueError(f"task {i} has {np.shape(t.demos)[0]} demos; evaluating at "
                             f"{max(demos)} needs that many.")
    evd_of = _EVD[soft]
    zero = np.asarray([float(_EVD[True]((t.test or t).mdp, jnp.asarray(r_true[i]),
                                        jnp.zeros(S))) for i, t in enumerate(tasks)])
    out = {"mandril": [], "scratch": [], "zero": [zero] * len(demos)}
    for n in demos:
        rows = {"mandril": [], "scratch": []}
        for i, t in enumerate(tasks):
            scored = t.test or t
            on = None if t.test is None else t.test.inputs
            _, r = adapt(prior, t, t.demos[:n], steps=steps, lr=lr, on=on)
            _, r0 = maxent_irl(prior.reward_net, t, t.demos[:n],
                               key=jax.random.fold_in(key, i), steps=scratch_steps,
                               lr=scratch_lr, on=on)
            for name, reward in (("mandril", r), ("scratch", r0)):
                rows[name].append(float(evd_of(scored.mdp, jnp.asarray(r_true[i]), reward)))
        for name, row in rows.items():
            out[name].append(np.asarray(row))
    return Evaluation(demos=demos, evd={k: np.stack(v) for k, v in out.items()})


PRIOR_FORMAT, PRIOR_VERSION = "jmandril-prior", 1


def save_prior(prior: Prior, path) -> None:
    """Writes a fitted prior (its parameters, config and losses; not the net's code) to
    one file, atomically; `load_prior` reads it back beside the same net."""
    from flax import serialization

    blob = {"format": PRIOR_FORMAT, "version": PRIOR_VERSION,
            "config": dataclasses.asdict(prior.config),
            "losses": np.asarray(prior.losses, np.float64),
            "val_losses": np.asarray(prior.val_losses, np.float64).reshape(-1, 2),
            "best_step": -1 if prior.best_step is None else int(prior.best_step),
            "params": jax.tree_util.tree_map(np.asarray, prior.params)}
    with atomic_path(path) as tmp:
        tmp.write_bytes(serialization.msgpack_serialize(blob))


def load_prior(path, reward_net: nn.Module, inputs) -> Prior:
    """Reads a prior written by `save_prior` for `reward_net`, checking that its
    parameters have the shapes `reward_net` gives on `inputs` (one task's); raises
    DataError naming the file on a damaged, foreign or mismatched one."""
    from flax import serialization

    try:
        blob = serialization.msgpack_restore(open(path, "rb").read())
    except OSError as err:
        raise DataError(f"{path}: cannot read it ({err.strerror or err}).") from None
    except Exception:  # msgpack raises its own types on damaged bytes
        raise DataError(f"{path} is not a saved prior (unreadable); write it with "
                        "prior.save_prior.") from None
    if not isinstance(blob, dict) or blob.get("format") != PRIOR_FORMAT:
        raise DataError(f"{path} is not a saved prior; write it with prior.save_prior.")
    if blob.get("version") != PRIOR_VERSION:
        raise DataError(f"{path} is a version {blob.get('version')!r} prior; this jmandril "
                        f"reads version {PRIOR_VERSION}.")
    want = jax.eval_shape(reward_net.init, jax.random.key(0), inputs)
    got = blob.get("params")
    try:
        same = jax.tree_util.tree_structure(want) == jax.tree_util.tree_structure(got) and all(
            a.shape == np.shape(b) for a, b in zip(jax.tree_util.tree_leaves(want),
                                                   jax.tree_util.tree_leaves(got), strict=True))
    except (TypeError, ValueError):
        same = False
    if not same:
        raise DataError(f"{path} holds parameters of another net than {type(reward_net).__name__} "
                        "on these inputs (their tree or shapes differ).")
    try:
        config = PriorConfig(**blob["config"])
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: its config is not a PriorConfig ({err}).") from None
    params = jax.tree_util.tree_map(jnp.asarray, got)
    best = blob.get("best_step", -1)
    return Prior(reward_net=reward_net, params=params, config=config,
                 losses=np.asarray(blob.get("losses", []), np.float64),
                 val_losses=np.asarray(blob.get("val_losses", np.zeros((0, 2))),
                                       np.float64).reshape(-1, 2),
                 best_step=None if best is None or int(best) < 0 else int(best))


__all__ = ["Task", "PriorConfig", "Prior", "meta_loss", "fit_prior", "adapt", "maxent_irl",
           "check_demos", "save_prior", "load_prior", "Evaluation", "evaluate"]
