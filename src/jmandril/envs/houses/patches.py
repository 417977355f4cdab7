"""A house's panoramas as unique image patches: the exact, cheap input of the Table 3 net.

The reward net's two convolutions (5x5 then 3x3, stride 1, zero padding) make each
pixel's conv features a function of the 7x7 patch of class labels around it. Ray-cast
views repeat a handful of columns, so a house's ~240k view pixels hold only ~10-20k
distinct 7x7 patches, and those hold ~5-10k distinct 5x5 patches. The net evaluates
its convolutions once per distinct patch and gathers the result back to the pixels
(`nets.PanoramaTrunk`); it is the same function as the dense convolutions over the
one-hot images (tested), at a small fraction of the cost, and every derivative is a
dense matmul or a gather.

Only free cells' views are encoded: the agent is never in a blocked cell, so those
states' rewards are irrelevant and set to 0. A pose's panorama (forward, right, back,
left) is a rotation of its cell's four absolute-heading views, so each view image is
encoded once per cell, not once per pose.
"""

from __future__ import annotations

import numpy as np
from flax import struct

from jmandril.envs.houses import classes as C
from jmandril.envs.houses import render

PAD = C.NUM_CLASSES  # the class label outside the image (zero input)
ROWS, COLS = render.ROWS, render.COLS


@struct.dataclass
class PatchCode:
    """One house's views as unique patches (padded to a data set's sizes).

    F free cells (padded), V = 4 F view images, U7 / U5 distinct 7x7 / 5x5 patches.

    Attributes:
      pixel: [V, 24, 32] int32, each pixel's 7x7 patch (row of `sub`).
      sub: [U7, 9] int32, the 5x5 patch (row of `classes5`) at each of the 3x3
        positions of a 7x7 patch, row-major.
      classes5: [U5, 25] int32, labels of each 5x5 patch, row-major, PAD outside the
        image.
      state_index: [S] int32, each state's row in the net's [NUM_HELD * F * 4] outputs,
        or NUM_HELD * F * 4 (a zero) for a blocked cell's state.
    """

    pixel: np.ndarray
    sub: np.ndarray
    classes5: np.ndarray
    state_index: np.ndarray


def _unique_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rows = np.ascontiguousarray(rows, dtype=np.uint8)
    keys = rows.view(np.dtype((np.void, rows.shape[1]))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    return rows[first], inverse.astype(np.int32)


def _windows(images: np.ndarray, k: int) -> np.ndarray:
    """[N, h, w] -> [N, h - k + 1, w - k + 1, k * k] sliding windows, row-major."""
    win = np.lib.stride_tricks.sliding_window_view(images, (k, k), axis=(1, 2))
    return win.reshape(win.shape[:3] + (k * k,))


def encode_views(views: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Encodes view images [V, 24, 32] (class labels) as (pixel, sub, classes5)."""
    if views.ndim != 3 or views.shape[1:] != (ROWS, COLS):
        raise ValueError(f"views must be [V, {ROWS}, {COLS}], got {views.shape}.")
    padded = np.pad(views.astype(np.uint8), ((0, 0), (3, 3), (3, 3)), constant_values=PAD)
    p7, pixel = _unique_rows(_windows(padded, 7).reshape(-1, 49))
    sevens = p7.reshape(-1, 7, 7)
    fives = _windows(sevens, 5).reshape(-1, 25)  # [U7 * 9, 25]
    classes5, sub = _unique_rows(fives)
    return (pixel.reshape(views.shape), sub.reshape(-1, 9), classes5.astype(np.int32))


def state_index(free: np.ndarray, num_held: int, max_free: int) -> np.ndarray:
    """[S] row of each state (held, y, x, o) in outputs [num_held, max_free, 4]."""
    cells = free.ravel()
    slot = np.full(cells.size, -1)
    slot[cells] = np.arange(cells.sum())
    outputs = num_held * max_free * 4
    pose_row = np.where(slot[:, None] >= 0, slot[:, None] * 4 + np.arange(4), -1).ravel()
    held = np.arange(num_held)[:, None] * (max_free * 4)
    rows = np.where(pose_row[None] >= 0, held + pose_row[None], outputs)
    return rows.ravel().astype(np.int32)


def encode_house(panorama: np.ndarray, free: np.ndarray, num_held: int,
                 max_free: int) -> PatchCode:
    """Encodes one house: panorama [4 H W, 4, 24, 32] (render.panoramas), free [H, W]."""
    cells = np.flatnonzero(free.ravel())
    if cells.size > max_free:
        raise ValueError(f"the house has {cells.size} free cells, more than max_free "
                         f"{max_free}.")
    views = panorama[cells * 4]  # heading N's panorama = views by absolute heading
    views = np.concatenate([views, np.full((max_free - cells.size,) + views.shape[1:], PAD,
                                           views.dtype)])
    pixel, sub, classes5 = encode_views(views.reshape(-1, ROWS, COLS))
    return PatchCode(pixel=pixel, sub=sub, classes5=classes5,
                     state_index=state_index(free, num_held, max_free))


def stack(codes: list[PatchCode], multiple: int = 256) -> PatchCode:
    """Stacks houses' codes into [NH, ...] arrays, padding U7 and U5 to a shared size
    (a multiple of `multiple`) with rows that point at an all-PAD patch (zero output)."""
    u7 = -(-max(c.sub.shape[0] for c in codes) // multiple) * multiple
    u5 = -(-max(c.classes5.shape[0] + 1 for c in codes) // multiple) * multiple
    subs, fives = [], []
    for c in codes:
        blank = c.classes5.shape[0]  # an all-PAD 5x5 row appended after the real ones
        fives.append(np.concatenate([c.classes5, np.full((u5 - blank, 25), PAD, np.int32)]))
        subs.append(np.concatenate([c.sub, np.full((u7 - c.sub.shape[0], 9), blank,
                                                   np.int32)]))
    return PatchCode(pixel=np.stack([c.pixel for c in codes]), sub=np.stack(subs),
                     classes5=np.stack(fives),
                     state_index=np.stack([c.state_index for c in codes]))
