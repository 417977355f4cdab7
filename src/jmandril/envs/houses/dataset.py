"""Houses data sets: generation, the versioned on-disk format, and loading.

A data set is a directory:

  manifest.json  format name, version, seed, preset, sizes, per-file sha256
  houses.npz     every house (NH of them, training and unseen):
    cls          [NH, H, W] uint8    cell classes (layout.House.cls)
    room         [NH, H, W] int8     room index per cell, -1 on walls and doors
    room_types   [NH, R] int8        type of each room, -1 past the house's rooms
    unseen       [NH] bool           held out: only the `unseen` split uses it
    val          [NH] bool           validation houses: only the train split's last
                                     `val_envs` environments use them
    panorama     [NH, P, 4, 24, 32] uint8  class labels, P = 4 H W poses (render.py)
  train.npz, test.npz, unseen.npz   environments (N of them), S = NUM_HELD * P:
    house        [N] int16           index into houses.npz
    kind         [N] int8            task.NAV_ROOM / NAV_OBJECT / PICK_TO_ROOM
    room, obj    [N] int16           the task's room index / object class (-1 unused)
    init         [N, S] float32      start distribution (uniform off the goal)
    success      [N, S] bool         where the true reward is 1
    expert_success [N] float32
    demo_states  [N, 5, T+1] int16, demo_actions [N, 5, T] int8

`train` and `test` use the training houses (`test` holds other tasks and starts in
them); `unseen` uses only the held-out houses. A preset with `val_houses` ends the
train split with `val_envs` environments in houses of their own, so that validation
measures what UNSEEN HOUSES measures, a new house (manifest: num_val_houses, val_envs).
Files are uncompressed npz with fixed timestamps (the same seed gives identical bytes),
written under a temporary directory that is renamed into place.
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from pathlib import Path

import jax
import numpy as np
from tqdm.auto import tqdm

from jmandril import io as io_lib
from jmandril.envs.houses import classes as C
from jmandril.envs.houses import layout, render
from jmandril.envs.houses import task as task_lib
from jmandril.io import atomic_dir, read_npz_rows, sha256, write_npz

FORMAT = "jmandril-houses"
# 2: starts put at most 10% on the goal; 3: val houses; 4: one floor class (no room
# types in the views), corridors, repeated room types, distractors, spread-out starts.
VERSION = 4
SPLITS = ("train", "test", "unseen")
NUM_DEMOS = 5
PRESETS = {
    # The paper's sizes (appendix B.2): 1004 / 236 / 173 environments, PICK/NAV 716/697;
    # the last 64 training environments in 8 validation houses (not in the paper).
    "paper": dict(sizes={"train": 1004, "test": 236, "unseen": 173}, pick=716,
                  houses=80, val_houses=8, val_envs=64, unseen_houses=16, house_size=12),
    # The CPU experiment (`configs/houses_cpu.json`): 12 x 12 houses (~69 free cells,
    # ~5 rooms, S = 6336 states), the paper's PICK share. 64 training houses (the paper
    # has 80) because what a prior learns of houses is what UNSEEN HOUSES tests. The last
    # 24 training environments lie in 8 validation houses (`val_tasks` 24).
    "cpu": dict(sizes={"train": 480, "test": 48, "unseen": 48}, pick=291,
                houses=64, val_houses=8, val_envs=24, unseen_houses=8, house_size=12),
    # For the tests of the methods: tiny and fast.
    "tiny": dict(sizes={"train": 12, "test": 4, "unseen": 4}, pick=10,
                 houses=2, val_houses=1, val_envs=2, unseen_houses=1, house_size=9),
    # For the tests; the same PICK share.
    "small": dict(sizes={"train": 48, "test": 12, "unseen": 12}, pick=36,
                  houses=6, val_houses=1, val_envs=4, unseen_houses=2, house_size=12),
}


DataError = io_lib.DataError


@dataclasses.dataclass(frozen=True)
class Split:
    """One split's environments; fields as in the module docstring."""

    house: np.ndarray
    kind: np.ndarray
    room: np.ndarray
    obj: np.ndarray
    init: np.ndarray
    success: np.ndarray
    expert_success: np.ndarray
    demo_states: np.ndarray
    demo_actions: np.ndarray

    @property
    def num_envs(self) -> int:
        return self.house.shape[0]


def _house_arrays(houses: list[layout.House], unseen: list[bool],
                  val: list[bool]) -> dict[str, np.ndarray]:
    max_rooms = max(len(h.room_types) for h in houses)
    types = np.full((len(houses), max_rooms), -1, np.int8)
    for i, h in enumerate(houses):
        types[i, :len(h.room_types)] = h.room_types
    return {
        "cls": np.stack([h.cls for h in houses]),
        "room": np.stack([h.room for h in houses]),
        "room_types": types,
        "unseen": np.asarray(unseen, bool),
        "val": np.asarray(val, bool),
        "panorama": np.stack([render.panoramas(render.render_views(h)) for h in houses]),
    }


def house_at(houses: dict[str, np.ndarray], i: int) -> layout.House:
    """Rebuilds house i from houses.npz arrays."""
    types = houses["room_types"][i]
    return layout.House(cls=houses["cls"][i], room=houses["room"][i],
                        room_types=types[types >= 0])


def generate(out: str | os.PathLike, *, seed: int = 0, preset: str = "small",
             progress: bool = True) -> dict:
    """Generates a Houses data set into `out` atomically; returns the manifest."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}.")
    cfg = PRESETS[preset]
    rng = np.random.default_rng(seed)
    n_train, n_unseen = cfg["houses"], cfg["unseen_houses"]
    n_val, val_envs = cfg.get("val_houses", 0), cfg.get("val_envs", 0)
    if (n_val > 0) != (val_envs > 0) or val_envs >= cfg["sizes"]["train"]:
        raise ValueError(f"preset {preset!r}: val_houses and val_envs go together, and "
                         "val_envs must leave training environments.")
    houses = [layout.generate_house(rng, cfg["house_size"])
              for _ in range(n_train + n_val + n_unseen)]
    unseen = [i >= n_train + n_val for i in range(len(houses))]
    val = [n_train <= i < n_train + n_val for i in range(len(houses))]
    tables = [task_lib.next_state_table(h) for h in houses]
    # PICK/NAV over all environments, in a fixed shuffled order.
    total = sum(cfg["sizes"].values())
    is_pick = rng.permutation(np.arange(total) < cfg["pick"])
    key = jax.random.key(seed)
    with atomic_dir(out) as tmp:
        manifest = {"format": FORMAT, "version": VERSION, "seed": seed, "preset": preset,
                    "house_size": cfg["house_size"], "num_houses": len(houses),
                    "num_unseen_houses": n_unseen, "num_val_houses": n_val,
                    "val_envs": val_envs, "horizon": task_lib.HORIZON,
                    "discount": task_lib.DISCOUNT, "num_demos": NUM_DEMOS,
                    "num_classes": C.NUM_CLASSES, "files": {}, "splits": {}}
        manifest["files"]["houses.npz"] = write_npz(tmp / "houses.npz",
                                                    _house_arrays(houses, unseen, val))
        offset = 0
        bar = tqdm(total=total, disable=not progress, desc="houses environments")
        for split in SPLITS:
            pool = [i for i in range(len(houses))
                    if unseen[i] == (split == "unseen") and not val[i]]
            val_pool = [i for i in range(len(houses)) if val[i]]
            rows = []
            for j in range(cfg["sizes"][split]):
                if split == "train" and j == cfg["sizes"][split] - val_envs:
                    pool = val_pool  # the last val_envs: validation houses
                pick = bool(is_pick[offset + j])
                choices = [i for i in pool if not pick or task_lib.pickable_in(houses[i])]
                for _ in range(100):  # a house without a feasible task: draw another
                    hi = int(rng.choice(choices))
                    try:
                        env = task_lib.draw_environment(rng, houses[hi], pick=pick,
                                                        table=tables[hi])
                        break
                    except RuntimeError:
                        continue
                else:
                    raise RuntimeError(f"preset {preset!r}: no feasible task in 100 houses.")
                mdp = task_lib.house_mdp(houses[hi], env.init, table=tables[hi])
                states, actions = task_lib.sample_demos(
                    jax.random.fold_in(key, offset + j), mdp, env.log_policy, NUM_DEMOS)
                rows.append(dict(
                    house=hi, kind=env.spec.kind, room=env.spec.room, obj=env.spec.obj,
                    init=env.init.astype(np.float32),
                    success=env.success, expert_success=np.float32(env.expert_success),
                    demo_states=np.asarray(states, np.int16),
                    demo_actions=np.asarray(actions, np.int8)))
                bar.update()
            offset += cfg["sizes"][split]
            arrays = _stack(rows)
            manifest["files"][f"{split}.npz"] = write_npz(tmp / f"{split}.npz", arrays)
            manifest["splits"][split] = {
                "num_envs": len(rows), "pick": int((arrays["kind"] == 2).sum()),
                "expert_success": float(arrays["expert_success"].mean())}
        bar.close()
        # No timings in the manifest: the same seed gives the same bytes, manifest too.
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


_DTYPES = dict(house=np.int16, kind=np.int8, room=np.int16, obj=np.int16,
               init=np.float32, success=bool, expert_success=np.float32,
               demo_states=np.int16, demo_actions=np.int8)


def _stack(rows: list[dict]) -> dict[str, np.ndarray]:
    return {k: np.stack([np.asarray(r[k]) for r in rows]).astype(_DTYPES[k]) for k in _DTYPES}


def read_manifest(root: str | os.PathLike) -> dict:
    """Reads and checks a data set's manifest; raises DataError naming the problem."""
    manifest = io_lib.read_manifest(
        root, fmt=FORMAT, version=VERSION, name="Houses", command="jmandril data houses",
        fields={"seed": (int, 0), "preset": str, "files": dict, "num_houses": (int, 1),
                "house_size": (int, 3), "horizon": (int, 1), "val_envs": (int, 0),
                "num_val_houses": (int, 0), "num_unseen_houses": (int, 0),
                "discount": (float, 0.0, 1.0), "num_demos": (int, NUM_DEMOS, NUM_DEMOS),
                "num_classes": (int, C.NUM_CLASSES, C.NUM_CLASSES)},
        split_fields={"num_envs": (int, 1), "pick": (int, 0),
                      "expert_success": (float, 0.0, 1.0)}, splits=SPLITS)
    path = Path(root) / "manifest.json"
    for name in ("houses.npz", *(f"{s}.npz" for s in SPLITS)):
        if name not in manifest["files"]:
            raise DataError(f"{path}: files.{name} is missing; regenerate it with "
                            f"`jmandril data houses --out {root}`.")
    for name, digest in manifest["files"].items():
        if not isinstance(digest, str):
            raise DataError(f"{path}: files.{name} must be str (a sha256), got {digest!r}; "
                            f"regenerate it with `jmandril data houses --out {root}`.")
    return manifest


def _load(root: Path, name: str, manifest: dict, verify_hash: bool) -> dict[str, np.ndarray]:
    hint = f"regenerate it with `jmandril data houses --out {root}`"
    path = root / name
    if name not in manifest["files"] or not path.is_file():
        raise DataError(f"{path} is missing; {hint}.")
    if verify_hash and sha256(path) != manifest["files"][name]:
        raise DataError(f"{path} does not match its checksum (truncated or corrupt); {hint}.")
    try:
        return read_npz_rows(path, None)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{path} cannot be read ({err}); {hint}.") from err


_Member = io_lib.Member


def load_houses(root: str | os.PathLike, *, verify_hash: bool = True) -> dict[str, np.ndarray]:
    """Loads houses.npz, checking its checksum, arrays, shapes, dtypes and ranges."""
    root = Path(root)
    manifest = read_manifest(root)
    arrays = _load(root, "houses.npz", manifest, verify_hash)
    n, size = manifest["num_houses"], manifest["house_size"]
    rooms = arrays["room_types"].shape[-1] if "room_types" in arrays else 0
    last = C.NUM_CLASSES - 1
    io_lib.check_members(root / "houses.npz", arrays, {
        "cls": _Member((n, size, size), np.uint8, 0, last),
        "room": _Member((n, size, size), np.int8, -1, rooms - 1),
        "room_types": _Member((n, rooms), np.int8, -1, len(C.ROOM_TYPES) - 1),
        "unseen": _Member((n,), bool), "val": _Member((n,), bool),
        "panorama": _Member((n, 4 * size * size, 4, render.ROWS, render.COLS), np.uint8, 0, last),
    }, f"regenerate it with `jmandril data houses --out {root}`")
    return arrays


def load_split(root: str | os.PathLike, split: str, *, verify_hash: bool = True) -> Split:
    """Loads one split's environments, checking checksum, shapes, dtypes and ranges."""
    if split not in SPLITS:
        raise DataError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}.")
    root = Path(root)
    manifest = read_manifest(root)
    arrays = _load(root, f"{split}.npz", manifest, verify_hash)
    hint = f"regenerate it with `jmandril data houses --out {root}`"
    n = manifest["splits"][split]["num_envs"]
    size = manifest["house_size"]
    states = task_lib.NUM_HELD * 4 * size ** 2
    T = manifest["horizon"]
    io_lib.check_members(root / f"{split}.npz", arrays, {
        "house": _Member((n,), _DTYPES["house"], 0, manifest["num_houses"] - 1),
        "kind": _Member((n,), _DTYPES["kind"], 0, len(task_lib.KIND_NAMES) - 1),
        "room": _Member((n,), _DTYPES["room"], -1, size * size),
        "obj": _Member((n,), _DTYPES["obj"], -1, C.NUM_CLASSES - 1),
        "init": _Member((n, states), _DTYPES["init"], 0.0, 1.0),
        "success": _Member((n, states), _DTYPES["success"]),
        "expert_success": _Member((n,), _DTYPES["expert_success"], 0.0, 1.0),
        "demo_states": _Member((n, NUM_DEMOS, T + 1), _DTYPES["demo_states"], 0, states - 1),
        "demo_actions": _Member((n, NUM_DEMOS, T), _DTYPES["demo_actions"], 0, 4),
    }, hint)
    data = Split(**{k: arrays[k] for k in _DTYPES})
    if not np.allclose(data.init.sum(-1), 1.0, atol=1e-4):
        raise DataError(f"{root}/{split}.npz: init rows are not probability vectors; {hint}.")
    return data
