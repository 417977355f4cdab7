"""A Houses split on the device (`HouseSplit`, one row per environment) and what every
per-environment adaptation shares: the environment's MDP, its expert, the divergence
rule's bookkeeping (`finite_or_old`, `finite_scores`)."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm.auto import tqdm

from jmandril import family, planning
from jmandril import mdp as mdp_lib
from jmandril.envs.houses import dataset as dataset_lib
from jmandril.envs.houses import patches
from jmandril.envs.houses import task as task_lib


@struct.dataclass
class HouseSplit:
    """Environments on the device, N of them (S states, K demos).

    Attributes:
      code: `patches.PatchCode` of each environment's house, leaves [N, ...].
      next_state: [N, S, 5] int32 dynamics.
      init: [N, S] start distribution.
      success: [N, S] float32, 1 where the true reward is 1.
      expert_counts: [N, S] the expert's discounted visitation counts over t = 0..T-1
        (`planning.visitation_counts`, like the demos' `irl.demo_visitation_counts`).
      demo_states: [N, K, T+1] int32; demo_actions: [N, K, T] int32.
      kind: [N] int32 task kind (task.NAV_ROOM / NAV_OBJECT / PICK_TO_ROOM).
    """

    code: patches.PatchCode
    next_state: jax.Array
    init: jax.Array
    success: jax.Array
    expert_counts: jax.Array
    demo_states: jax.Array
    demo_actions: jax.Array
    kind: jax.Array

    @property
    def num_envs(self) -> int:
        return self.init.shape[0]

    def check(self, prefix: tuple[int, ...] | None = None) -> None:
        """Asserts the fields' shapes agree, [*P, ...] with P = `prefix` (default: the
        start distribution's leading axes); raises AssertionError naming the field."""
        p = self.init.shape[:-1] if prefix is None else tuple(prefix)
        S = self.init.shape[-1]
        chex.assert_shape([self.init, self.success, self.expert_counts], (*p, S))
        chex.assert_shape(self.next_state, (*p, S, 5))
        chex.assert_shape(self.demo_states, (*p, None, task_lib.HORIZON + 1))
        chex.assert_shape(self.demo_actions, (*p, None, task_lib.HORIZON))
        chex.assert_shape(self.kind, p)


def env_mdp(row: HouseSplit) -> mdp_lib.TabularMDP:
    """One environment's MDP (a row of a HouseSplit, leaves without the N axis)."""
    return mdp_lib.TabularMDP(init=row.init, next_state=row.next_state,
                              horizon=task_lib.HORIZON, discount=task_lib.DISCOUNT)


@jax.jit
def expert(next_state, init, success):
    """The expert's log-policy [T, S, A] and discounted counts [S] (as `task.expert`)."""
    mdp = mdp_lib.TabularMDP(init=init, next_state=next_state, horizon=task_lib.HORIZON,
                             discount=task_lib.DISCOUNT)
    _, log_pi = planning.soft_value_iteration(mdp, task_lib.EXPERT_SCALE * success)
    return log_pi, planning.visitation_counts(mdp, log_pi)


def load_fields(data_dir: str, split: str, rows: np.ndarray | None = None,
                progress: bool = False) -> dict:
    """Loads a split's environments (`rows` of them, all if None) as numpy fields of
    `HouseSplit`: patch codes per house, dynamics, and the expert's counts."""
    houses = dataset_lib.load_houses(data_dir)
    data = dataset_lib.load_split(data_dir, split)
    rows = np.arange(data.num_envs) if rows is None else np.asarray(rows)
    used = np.unique(data.house[rows])
    built = {int(h): dataset_lib.house_at(houses, int(h)) for h in used}
    max_free = max(int(h.free.sum()) for h in built.values())
    codes, tables = {}, {}
    for h in tqdm(used, desc=f"encoding {split} houses", disable=not progress):
        house = built[int(h)]
        codes[int(h)] = patches.encode_house(houses["panorama"][h], house.free,
                                             task_lib.NUM_HELD, max_free)
        tables[int(h)] = task_lib.next_state_table(house)
    which = [int(h) for h in data.house[rows]]
    next_state = np.stack([tables[h] for h in which])
    success = data.success[rows].astype(np.float32)
    init = data.init[rows]
    counts = np.stack([np.asarray(expert(n, i, s)[1])
                       for n, i, s in zip(next_state, init, success, strict=True)])
    return dict(code=patches.stack([codes[h] for h in which]), next_state=next_state,
                init=init, success=success, expert_counts=counts.astype(np.float32),
                demo_states=data.demo_states[rows].astype(np.int32),
                demo_actions=data.demo_actions[rows].astype(np.int32),
                kind=data.kind[rows].astype(np.int32))


def to_device(fields: dict) -> HouseSplit:
    return HouseSplit(**jax.tree_util.tree_map(jnp.asarray, fields))


def dummy_code() -> patches.PatchCode:
    return patches.PatchCode(
        pixel=jnp.zeros((4, patches.ROWS, patches.COLS), jnp.int32),
        sub=jnp.zeros((1, 9), jnp.int32), classes5=jnp.full((1, 25), patches.PAD),
        state_index=jnp.zeros((task_lib.NUM_HELD * 4,), jnp.int32))


def env_row(split: HouseSplit, i: int) -> HouseSplit:
    return jax.tree_util.tree_map(lambda x: x[i], split)


def unless_diverged(x: jax.Array, success: jax.Array) -> jax.Array:
    # A non-finite reward or logit (a diverged adaptation) has no optimal policy;
    # argmax over NaN would silently take action 0 and score it. It scores NaN, which
    # the adaptation replaces by its last finite score (`family.last_finite`).
    return jnp.where(jnp.isfinite(x).all(), success, jnp.nan)


@jax.jit
def finite_or_old(new, old):
    """(new, True) where every leaf of `new` (parameters, optimiser state) is finite,
    else (old, False): a non-finite step is not taken (docs/protocol.md rule 8). Its own
    program, so that the step's arithmetic compiles as it did without the check."""
    ok = jnp.all(jnp.array([jnp.isfinite(x).all() for x in jax.tree_util.tree_leaves(new)]))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old), ok


def wanted_steps(score_steps, total: int) -> list[int]:
    wanted = list(range(total + 1)) if score_steps is None else [int(k) for k in score_steps]
    if any(not 0 <= k <= total for k in wanted):
        raise ValueError(f"score_steps must lie in [0, {total}], got {wanted}.")
    return wanted


def finite_scores(scored: dict, taken: dict, wanted: list[int]):
    """Success [K] and diverged [K] at the wanted steps by the divergence rule
    (docs/protocol.md rule 8): a step that was not taken, or a score that is not
    finite, marks the environment diverged from there; a non-finite score is replaced
    by the last finite one (failure, 0, where there is none)."""
    success = np.asarray(jax.device_get([scored[k] for k in wanted]), np.float64)[None]
    skipped = np.cumsum([0] + [not bool(taken[k]) for k in range(1, max(wanted) + 1)]) > 0
    out = family.last_finite({"success": success,
                              "diverged": skipped[np.asarray(wanted)][None]}, ("success",))
    return np.nan_to_num(out["success"][0], nan=0.0), out["diverged"][0]
