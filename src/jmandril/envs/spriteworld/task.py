"""SpriteWorld tasks: three units on procedural terrain, the true cost and the image.

A task is 3 distinct units: unit 0 is the goal, units 1 and 2 are obstacles. The
dynamics are the same plain 20x20 8-connected grid (clipped at the border, T = 15) in
every task: the goal lives only in the cost, so only demonstrations can tell which
unit it is.

True cost per cell: obstacle footprint 8, goal footprint 0, otherwise grass 2 and
dirt 1 (appendix A.2). Starts are uniform over the cells outside the obstacles.
"""

from __future__ import annotations

import numpy as np
from flax import struct

from jmandril.envs.spriteworld import terrain as terrain_lib
from jmandril.envs.spriteworld.sprites import CELL_PX, SpriteLibrary
from jmandril.mdp import TabularMDP, grid_mdp

GRID = 20
HORIZON = 15
IMAGE_PX = GRID * CELL_PX  # 80
OBSTACLE_COST = 8.0
GOAL_COST = 0.0
# Meta-val/test units keep this many cells between their footprint box and the border,
# so the expert has to go around obstacles rather than along the edge.
EVAL_MARGIN = 2


@struct.dataclass
class Environment:
    """One layout of a task's units.

    Attributes:
      image: [80, 80, 3] uint8 observation.
      cost: [400] float32 true cost per cell (reward = -cost).
      init: [400] float32 start distribution.
      tiles: [20, 20] int8 terrain tile map.
      unit_cells: [3, 400] bool footprints of goal, obstacle, obstacle.
      poses: [3] int8 pose drawn for each unit.
      corners: [3, 2] int8 top-left (y, x) cell of each unit.
    """

    image: np.ndarray
    cost: np.ndarray
    init: np.ndarray
    tiles: np.ndarray
    unit_cells: np.ndarray
    poses: np.ndarray
    corners: np.ndarray


def spriteworld_mdp(init: np.ndarray | None = None) -> TabularMDP:
    """Returns SpriteWorld's dynamics: 20x20 grid, 8 moves clipped at the border, T=15."""
    return grid_mdp(GRID, GRID, moves=8, horizon=HORIZON, init=init, dtype=np.float32)


def _place(
    rng: np.random.Generator, footprints: list[np.ndarray], margin: int, tries: int = 1000
) -> list[tuple[int, int]]:
    """Samples top-left corners so that no two footprints overlap."""
    occupied = np.zeros((GRID, GRID), bool)
    corners = []
    for foot in footprints:
        h, w = foot.shape
        for _ in range(tries):
            y = int(rng.integers(margin, GRID - margin - h + 1))
            x = int(rng.integers(margin, GRID - margin - w + 1))
            window = occupied[y : y + h, x : x + w]
            if not (window & foot).any():
                window |= foot
                corners.append((y, x))
                break
        else:
            raise RuntimeError("Could not place the units without overlap; lower the margin.")
    return corners


def _trim(foot: np.ndarray) -> np.ndarray:
    rows, cols = np.flatnonzero(foot.any(1)), np.flatnonzero(foot.any(0))
    return foot[: rows.max() + 1, : cols.max() + 1]


def sample_environment(
    rng: np.random.Generator, library: SpriteLibrary, unit_ids: np.ndarray, *, margin: int
) -> Environment:
    """Draws terrain, poses and positions for units (goal first), and renders them.

    Args:
      rng: generator (consumed).
      library: the sprite library.
      unit_ids: [3] int, goal then the two obstacles.
      margin: cells kept free between the units and the border (0 for meta-train).
    """
    tiles = terrain_lib.generate_terrain(rng, GRID, GRID)
    poses = np.array([rng.integers(library.num_poses[u]) for u in unit_ids])
    feet = [_trim(library.footprint[u, p]) for u, p in zip(unit_ids, poses, strict=True)]
    corners = _place(rng, feet, margin)
    image = terrain_lib.render_terrain(tiles).astype(np.float32)
    cells = np.zeros((3, GRID, GRID), bool)
    for k, (u, p, (y, x), foot) in enumerate(zip(unit_ids, poses, corners, feet, strict=True)):
        h, w = foot.shape
        cells[k, y : y + h, x : x + w] = foot
        sprite = library.rgba[u, p, : h * CELL_PX, : w * CELL_PX].astype(np.float32)
        alpha = sprite[..., 3:] / 255.0
        window = image[y * CELL_PX : (y + h) * CELL_PX, x * CELL_PX : (x + w) * CELL_PX]
        window[:] = alpha * sprite[..., :3] + (1 - alpha) * window
    cost = terrain_lib.CATEGORY_COST[terrain_lib.TILE_CATEGORY[tiles]].ravel().copy()
    cost[cells[1:].any(0).ravel()] = OBSTACLE_COST
    cost[cells[0].ravel()] = GOAL_COST
    free = ~cells[1:].any(0).ravel()
    init = free / free.sum()
    return Environment(
        image=np.round(image).astype(np.uint8),
        cost=cost.astype(np.float32),
        init=init.astype(np.float32),
        tiles=tiles.astype(np.int8),
        unit_cells=cells.reshape(3, GRID * GRID),
        poses=poses.astype(np.int8),
        corners=np.array(corners, np.int8),
    )
