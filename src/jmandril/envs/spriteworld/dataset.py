"""SpriteWorld data sets: generation, the versioned on-disk format, and loading.

A data set is a directory:

  manifest.json         format name, version, seed, config, per-split sha256
  meta_train.npz        1000 tasks (units anywhere)
  meta_val.npz          32 tasks (seen units, kept EVAL_MARGIN cells from the border)
  test_new_positions.npz  32 tasks (seen units, margin)
  test_new_sprites.npz    32 tasks (the 5 held-out units, margin)

Every task has two environments (axis E = 2): index 0 is the *training* environment
(whose demos adapt the reward), index 1 the *test* environment: the same units and the
same goal at new positions, on new terrain. Arrays of a split (N tasks, K demos):

  units               [N, 3] int16       goal, obstacle, obstacle (library indices)
  image               [N, E, 80, 80, 3] uint8
  cost                [N, E, 400] float32  true cost (reward = -cost)
  init                [N, E, 400] float32  start distribution
  tiles               [N, E, 20, 20] int8
  unit_cells          [N, E, 3, 400] bool
  expert_values       [N, E, T+1, 400] float32  soft values under the true reward; the
                      expert policy is exp(-cost(s) + V_{t+1}(s') - V_t(s))
  expert_visitations  [N, E, T+1, 400] float32  exact state visitations of the expert
  demo_states         [N, E, K, T+1] int16
  demo_actions        [N, E, K, T] int8

The .npz files are stored uncompressed with fixed zip timestamps, so the same seed
gives byte-identical files. The whole directory is written under a temporary name and
renamed into place, so an interrupted run leaves nothing half-written.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm.auto import tqdm

from jmandril import io as io_lib
from jmandril import planning
from jmandril.envs.spriteworld import sprites as sprites_lib
from jmandril.envs.spriteworld import task as task_lib
from jmandril.envs.spriteworld import terrain as terrain_lib
from jmandril.io import atomic_dir
from jmandril.io import read_npz_rows as _read_npz_rows
from jmandril.io import sha256 as _sha256
from jmandril.io import write_npz as _write_npz

FORMAT = "jmandril-spriteworld"
VERSION = 1
SPLITS = ("meta_train", "meta_val", "test_new_positions", "test_new_sprites")
DEFAULT_SIZES = {"meta_train": 1000, "meta_val": 32, "test_new_positions": 32,
                 "test_new_sprites": 32}
DEFAULT_DEMOS = 40  # per environment: 20 to adapt with, 20 more disjoint ones


@struct.dataclass
class Split:
    """One split of a data set; shapes in the module docstring."""

    units: np.ndarray
    image: np.ndarray
    cost: np.ndarray
    init: np.ndarray
    tiles: np.ndarray
    unit_cells: np.ndarray
    expert_values: np.ndarray
    expert_visitations: np.ndarray
    demo_states: np.ndarray
    demo_actions: np.ndarray

    @property
    def num_tasks(self) -> int:
        return self.units.shape[0]

    @property
    def num_demos(self) -> int:
        return self.demo_states.shape[2]


_T, _S, _A = task_lib.HORIZON, task_lib.GRID * task_lib.GRID, 8


_NUM_UNITS = len(sprites_lib.BUILDINGS + sprites_lib.EXTRA_BUILDINGS
                 + sprites_lib.CHARACTERS + sprites_lib.EXTRA_CHARACTERS)
_Member = io_lib.Member


def _expected_layout(n: int, k: int) -> dict[str, io_lib.Member]:
    """Each array's shape, dtype and value range (inclusive), for n tasks of k demos."""
    return {
        "units": _Member((n, 3), np.int16, 0, _NUM_UNITS - 1),
        "image": _Member((n, 2, 80, 80, 3), np.uint8),
        "cost": _Member((n, 2, _S), np.float32, task_lib.GOAL_COST, task_lib.OBSTACLE_COST),
        "init": _Member((n, 2, _S), np.float32, 0.0, 1.0),
        "tiles": _Member((n, 2, 20, 20), np.int8, 0, terrain_lib.NUM_TILES - 1),
        "unit_cells": _Member((n, 2, 3, _S), bool),
        "expert_values": _Member((n, 2, _T + 1, _S), np.float32),
        "expert_visitations": _Member((n, 2, _T + 1, _S), np.float32, 0.0, 1.0),
        "demo_states": _Member((n, 2, k, _T + 1), np.int16, 0, _S - 1),
        "demo_actions": _Member((n, 2, k, _T), np.int8, 0, _A - 1),
    }


DataError = io_lib.DataError


def _expert(init: jax.Array, cost: jax.Array, key: jax.Array, num_demos: int):
    mdp = task_lib.spriteworld_mdp().replace(init=init)
    values, log_policy = planning.soft_value_iteration(mdp, -cost)
    visits = planning.state_visitations(mdp, log_policy)
    states, actions = planning.sample_trajectories(key, mdp, log_policy, num_demos)
    return values, visits, states, actions


_expert_batch = jax.jit(jax.vmap(_expert, in_axes=(0, 0, 0, None)), static_argnums=3)


def generate_split(
    seed: int, split: str, num_tasks: int, num_demos: int, library: sprites_lib.SpriteLibrary,
    progress: bool = False,
) -> Split:
    """Generates one split; task i depends only on (seed, split, i)."""
    split_id = SPLITS.index(split)
    pool = library.held_out_ids if split == "test_new_sprites" else library.seen_ids
    margin = 0 if split == "meta_train" else task_lib.EVAL_MARGIN
    envs, units = [], []
    # One bar per split, kept: a step per task's environments, then the experts' plans
    # and demos, one batched call (most of the time on a CPU), named while it runs.
    bar = tqdm(total=num_tasks, desc=split, disable=not progress, dynamic_ncols=True,
               mininterval=1.0, unit="task")
    for i in range(num_tasks):
        rng = np.random.default_rng(np.random.SeedSequence([seed, split_id, i]))
        ids = rng.choice(pool, size=3, replace=False)
        units.append(ids)
        envs.append([task_lib.sample_environment(rng, library, ids, margin=margin)
                     for _ in range(2)])
        bar.update()
    bar.set_postfix_str("planning the experts, drawing their demos", refresh=True)
    flat = [e for pair in envs for e in pair]
    init = np.stack([e.init for e in flat])
    cost = np.stack([e.cost for e in flat])
    keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), split_id), len(flat))
    values, visits, states, actions = (
        np.asarray(x) for x in _expert_batch(jnp.asarray(init), jnp.asarray(cost), keys,
                                             num_demos)
    )
    bar.set_postfix_str("experts planned, demos drawn", refresh=False)
    bar.close()

    def pair(x):
        return x.reshape((num_tasks, 2) + x.shape[1:])

    return Split(
        units=np.array(units, np.int16).reshape(num_tasks, 3),
        image=pair(np.stack([e.image for e in flat])),
        cost=pair(cost),
        init=pair(init),
        tiles=pair(np.stack([e.tiles for e in flat])),
        unit_cells=pair(np.stack([e.unit_cells for e in flat])),
        expert_values=pair(values.astype(np.float32)),
        expert_visitations=pair(visits.astype(np.float32)),
        demo_states=pair(states.astype(np.int16)),
        demo_actions=pair(actions.astype(np.int8)),
    )


def _library_digest(library: sprites_lib.SpriteLibrary) -> str:
    digest = hashlib.sha256(library.rgba.tobytes())
    digest.update(library.footprint.tobytes())
    digest.update("\n".join(library.names).encode())
    return digest.hexdigest()[:16]


def generate(
    out: str | os.PathLike,
    *,
    seed: int = 0,
    sizes: dict[str, int] | None = None,
    num_demos: int = DEFAULT_DEMOS,
    progress: bool = True,
) -> dict:
    """Generates a SpriteWorld data set into `out` atomically; returns the manifest.

    Raises:
      FileExistsError: `out` exists (it is never overwritten).
    """
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; remove it or choose another --out.")
    sizes = {**DEFAULT_SIZES, **(sizes or {})}
    if any(n < 1 for n in sizes.values()) or num_demos < 1:
        raise ValueError(f"sizes and num_demos must be >= 1, got {sizes}, {num_demos}.")
    library = sprites_lib.build_library()
    with atomic_dir(out) as tmp:
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "seed": seed,
            "num_demos": num_demos,
            "horizon": task_lib.HORIZON,
            "grid": task_lib.GRID,
            "sprite_library": _library_digest(library),
            "splits": {},
        }
        for split in SPLITS:
            t_split = time.perf_counter()
            data = generate_split(seed, split, sizes[split], num_demos, library, progress)
            digest = _write_npz(tmp / f"{split}.npz", _arrays(data))
            manifest["splits"][split] = {"num_tasks": data.num_tasks, "sha256": digest}
            if progress:
                print(f"  {split:>20}: {data.num_tasks} tasks in "
                      f"{time.perf_counter() - t_split:.1f} s", flush=True)

        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


def _arrays(data: Split) -> dict[str, np.ndarray]:
    return {name: getattr(data, name) for name in _expected_layout(1, 1)}


def read_manifest(root: str | os.PathLike) -> dict:
    """Reads and checks a data set's manifest; raises DataError naming the problem."""
    return io_lib.read_manifest(
        root, fmt=FORMAT, version=VERSION, name="SpriteWorld",
        command="jmandril data spriteworld",
        fields={"seed": (int, 0), "num_demos": (int, 1), "sprite_library": str,
                "horizon": (int, _T, _T), "grid": (int, task_lib.GRID, task_lib.GRID)},
        split_fields={"num_tasks": (int, 1), "sha256": str}, splits=SPLITS)


def load_split(
    root: str | os.PathLike, split: str, *, verify_hash: bool = True,
    rows: np.ndarray | None = None,
) -> Split:
    """Loads one split, checking version, checksum, keys, shapes, dtypes and ranges.

    Args:
      rows: optional task indices [R]; only these tasks are read, in this order.
    """
    if split not in SPLITS:
        raise DataError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}.")
    root = Path(root)
    manifest = read_manifest(root)
    hint = f"regenerate it with `jmandril data spriteworld --out {root}`"
    entry = manifest["splits"].get(split)
    path = root / f"{split}.npz"
    if entry is None or not path.is_file():
        raise DataError(f"{path} is missing; {hint}.")
    if verify_hash and _sha256(path) != entry["sha256"]:
        raise DataError(f"{path} does not match its checksum (truncated or corrupt); {hint}.")
    num_tasks = entry["num_tasks"]
    if rows is not None:
        rows = np.asarray(rows, np.int64)
        if rows.ndim != 1 or (rows.size and (rows.min() < 0 or rows.max() >= num_tasks)):
            raise ValueError(f"rows must be task indices in [0, {num_tasks}) of {split}.")
    try:
        arrays = _read_npz_rows(path, rows)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{path} cannot be read ({err}); {hint}.") from err
    n = num_tasks if rows is None else rows.size
    io_lib.check_members(path, arrays, _expected_layout(n, manifest["num_demos"]), hint)
    data = Split(**{k: arrays[k] for k in _expected_layout(1, 1)})
    _check_ranges(data, path, hint)
    return data


def _check_ranges(data: Split, path: Path, hint: str) -> None:
    """What the per-member ranges cannot say: cost's levels and init's sums."""
    allowed_costs = np.array([task_lib.GOAL_COST, 1.0, 2.0, task_lib.OBSTACLE_COST])
    problems = []
    if not np.isin(data.cost, allowed_costs).all():
        problems.append("cost holds values other than 0, 1, 2, 8")
    if not np.allclose(data.init.sum(-1), 1.0, atol=1e-4):
        problems.append("init rows are not probability vectors")
    if problems:
        raise DataError(f"{path}: {'; '.join(problems)}; {hint}.")


def demo_goal_stats(split: Split, env: int = 0) -> dict[str, np.ndarray]:
    """How much of the goal a split's demos show (environment `env`, 0: training).

    Returns:
      visits_goal: [N, K] bool, whether demo k of task i steps on the goal.
      steps_on_goal: [N, K], its steps on the goal over t = 0..T-1.
      expert_steps_on_goal: [N], the cached expert's expected steps on the goal, the
        same count under its exact visitations (what the demos sample).
    """
    goal = np.isclose(split.cost[:, env], task_lib.GOAL_COST)  # [N, S]
    states = split.demo_states[:, env, :, :-1].astype(np.int64)  # [N, K, T]
    on = goal[np.arange(split.num_tasks)[:, None, None], states]
    expert = (split.expert_visitations[:, env, :-1] * goal[:, None]).sum((1, 2))
    return {"visits_goal": on.any(-1), "steps_on_goal": on.sum(-1),
            "expert_steps_on_goal": expert}


def expert_log_policy(split: Split, task: int, env: int) -> jax.Array:
    """Reconstructs the cached expert's log-policy [T, S, A] from its soft values."""
    mdp = task_lib.spriteworld_mdp()
    values = jnp.asarray(split.expert_values[task, env])
    q = -jnp.asarray(split.cost[task, env])[:, None] + values[1:, mdp.next_state]
    return q - values[:-1, :, None]
