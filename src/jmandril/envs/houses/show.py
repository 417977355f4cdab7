"""Pictures of Houses: a top-down map with rooms, objects, the goal and the demos as
paths, and the first-person panorama of one state, coloured by class."""

from __future__ import annotations

import os

import numpy as np

from jmandril.envs.houses import classes as C
from jmandril.envs.houses import dataset as dataset_lib
from jmandril.envs.houses import task as task_lib
from jmandril.plotting import pyplot as _pyplot
from jmandril.plotting import save_png as _save


def palette() -> np.ndarray:
    """[61, 3] float RGB per class: structure in greys, objects vivid."""
    rng = np.random.default_rng(7)
    colours = rng.uniform(0.15, 0.95, (C.NUM_CLASSES, 3))
    colours[C.FLOOR] = (0.93, 0.9, 0.8)
    colours[C.WALL] = (0.35, 0.35, 0.38)
    colours[C.DOOR] = (0.6, 0.35, 0.1)
    colours[C.CEILING] = (0.85, 0.85, 0.88)
    return colours


def _room_colours(types: np.ndarray) -> np.ndarray:
    """[R, 3] pastel RGB per room for the map (the agent's views show no room types)."""
    rng = np.random.default_rng(11)
    return 0.6 + 0.35 * rng.uniform(0, 1, (len(C.ROOM_TYPES), 3))[types]


def show_environment(data: str | os.PathLike, out: str | os.PathLike, *, split: str = "train",
                     env: int = 0, state: int | None = None) -> None:
    """Draws one environment: the map with goal cells and demos, and a panorama strip
    of `state` (default: the first demo's start)."""
    plt = _pyplot()
    houses = dataset_lib.load_houses(data)
    envs = dataset_lib.load_split(data, split)
    if not 0 <= env < envs.num_envs:
        raise ValueError(f"env {env} is not in [0, {envs.num_envs}) of {split}.")
    hi = int(envs.house[env])
    house = dataset_lib.house_at(houses, hi)
    spec = task_lib.TaskSpec(int(envs.kind[env]), int(envs.room[env]), int(envs.obj[env]))
    height, width = house.shape
    poses = 4 * height * width
    states = poses * task_lib.NUM_HELD  # (held, cell, heading)
    if state is not None and not 0 <= state < states:
        raise ValueError(f"--state must lie in [0, {states}) for {split} env {env} (house "
                         f"{hi}: {height}x{width} cells x 4 headings x what is held), got {state}.")
    pal = palette()
    cell_rgb = pal[house.cls]
    floor = (house.cls == C.VOID) & (house.room >= 0)
    cell_rgb[floor] = _room_colours(house.room_types)[house.room[floor]]
    fig, (ax_map, ax_pano) = plt.subplots(
        2, 1, figsize=(7, 9.5), gridspec_kw={"height_ratios": [3, 1]})
    ax_map.imshow(cell_rgb)
    goal_cells = envs.success[env].reshape(task_lib.NUM_HELD, height * width, 4).any((0, 2))
    gy, gx = np.divmod(np.flatnonzero(goal_cells), width)
    ax_map.scatter(gx, gy, marker="s", s=140, facecolors="none", edgecolors="gold",
                   linewidths=2, label="goal")
    for y, x in zip(*np.nonzero(house.cls >= C.OBJECT_BASE), strict=True):
        ax_map.text(x, y, C.NAMES[house.cls[y, x]][:6], ha="center", va="center", fontsize=5)
    for r, rtype in enumerate(house.room_types):
        ys, xs = np.nonzero(house.room == r)
        ax_map.text(xs.mean(), ys.mean() - 0.4, C.ROOM_TYPES[rtype], ha="center", fontsize=7,
                    style="italic", alpha=0.7)
    for k, demo in enumerate(envs.demo_states[env]):
        cell = (demo.astype(np.int64) % poses) // 4
        dy, dx = np.divmod(cell, width)
        jitter = (k - 2) * 0.06
        ax_map.plot(dx + jitter, dy + jitter, "-", lw=1.2, alpha=0.8)
        ax_map.plot(dx[0] + jitter, dy[0] + jitter, "o", ms=4)
    ax_map.set_title(f"{split} env {env} (house {hi}): {task_lib.describe(house, spec)}",
                     fontsize=9)
    ax_map.set_xticks([])
    ax_map.set_yticks([])
    ax_map.legend(loc="lower right", fontsize=7)
    state = int(envs.demo_states[env, 0, 0]) if state is None else state
    pose = state % poses
    strip = np.concatenate(list(houses["panorama"][hi, pose]), axis=1)  # [24, 128]
    ax_pano.imshow(pal[strip], interpolation="nearest")
    for k in range(1, 4):
        ax_pano.axvline(32 * k - 0.5, color="white", lw=1)
    held = state // poses
    ax_pano.set_title(f"state {state}: cell {divmod(pose // 4, width)}, facing "
                      f"{'NESW'[pose % 4]}, holding "
                      f"{C.NAMES[C.OBJECT_BASE + C.PICKABLE[held - 1]] if held else 'nothing'}"
                      "  (forward | right | back | left)", fontsize=8)
    ax_pano.set_xticks([])
    ax_pano.set_yticks([])
    fig.tight_layout()
    _save(fig, out)
