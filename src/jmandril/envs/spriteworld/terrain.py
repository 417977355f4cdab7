"""Seamless procedural terrain from tiles with neighbour constraints (appendix A.2).

Each tile is a 4x4 px texture with a category (grass or dirt; no water here) and, for
each of its 4 sides, the set of tiles allowed next to it. A breadth-first traversal
from a random cell places tiles: each new cell samples from the tiles allowed by all
its already-placed neighbours, weighted so that the terrain forms patches (see
`generate_terrain`). The "verge" grass tile is allowed next to every tile, so the
allowed set is never empty and no backtracking is needed.
"""

from __future__ import annotations

import collections

import numpy as np

GRASS, DIRT = 0, 1
CATEGORY_NAMES = ("grass", "dirt")
CATEGORY_COST = np.array([2.0, 1.0])  # the expert's cost per cell, by category
SIDES = ("N", "E", "S", "W")
_OPPOSITE = {"N": "S", "S": "N", "E": "W", "W": "E"}
_STEP = {"N": (-1, 0), "E": (0, 1), "S": (1, 0), "W": (0, -1)}


def _texture(seed: int, base, spots, density: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.tile(np.array(base, float), (4, 4, 1))
    img *= rng.uniform(0.9, 1.1, size=(4, 4, 1))
    dots = rng.uniform(size=(4, 4)) < density
    img[dots] = spots
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


# name, category, base RGB, spot RGB, spot density
_TILE_SPECS = (
    ("grass_meadow", GRASS, (70, 140, 60), (95, 170, 70), 0.25),
    ("grass_dark", GRASS, (45, 105, 45), (60, 125, 50), 0.35),
    ("grass_flowers", GRASS, (80, 150, 65), (220, 210, 90), 0.15),
    ("grass_verge", GRASS, (95, 135, 60), (135, 110, 70), 0.30),
    ("dirt_sand", DIRT, (165, 130, 85), (185, 150, 100), 0.25),
    ("dirt_mud", DIRT, (120, 90, 60), (100, 75, 50), 0.35),
    ("dirt_pebbles", DIRT, (150, 120, 85), (200, 195, 185), 0.20),
)
TILE_NAMES = tuple(s[0] for s in _TILE_SPECS)
TILE_CATEGORY = np.array([s[1] for s in _TILE_SPECS])
TILE_RGB = np.stack([_texture(i, s[2], s[3], s[4]) for i, s in enumerate(_TILE_SPECS)])
NUM_TILES = len(_TILE_SPECS)
_VERGE = TILE_NAMES.index("grass_verge")


def _allowed_table() -> dict[str, np.ndarray]:
    """allowed[side][i, j]: tile j may sit on side `side` of tile i.

    Same-category tiles may touch; grass and dirt meet only through the verge tile.
    The relation is symmetric (allowed[side][i, j] == allowed[opposite][j, i]).
    """
    same = TILE_CATEGORY[:, None] == TILE_CATEGORY[None, :]
    verge = np.zeros((NUM_TILES, NUM_TILES), bool)
    verge[_VERGE, :] = verge[:, _VERGE] = True
    rel = same | verge
    return {side: rel.copy() for side in SIDES}


ALLOWED = _allowed_table()


def _category_field(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A smooth random preference in [0, 1] for dirt over grass, [height, width]."""
    yy, xx = np.mgrid[0:height, 0:width]
    field = np.zeros((height, width))
    for _ in range(int(rng.integers(6, 12))):
        cy, cx = rng.uniform(0, height), rng.uniform(0, width)
        radius = rng.uniform(2.0, 4.5)
        field += rng.choice([-1.0, 1.0]) * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / radius**2)
    return 1.0 / (1.0 + np.exp(-4.0 * (field + rng.uniform(-0.3, 0.3))))


def generate_terrain(
    rng: np.random.Generator, height: int = 20, width: int = 20, *, sharpness: float = 0.9
) -> np.ndarray:
    """Samples a seamless tile map [height, width] int (indices into TILE_NAMES).

    A breadth-first traversal from a random cell visits every cell once. Each new cell
    samples a tile from those allowed by all its placed neighbours. The weights favour
    the parent's tile variant (texture patches) and a smooth random field's category
    (grass or dirt patches); the constraints alone decide where verges go.

    Args:
      rng: the generator to draw from (consumed).
      height, width: map size in cells.
      sharpness: how strongly the category field is followed, in [0.5, 1).
    """
    dirt_pref = _category_field(rng, height, width)
    # Per cell, only small lookups and the draw: the weight tables are built once, the
    # map is a list of lists, and the draw is Generator.choice's own (cumulative sum,
    # one uniform, searchsorted), so maps and the generator's state after are exactly
    # those of rng.choice(NUM_TILES, p=...) (tests/test_spriteworld.py checks both).
    is_dirt = TILE_CATEGORY == DIRT
    base = {w: np.where(is_dirt == w, sharpness, 1 - sharpness) for w in (False, True)}
    toward_parent = [np.where(np.arange(NUM_TILES) == t, 4.0, 1.0) for t in range(NUM_TILES)]
    allowed_by = [(_STEP[side], ALLOWED[_OPPOSITE[side]]) for side in SIDES]
    grid = [[-1] * width for _ in range(height)]
    start = (int(rng.integers(height)), int(rng.integers(width)))
    grid[start[0]][start[1]] = int(rng.integers(NUM_TILES))
    queue = collections.deque([start])
    while queue:
        y, x = queue.popleft()
        parent = grid[y][x]
        for k in rng.permutation(4):
            dy, dx = _STEP[SIDES[k]]
            ny, nx = y + dy, x + dx
            if not (0 <= ny < height and 0 <= nx < width) or grid[ny][nx] >= 0:
                continue
            ok = np.ones(NUM_TILES, bool)
            for (sy, sx), allowed in allowed_by:  # every placed neighbour constrains it
                ey, ex = ny + sy, nx + sx
                if 0 <= ey < height and 0 <= ex < width and grid[ey][ex] >= 0:
                    ok &= allowed[grid[ey][ex]]
            want_dirt = bool(dirt_pref[ny, nx] > 0.5)
            weights = base[want_dirt] * toward_parent[parent]
            # A verge is the way from one category to the other: likely where the
            # parent's category differs from the wanted one, rare elsewhere.
            crossing = bool(is_dirt[parent]) != want_dirt
            weights[_VERGE] = sharpness if crossing else 0.05
            weights = weights * ok
            cdf = (weights / weights.sum()).cumsum()
            cdf /= cdf[-1]
            grid[ny][nx] = int(cdf.searchsorted(rng.random(), side="right"))
            queue.append((ny, nx))
    return np.array(grid)


def is_seamless(tiles: np.ndarray) -> bool:
    """True when every horizontally and vertically adjacent pair is allowed."""
    horizontal = ALLOWED["E"][tiles[:, :-1], tiles[:, 1:]]
    vertical = ALLOWED["S"][tiles[:-1, :], tiles[1:, :]]
    return bool(horizontal.all() and vertical.all())


def render_terrain(tiles: np.ndarray) -> np.ndarray:
    """Returns the RGB image [4 * H, 4 * W, 3] uint8 of a tile map."""
    h, w = tiles.shape
    return TILE_RGB[tiles].transpose(0, 2, 1, 3, 4).reshape(4 * h, 4 * w, 3)
