"""The grid's symmetries: training-time augmentation and the equivariant reward CNN.

SpriteWorld's dynamics (a square grid, 8 moves, clipped at the border) and its uniform
start over free cells are invariant under the 8 symmetries of the square (the dihedral
group D4). Rotating or mirroring a task's image, start distribution, visitations and
demos together therefore gives another valid task, whose expert is the transformed
expert exactly. `transform` applies one of the 8 by index, with gathers from static
tables, so it can be drawn inside `jit` and `vmap`ped; `orbit` and `pull_back` give
`nets.RewardCNN(equivariant=True)` its average over all 8.

Element k: k % 4 quarter turns (counter-clockwise, `np.rot90`), after a transpose when
k >= 4. Element 0 is the identity; "flip" augmentation uses {0, 4}.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jmandril.envs.spriteworld.sprites import CELL_PX
from jmandril.envs.spriteworld.task import GRID

NUM_ELEMENTS = 8


def _apply(k: int, square: np.ndarray) -> np.ndarray:
    return np.rot90(square.T if k >= 4 else square, k % 4)


def _gather_tables(side: int) -> np.ndarray:
    """[8, side * side]: new flat index i of element k reads old flat index table[k, i]."""
    flat = np.arange(side * side).reshape(side, side)
    return np.stack([_apply(k, flat).ravel() for k in range(NUM_ELEMENTS)]).astype(np.int32)


_CELLS = _gather_tables(GRID)  # [8, 400]
_PIXELS = _gather_tables(GRID * CELL_PX)  # [8, 6400]
_NEW_STATE = np.argsort(_CELLS, axis=1).astype(np.int32)  # [8, 400]: old state -> new


def _check_image(image: jax.Array) -> int:
    px = GRID * CELL_PX
    if image.shape[:2] != (px, px):
        raise ValueError(f"image must be [{px}, {px}, C], got {image.shape}.")
    return px


def transform(
    k: jax.Array,
    image: jax.Array,
    maps: jax.Array,
    states: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Applies symmetry k (int in [0, 8)) to one environment's data.

    Args:
      k: [] int, the element.
      image: [80, 80, C] observation.
      maps: [..., 400] per-cell quantities (start distribution, visitations, cost).
      states: int [...] state indices (demos).

    Returns:
      The transformed (image, maps, states), with the same shapes.
    """
    px = _check_image(image)
    if maps.shape[-1] != GRID * GRID:
        raise ValueError(f"maps must end in {GRID * GRID} cells, got {maps.shape}.")
    image = image.reshape(px * px, -1)[jnp.asarray(_PIXELS)[k]].reshape(px, px, -1)
    maps = jnp.take(maps, jnp.asarray(_CELLS)[k], axis=-1)
    states = jnp.asarray(_NEW_STATE)[k][states]
    return image, maps, states


def orbit(image: jax.Array) -> jax.Array:
    """All 8 transforms of an image [80, 80, C], stacked: [8, 80, 80, C] (identity first)."""
    px = _check_image(image)
    return image.reshape(px * px, -1)[jnp.asarray(_PIXELS)].reshape(NUM_ELEMENTS, px, px, -1)


def pull_back(maps: jax.Array) -> jax.Array:
    """Undoes element k on row k of per-cell maps [8, 400] (e.g. rewards of `orbit`)."""
    if maps.shape != (NUM_ELEMENTS, GRID * GRID):
        raise ValueError(f"maps must be [{NUM_ELEMENTS}, {GRID * GRID}], got {maps.shape}.")
    return jnp.take_along_axis(maps, jnp.asarray(_NEW_STATE), axis=1)


def draw(key: jax.Array, kind: str) -> jax.Array:
    """Draws an element for augmentation `kind`: "none" (0), "flip" ({0, 4}), "dihedral"."""
    if kind == "none":
        return jnp.zeros((), jnp.int32)
    if kind == "flip":
        return 4 * jax.random.randint(key, (), 0, 2)
    if kind == "dihedral":
        return jax.random.randint(key, (), 0, NUM_ELEMENTS)
    raise ValueError(f"augment must be 'none', 'flip' or 'dihedral', got {kind!r}.")
