"""First-person semantic panoramas by ray casting, one column at a time.

For each free cell and absolute heading (N, E, S, W) a 24 x 32 view with a 90 degree
horizontal field of view is cast from the cell centre at camera height 0.5 (walls
are 1.0 high). Each column marches one ray; the first wall, door or full-height
object ends it, and the first lower object on the way is drawn in front, up to its
height. Pixels above the wall are ceiling; below it, floor (one class in every room,
as in House3D's semantic rendering: a room's type shows only through its furniture).
Doors are drawn closed (class door) but are passable.

A pose's panorama is its four views in the order forward, right, back, left, so
turning right rotates the panorama by one view.
"""

from __future__ import annotations

import numpy as np

from jmandril.envs.houses import classes as C
from jmandril.envs.houses.layout import House

ROWS, COLS = 24, 32
_FX = COLS / 2  # 90 degrees horizontally
_FY = ROWS / 2  # vertical focal length: a wall half a cell away fills the view
_CAMERA = 0.5
_STEP = 0.02  # ray-marching step, in cells
_MAX_DIST = 24.0
HEADINGS = ((-1, 0), (0, 1), (1, 0), (0, -1))  # (dy, dx) of N, E, S, W

_HEIGHT = np.zeros(256, np.float32)
_HEIGHT[C.WALL] = _HEIGHT[C.DOOR] = 1.0
for _j, _o in enumerate(C.OBJECTS):
    _HEIGHT[C.OBJECT_BASE + _j] = _o.height


def render_views(house: House) -> np.ndarray:
    """Renders every cell's view in each absolute heading, [H*W, 4, 24, 32] uint8.

    Views of blocked cells are left VOID (those poses are unreachable).
    """
    height, width = house.shape
    cls = house.cls
    # One floor class in every room, as House3D's semantic rendering draws it.
    floor_class = np.where(house.room >= 0, C.FLOOR, C.DOOR).astype(np.uint8)
    out = np.zeros((height * width, 4, ROWS, COLS), np.uint8)
    cells = np.flatnonzero(house.free.ravel())
    cy, cx = np.divmod(cells, width)
    col_off = (np.arange(COLS) + 0.5 - COLS / 2) / _FX  # tan of each column's angle
    ts = np.arange(1, int(_MAX_DIST / _STEP)) * _STEP
    rows = np.arange(ROWS) + 0.5
    for h, (hy, hx) in enumerate(HEADINGS):
        # Ray directions: forward (hy, hx) plus sideways (hx, -hy) scaled by the column.
        dy = hy + col_off * hx  # [COLS]; right of N (-1, 0) is E (0, 1)
        dx = hx - col_off * hy
        norm = np.sqrt(dy**2 + dx**2)
        dy, dx = dy / norm, dx / norm
        cos = 1.0 / norm  # the component along the heading, for perpendicular depth
        py = cy[:, None, None] + 0.5 + dy[None, :, None] * ts  # [P, COLS, steps]
        px = cx[:, None, None] + 0.5 + dx[None, :, None] * ts
        iy = np.clip(np.floor(py).astype(np.int64), 0, height - 1)
        ix = np.clip(np.floor(px).astype(np.int64), 0, width - 1)
        hit = cls[iy, ix]
        own = (iy == cy[:, None, None]) & (ix == cx[:, None, None])
        hgt = np.where(own, 0.0, _HEIGHT[hit])
        opaque = hgt >= 1.0
        t_wall_idx = np.argmax(opaque, axis=-1)  # the border wall always ends a ray
        low = (hgt > 0) & ~opaque & (np.arange(ts.size) < t_wall_idx[..., None])
        has_low = low.any(-1)
        t_low_idx = np.argmax(low, axis=-1)
        take = lambda a, i: np.take_along_axis(a, i[..., None], -1)[..., 0]  # noqa: E731
        d_wall = ts[t_wall_idx] * cos[None]  # [P, COLS] perpendicular depth
        wall_cls = take(hit, t_wall_idx)
        d_low = ts[t_low_idx] * cos[None]
        low_cls = take(hit, t_low_idx)
        low_h = _HEIGHT[low_cls]
        # Height seen by each row at a depth d: z = 0.5 + (12 - row) / 12 * d.
        slope = (_FY - rows) / _FY  # [ROWS]
        z_wall = _CAMERA + slope[None, :, None] * d_wall[:, None, :]  # [P, ROWS, COLS]
        img = np.where(z_wall > 1.0, C.CEILING, wall_cls[:, None, :]).astype(np.uint8)
        below = z_wall < 0.0
        # The floor point a row below the horizon sees: ground depth 0.5 * 12 / (row - 12).
        ground = np.where(slope < 0, _CAMERA / np.maximum(-slope, 1e-6), np.inf)  # [ROWS]
        t_floor = ground[None, :, None] / cos[None, None, :]
        fy = cy[:, None, None] + 0.5 + dy[None, None, :] * t_floor
        fx = cx[:, None, None] + 0.5 + dx[None, None, :] * t_floor
        fy = np.clip(np.nan_to_num(np.floor(fy), posinf=0), 0, height - 1).astype(np.int64)
        fx = np.clip(np.nan_to_num(np.floor(fx), posinf=0), 0, width - 1).astype(np.int64)
        img = np.where(below, floor_class[fy, fx], img)
        z_low = _CAMERA + slope[None, :, None] * d_low[:, None, :]
        in_low = has_low[:, None, :] & (z_low >= 0.0) & (z_low <= low_h[:, None, :])
        img = np.where(in_low, low_cls[:, None, :], img)
        out[cells, h] = img
    return out


def panoramas(views: np.ndarray) -> np.ndarray:
    """Per-pose panoramas from per-heading views: [H*W*4, 4, 24, 32] uint8.

    Pose (cell, o) = cell * 4 + o sees views (o, o+1, o+2, o+3) mod 4: forward, right,
    back, left.
    """
    order = (np.arange(4)[:, None] + np.arange(4)[None]) % 4  # [o, k]
    return views[:, order].reshape(-1, 4, ROWS, COLS)
