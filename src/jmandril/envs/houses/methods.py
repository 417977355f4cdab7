"""The Houses methods (the SUNCG experiment, appendix B and D) and what they share.

  mandril   Table 3 net on the panoramas; MAML: `inner_steps` of plain SGD on the
            environment's demos (D_tr), the outer loss on its expert's exact
            visitations (D_test, which cannot be overfitted); outer Adam.
  pretrain  the same net fitted to every training environment's expert visitations
            (one net for all tasks), fine-tuned per test environment like MandRIL.
  scratch   per-task MaxEnt IRL from the Glorot init, SGD with momentum.
  bc        behavioural cloning: a policy net (Table 3 trunk, 5 logits per state)
            fitted to the demos' actions from the Glorot init; its greedy policy.
  dagger    bc, then as many rounds as demos, each rolling out the greedy policy
            once from the randomised start and labelling its states with the
            expert's actions (as many expert labels as demonstrated steps).

Each is a `Method` value (`METHODS_BY_NAME`): its net, training objective and
per-environment adaptation. BC and DAgger live in `cloning.py`; the split on the device,
the expert and the divergence rule's bookkeeping in `split.py`. mandril and pretrain are
meta-/pre-trained by `jmandril train` (config env "houses"); every method adapts per
test environment in `adapt` (`evaluate`). The metric is the success rate
P(s_{T-1} in success) (`envs.houses.task.success_rate`) of the policy that is optimal
(hard value iteration) under the learned reward, or of the policy itself for bc and
dagger.

A split lives on the device as `HouseSplit`, one row per environment with its
house's patch code and dynamics; training strata are [B, K, ...] as in `methods`.
Validation uses the last `val_tasks` training environments, which training never sees
(on the cpu preset they lie in validation houses of their own: see dataset.py).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from jmandril import family, maml, nets, parallel, planning, prior
from jmandril.config import TRAINED, Config
from jmandril.envs.houses import dataset as dataset_lib
from jmandril.envs.houses import patches
from jmandril.envs.houses import task as task_lib
from jmandril.envs.houses.cloning import clone, policy_net
from jmandril.envs.houses.split import (
    HouseSplit,
    dummy_code,
    env_mdp,
    env_row,
    expert,
    finite_or_old,
    finite_scores,
    load_fields,
    to_device,
    unless_diverged,
    wanted_steps,
)

ENV = "houses"  # its configs' `env`, and their section's name
TRAIN_METHODS = TRAINED[ENV]
METHODS = ("mandril", "pretrain", "scratch", "bc", "dagger")
VAL_KEY = "val_failure_rate"  # 1 - success after `inner_steps` on the demos; lower is better


def _train_rows(data_dir: str, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Training and validation rows of the train split (validation: the last val_tasks).

    Where the data set ends its train split in validation houses (`val_envs` > 0),
    training never uses those environments and validation takes the last val_tasks
    of them.
    """
    manifest = dataset_lib.read_manifest(data_dir)
    n, held = manifest["splits"]["train"]["num_envs"], manifest["val_envs"]
    if cfg.val_tasks >= n:
        raise ValueError(f"val_tasks {cfg.val_tasks} leaves no training environments of {n}.")
    if held and cfg.val_tasks > held:
        raise ValueError(f"val_tasks {cfg.val_tasks} exceeds the {held} validation environments "
                         f"(in {manifest['num_val_houses']} houses of their own) at the end of "
                         f"{data_dir}'s train split; set val_tasks to at most {held}.")
    return np.arange(n - max(held, cfg.val_tasks)), np.arange(n - cfg.val_tasks, n)


def load_val(data_dir: str, cfg: Config) -> HouseSplit:
    return to_device(load_fields(data_dir, "train", _train_rows(data_dir, cfg)[1]))


def load_train_strata(data_dir: str, cfg: Config, mesh) -> HouseSplit:
    """This process's strata of the training environments as global [B, K, ...] arrays."""
    train_rows = _train_rows(data_dir, cfg)[0]
    if cfg.batch_size > train_rows.size:
        raise ValueError(f"batch_size {cfg.batch_size} exceeds the {train_rows.size} training "
                         "environments.")
    strata = parallel.strata_rows(train_rows.size, cfg.batch_size)
    start, stop = parallel.local_slot_range(mesh, cfg.batch_size)
    local = strata[start:stop]
    wanted = np.unique(local)
    fields = load_fields(data_dir, "train", train_rows[wanted])
    where = np.searchsorted(wanted, local)
    return HouseSplit(**parallel.shard_slots(
        jax.tree_util.tree_map(lambda v: v[where], fields), mesh, cfg.batch_size))


def reward_net() -> nets.PanoramaNet:
    return nets.PanoramaNet(task_lib.NUM_HELD)


def reward_fn(params, code: patches.PatchCode) -> jax.Array:
    """[S] rewards of one house."""
    return reward_net().apply(params, code)


def init_params(method: str | Method, cfg: Config, key: jax.Array):
    """Glorot-initialised parameters of the method's net (a policy for bc / dagger)."""
    net = policy_net() if get_method(method).policy else reward_net()
    return net.init(key, dummy_code())


def demo_target(row: HouseSplit, num_demos: int) -> maml.IRLTarget:
    return maml.demo_target(env_mdp(row), row.code, row.demo_states[:num_demos])


def expert_target(row: HouseSplit) -> maml.IRLTarget:
    return maml.IRLTarget(row.code, row.init, row.expert_counts)


def prior_tasks(split: HouseSplit) -> list[prior.Task]:
    """A split's environments as a `jmandril.prior` task family: each environment's MDP,
    its house's patch code (what `reward_net()` reads), its demos, and its expert's
    exact visitations as `expert_counts`, so that `prior.fit_prior(tasks, reward_net(),
    PriorConfig(train_demos=5, ...), key)` meta-trains Houses' MandRIL (D_tr the demos,
    D_test the expert's visitations)."""
    split.check()
    return [prior.Task(env_mdp(row), row.code, row.demo_states,
                       expert_counts=row.expert_counts)
            for row in (env_row(split, i) for i in range(split.num_envs))]


def _mandril_objective(params, cfg: Config, mdp, row: HouseSplit) -> jax.Array:
    task = maml.MetaTask(train=demo_target(row, cfg.train_demos), test=expert_target(row))
    return maml.meta_loss(params, mdp, reward_fn, task, inner_steps=cfg.inner_steps,
                          inner_lr=cfg.inner_lr, first_order=cfg.first_order)


def _pretrain_objective(params, cfg: Config, mdp, row: HouseSplit) -> jax.Array:
    del cfg
    return maml.irl_loss(params, mdp, reward_fn, expert_target(row))


def slot_loss(method: str | Method, cfg: Config) -> parallel.SlotLoss:
    """One meta-batch slot's loss: draw an environment from the stratum, then the
    method's objective (see the module docstring)."""
    m = get_method(method)
    if m.objective is None:
        raise ValueError(f"{m.name!r} is not trained; train one of {TRAIN_METHODS}.")

    def fn(params, key, stratum: HouseSplit, slot):
        stratum.check()
        key = jax.random.fold_in(key, slot)
        i = jax.random.randint(key, (), 0, stratum.num_envs)
        row = jax.tree_util.tree_map(lambda x: x[i], stratum)
        return m.objective(params, cfg, env_mdp(row), row)

    return fn


# ---- Scoring and per-environment adaptation -------------------------------------------


@jax.jit
def reward_success(row: HouseSplit, reward: jax.Array) -> jax.Array:
    """Success rate of the hard-optimal policy of `reward` [S] in the environment
    (NaN for a non-finite reward)."""
    mdp = env_mdp(row)
    _, log_pi = planning.hard_value_iteration(mdp, reward)
    return unless_diverged(reward, task_lib.success_rate(mdp, row.success, log_pi))


@dataclasses.dataclass(frozen=True)
class Rule:
    """A per-environment optimiser: `steps` of SGD at `lr` with `momentum`."""

    steps: int
    lr: float
    momentum: float = 0.0

    def optimizer(self) -> optax.GradientTransformation:
        return _sgd(self.lr, self.momentum)


@functools.cache
def _sgd(lr: float, momentum: float) -> optax.GradientTransformation:
    # One object per setting: the jitted steps take it as a static argument.
    return optax.sgd(lr, momentum=momentum or None)


@functools.partial(jax.jit, static_argnames=("num_demos", "momentum"))
def _irl_step(params, opt_state, row, lr, *, num_demos, momentum):
    # The rate is an argument: every rate of a grid shares one compiled step.
    tx = optax.sgd(lr, momentum=momentum or None)
    mdp = env_mdp(row)
    grads = jax.grad(maml.irl_loss)(params, mdp, reward_fn, demo_target(row, num_demos))
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


@jax.jit
def _reward_success_of(params, row):
    return reward_success(row, reward_fn(params, row.code))


def adapt_irl(params, row: HouseSplit, rule: Rule, num_demos: int,
              score_steps=None, resume: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
    """MaxEnt IRL on one environment's demos from `params`; [steps + 1] success rates
    of the hard-optimal policy after 0..steps updates, or after each of `score_steps`
    only (the others are not computed), and [same] whether the adaptation has diverged
    by then (a non-finite step is not taken; `_finite_scores`).

    resume: a dict kept for this environment, start and rule across calls with more
    steps (`Scoring.adapt`): a call continues from the state the last one left there,
    through the same compiled steps (bitwise the same scores), and leaves its own."""
    wanted = wanted_steps(score_steps, rule.steps)
    key = (float(rule.lr), rule.momentum, num_demos)
    kept = (resume or {}).get("state")
    if kept is not None and (kept["rule"] != key or kept["t"] > rule.steps
                             or not {k for k in wanted if k <= kept["t"]} <= set(kept["scored"])):
        kept = None  # made for another call: start again
    if kept is not None:
        t0, params, state = kept["t"] + 1, kept["params"], kept["opt_state"]
        scored, taken = dict(kept["scored"]), dict(kept["taken"])
    else:
        t0, state, taken = 1, rule.optimizer().init(params), {}
        scored = {0: _reward_success_of(params, row)} if 0 in wanted else {}
    for k in range(t0, rule.steps + 1):
        new = _irl_step(params, state, row, jnp.float32(rule.lr), num_demos=num_demos,
                        momentum=rule.momentum)
        (params, state), taken[k] = finite_or_old(new, (params, state))
        if k in wanted:
            scored[k] = _reward_success_of(params, row)
    if resume is not None:
        resume["state"] = {"rule": key, "t": rule.steps, "params": params,
                           "opt_state": state, "scored": scored, "taken": taken}
    return finite_scores(scored, taken, wanted)


def validate(method: str, cfg: Config, params, val: HouseSplit) -> float:
    """1 - mean success after the meta-trained adaptation (`inner_steps` SGD at inner_lr
    on `train_demos` demos) over the validation environments; lower is better."""
    rule = Rule(cfg.inner_steps, cfg.inner_lr)
    rates = [adapt_irl(params, env_row(val, i), rule, cfg.train_demos)[0][-1]
             for i in range(val.num_envs)]
    return float(1.0 - np.mean(rates))


# ---- The scoring protocol (`family.Scoring`) --------------------------------------

TEST_SPLITS = ("test", "unseen")
IRL_METHODS = ("mandril", "pretrain", "scratch")  # the methods with a curve over steps


def load_eval(data_dir: str, split: str, cfg: Config, limit: int = 0) -> HouseSplit:
    """A split on the device: "val" (the training environments validation keeps), or a
    test split's first `limit` environments (0: all)."""
    if split == "val":
        return load_val(data_dir, cfg)
    if limit < 0:
        raise ValueError(f"eval_envs must be >= 0 (0: every environment), got {limit}.")
    n = dataset_lib.read_manifest(data_dir)["splits"][split]["num_envs"]
    rows = np.arange(min(n, limit) if limit else n)
    return to_device(load_fields(data_dir, split, rows))


def adapt(method: str | Method, cfg: Config, params, data: HouseSplit, *, num_demos: int,
          lr: float, score_steps=None, seed: int = 0, split_index: int = 0,
          test_only: bool = False, resume: dict | None = None):
    """Each environment's success after adapting on its demos, {"success": [N, K],
    "diverged": [N, K]} (the divergence rule: `_finite_scores`).

    mandril / pretrain adapt `params` by `adapt_steps` of SGD at `lr`; scratch adapts a
    Glorot init by `scratch_steps` of SGD with momentum; bc / dagger fit a policy by
    Adam at `lr` (`clone`). Column k: after k steps. Environment i's key is
    fold_in(fold_in(fold_in(key(seed), 2), split), i), with split = split_index
    (validation: after the test splits).
    """
    del test_only  # one metric, of the environment the demos come from
    m = get_method(method)
    data.check()
    split = len(TEST_SPLITS) if split_index < 0 else split_index
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), 2), split)
    curves = []
    # Cloning and IRL run one environment at a time (minutes per step size on a CPU):
    # a bar per call, on a terminal only (disable=None), gone when it is done.
    rate = "" if lr is None else f" lr={lr:g}"
    envs = tqdm(range(data.num_envs), desc=f"  {m.name}{rate} {num_demos} demo(s)",
                unit="env", leave=False, disable=None, dynamic_ncols=True)
    for i in envs:
        row, k = env_row(data, i), jax.random.fold_in(key, i)
        # IRL continues a doubled step cap from the state `resume` keeps per environment;
        # cloning starts again (DAgger's schedule is rescaled, not extended).
        state = None if resume is None else resume.setdefault((m.name, seed, split, i), {})
        curves.append(m.adapt_env(m, cfg, params, row, k, num_demos=num_demos, lr=lr,
                                  score_steps=score_steps, resume=state))
    return {"success": np.stack([c[0] for c in curves]),
            "diverged": np.stack([c[1] for c in curves])}


def _irl_from_prior(m, cfg, params, row, key, *, num_demos, lr, score_steps, resume):
    del m, key
    return adapt_irl(params, row, Rule(cfg.adapt_steps, lr), num_demos, score_steps,
                     resume=resume)


def _irl_from_scratch(m, cfg, params, row, key, *, num_demos, lr, score_steps, resume):
    del params
    return adapt_irl(init_params(m, cfg, key), row,
                     Rule(cfg.scratch_steps, lr, cfg.houses.momentum), num_demos,
                     score_steps, resume=resume)


def _cloned(dagger: bool):
    def fit(m, cfg, params, row, key, *, num_demos, lr, score_steps, resume):
        del m, params, resume
        hs = cfg.houses
        return clone(jax.random.fold_in(key, 1), row, num_demos=num_demos,
                     steps=hs.bc_steps, lr=lr, dagger_rounds=num_demos if dagger else 0,
                     dagger_steps=hs.dagger_steps, score_steps=score_steps)
    return fit


def _clone_rates(cfg: Config) -> list[float]:
    return list(cfg.houses.bc_lrs or (cfg.houses.bc_lr,))


def _bc_step_cap(cfg: Config) -> int:
    return cfg.houses.bc_steps


def _dagger_step_cap(cfg: Config) -> int:
    """DAgger's last step count: BC's steps, then a round of dagger_steps per demo,
    `train_demos` of them."""
    return cfg.houses.bc_steps + cfg.train_demos * cfg.houses.dagger_steps


def _scaled_clone(step_cap: Callable[[Config], int]):
    def with_cap(cfg: Config, cap: int) -> Config:
        """cfg with `cap` steps (DAgger: its BC and per-round steps scaled alike, so the
        schedule keeps its shape)."""
        hs = cfg.houses
        scale = cap / step_cap(cfg)
        return cfg.replace(houses=dataclasses.replace(
            hs, bc_steps=round(hs.bc_steps * scale),
            dagger_steps=round(hs.dagger_steps * scale)))
    return with_cap


class Method(NamedTuple):
    """A Houses method as a value: its net, its training objective, and how meta-test
    adapts it in one environment. `METHODS_BY_NAME` holds them by `name`.

    Attributes:
      name: its name in configs, runs and results.
      policy: whether its net is a policy (cloned from the demos), else a reward.
      objective: (params, cfg, mdp, row) -> one environment's training loss; None for a
        method that is not trained.
      rates: cfg -> the step sizes validation tries.
      step_cap: cfg -> the last step count its validation curve reaches.
      with_step_cap: (cfg, cap) -> cfg with that cap.
      adapt_env: (method, cfg, params, row, key, *, num_demos, lr, score_steps, resume)
        -> (success [K], diverged [K]) in one environment.
    """

    name: str
    policy: bool
    objective: Callable | None
    rates: Callable[[Config], list[float]]
    step_cap: Callable[[Config], int]
    with_step_cap: Callable[[Config, int], Config]
    adapt_env: Callable


def _sgd_rates(cfg: Config) -> list[float]:
    return list(cfg.adapt_lrs or (cfg.inner_lr,))


def _adapt_steps(cfg: Config) -> int:
    return cfg.adapt_steps


def _with_adapt_steps(cfg: Config, cap: int) -> Config:
    return cfg.replace(adapt_steps=cap)


MANDRIL = Method("mandril", False, _mandril_objective, _sgd_rates, _adapt_steps,
                 _with_adapt_steps, _irl_from_prior)
PRETRAIN = MANDRIL._replace(name="pretrain", objective=_pretrain_objective)
SCRATCH = Method("scratch", False, None, lambda cfg: list(cfg.scratch_lrs or (cfg.scratch_lr,)),
                 lambda cfg: cfg.scratch_steps,
                 lambda cfg, cap: cfg.replace(scratch_steps=cap), _irl_from_scratch)
BC = Method("bc", True, None, _clone_rates, _bc_step_cap, _scaled_clone(_bc_step_cap),
            _cloned(dagger=False))
DAGGER = BC._replace(name="dagger", step_cap=_dagger_step_cap,
                     with_step_cap=_scaled_clone(_dagger_step_cap), adapt_env=_cloned(True))
METHODS_BY_NAME = {m.name: m for m in (MANDRIL, PRETRAIN, SCRATCH, BC, DAGGER)}
assert tuple(METHODS_BY_NAME) == METHODS
assert set(TRAIN_METHODS) == {n for n, m in METHODS_BY_NAME.items() if m.objective}


def get_method(method: str | Method) -> Method:
    """The method of a name (a `Method` is returned as it is)."""
    return family.method_of(METHODS_BY_NAME, method, "houses")


def references(data_dir: str, split: str, data: HouseSplit) -> dict[str, np.ndarray]:
    """The expert's and the zero reward's success in each environment, [N] each."""
    del data_dir, split
    out = {"expert": [], "zero_reward": []}
    for i in range(data.num_envs):
        row = env_row(data, i)
        log_pi, _ = expert(row.next_state, row.init, row.success)
        out["expert"].append(float(task_lib.success_rate(env_mdp(row), row.success, log_pi)))
        out["zero_reward"].append(float(reward_success(row, jnp.zeros_like(row.success))))
    return {k: np.asarray(v) for k, v in out.items()}


def groups(data: HouseSplit) -> dict[str, np.ndarray]:
    """Table 5's task groups: PICK and NAV environments."""
    pick = np.asarray(data.kind) == task_lib.PICK_TO_ROOM
    return {"PICK": pick, "NAV": ~pick}


SCORING = family.Scoring(
    val_split="val", test_splits=TEST_SPLITS, metrics=("success",), picks={"hard": "success"},
    metric_kind={"success": "hard"}, higher_is_better=True,
    baselines=("scratch", "bc", "dagger"), load=load_eval,
    max_demos=lambda data: int(data.demo_states.shape[1]),
    rates=lambda method, cfg: get_method(method).rates(cfg), adapt=adapt,
    references=references, groups=groups, full_curves=IRL_METHODS, extend_edges=2,
    step_cap=lambda method, cfg: get_method(method).step_cap(cfg),
    with_step_cap=lambda method, cfg, cap: get_method(method).with_step_cap(cfg, cap))

def check_data(data_dir: str, splits: tuple[str, ...]) -> None:
    dataset_lib.load_houses(data_dir)
    for split in dict.fromkeys("train" if s == "val" else s for s in splits):
        dataset_lib.load_split(data_dir, split)  # validation is the train split's tail


FAMILY = family.Family(
    name=ENV, methods=TRAIN_METHODS, val_key=VAL_KEY, default_data="data/houses-cpu",
    read_manifest=dataset_lib.read_manifest, load_train_strata=load_train_strata,
    load_val=load_val, init_params=init_params, slot_loss=slot_loss, validate=validate,
    scoring=SCORING, check_data=check_data)
