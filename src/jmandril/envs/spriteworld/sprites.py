"""A procedurally drawn sprite library standing in for the StarCraft units.

Each unit is drawn from a generator seeded by its name (crc32), so the library is the
same on every machine without shipping any image. Units differ in silhouette (a
mirrored random blob plus unit-specific parts), palette (hue, saturation, value of
body and trim) and pattern (stripes, checks, dots, rings or plain).

A sprite is an RGBA image of (4 * h) x (4 * w) pixels for a footprint of h x w grid
cells (4 px per cell). Its footprint mask is the set of cells its silhouette covers.
Buildings have one pose; characters have POSES_PER_CHARACTER poses (animation frames).
"""

from __future__ import annotations

import colorsys
import zlib

import numpy as np
from flax import struct

CELL_PX = 4
POSES_PER_CHARACTER = 3

# The appendix's lists (names from the original game files).
BUILDINGS = (
    "academy assim barrack beacon cerebrat chemlab chrysal cocoon comsat control depot "
    "drydock egg extract factory fcolony forge gateway genelab geyser hatchery hive infest "
    "lair larva mutapit nest nexus nukesilo nydustpit overlord physics probe pylon prism "
    "pillbox queen rcluster refinery research robotic sbattery scolony spire starbase "
    "stargate starport temple warm weaponpl wessel"
).split()
CHARACTERS = (
    "acritter arbiter archives archon avenger battlecr brood bugguy carrier civilian defiler "
    "dragoon drone dropship firebat gencore ghost guardian hydra intercept jcritter lurker "
    "marine missile mutacham mutalid sapper scout scv shuttle snakey spider stank tank "
    "templar trilob ucereb uikerr ultra vulture witness zealot zergling"
).split()
# More names, so that 100 units remain for meta-training after the 5 held out.
EXTRA_BUILDINGS = "bunker turret obelisk citadel outpost silo".split()
EXTRA_CHARACTERS = "reaver observer corsair devourer scourge medic goliath".split()

# The "new sprites" split: never seen in meta-training (2 buildings, 3 characters).
HELD_OUT = ("nexus", "spire", "hydra", "vulture", "zealot")


@struct.dataclass
class SpriteLibrary:
    """All units, padded to a common size.

    Letters: U units, P = POSES_PER_CHARACTER poses, h, w footprint cells (max 4).

    Attributes:
      rgba: [U, P, 16, 16, 4] uint8 pose images; alpha 255 inside the silhouette.
      footprint: [U, P, 4, 4] bool cell masks (a cell is covered when at least 4 of
        its 16 pixels are).
      num_poses: [U] int32, 1 for buildings.
      names: static tuple of U names.
      is_building: static tuple of U bools.
    """

    rgba: np.ndarray  # [U, P, 16, 16, 4] uint8
    footprint: np.ndarray  # [U, P, 4, 4] bool
    num_poses: np.ndarray  # [U] int32
    names: tuple = struct.field(pytree_node=False, default=())
    is_building: tuple = struct.field(pytree_node=False, default=())

    def index(self, name: str) -> int:
        return self.names.index(name)

    @property
    def held_out_ids(self) -> np.ndarray:
        return np.array([self.index(n) for n in HELD_OUT])

    @property
    def seen_ids(self) -> np.ndarray:
        held = set(HELD_OUT)
        return np.array([i for i, n in enumerate(self.names) if n not in held])


def _rng_for(name: str) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(name.encode()))


def _blob(rng: np.random.Generator, h_px: int, w_px: int, building: bool) -> np.ndarray:
    """A left-right symmetric silhouette [h_px, w_px] bool, filled and connected."""
    yy, xx = np.mgrid[0:h_px, 0:w_px] + 0.5
    cy, cx = h_px / 2, w_px / 2
    mask = np.zeros((h_px, w_px), bool)
    if building:
        # A footprint-filling base block with towers, notches or domes.
        inset = rng.integers(0, 2)
        mask[inset : h_px - inset, inset : w_px - inset] = True
        for _ in range(rng.integers(1, 4)):
            kind = rng.integers(3)
            ry, rx = rng.uniform(1.5, h_px / 3), rng.uniform(1.5, w_px / 3)
            py, px = rng.uniform(0, h_px), rng.uniform(0, cx)
            blob = ((yy - py) / ry) ** 2 + ((xx - px) / rx) ** 2 < 1
            blob |= blob[:, ::-1]
            mask = mask & ~blob if kind == 0 else mask | blob
        # Keep the silhouette large enough: never cut more than the corners.
        core = ((yy - cy) / (0.42 * h_px)) ** 2 + ((xx - cx) / (0.42 * w_px)) ** 2 < 1
        mask |= core
    else:
        # A body ellipse plus limbs / wings / a head.
        ry, rx = rng.uniform(0.28, 0.45) * h_px, rng.uniform(0.2, 0.4) * w_px
        mask |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
        for _ in range(rng.integers(2, 5)):
            ry, rx = rng.uniform(0.8, 0.3 * h_px), rng.uniform(0.8, 0.3 * w_px)
            py, px = rng.uniform(0.1, 0.9) * h_px, rng.uniform(0.05, 0.5) * w_px
            part = ((yy - py) / ry) ** 2 + ((xx - px) / rx) ** 2 < 1
            mask |= part | part[:, ::-1]
    return mask


def _palette(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    hue = rng.uniform()
    # Avoid the terrain's greens and browns for the body so units read as units.
    while 0.05 < hue < 0.40:
        hue = rng.uniform()
    sat, val = rng.uniform(0.5, 1.0), rng.uniform(0.55, 1.0)
    body = np.array(colorsys.hsv_to_rgb(hue, sat, val))
    trim = np.array(colorsys.hsv_to_rgb((hue + rng.uniform(0.3, 0.7)) % 1, sat, 1 - 0.6 * val))
    edge = body * 0.35
    return body, trim, edge


def _pattern(rng: np.random.Generator, h_px: int, w_px: int) -> np.ndarray:
    yy, xx = np.mgrid[0:h_px, 0:w_px]
    kind = rng.integers(5)
    period = rng.integers(2, 4)
    if kind == 0:
        return (yy // period) % 2 == 0
    if kind == 1:
        return ((yy // period) + (xx // period)) % 2 == 0
    if kind == 2:
        return (yy % (period + 1) == 0) & (xx % (period + 1) == 0)
    if kind == 3:
        r = np.hypot(yy - h_px / 2 + 0.5, xx - w_px / 2 + 0.5)
        return (r.astype(int) // period) % 2 == 0
    return np.zeros((h_px, w_px), bool)


def _outline(mask: np.ndarray) -> np.ndarray:
    padded = np.pad(mask, 1)
    inner = padded[:-2, 1:-1] & padded[2:, 1:-1] & padded[1:-1, :-2] & padded[1:-1, 2:]
    return mask & ~inner


def _footprint(mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape[0] // CELL_PX, mask.shape[1] // CELL_PX
    cover = mask.reshape(h, CELL_PX, w, CELL_PX).sum((1, 3))
    return cover >= 4


def _pose(base: np.ndarray, frame: int) -> np.ndarray:
    """Animation frame `frame` of a character: legs and head swing left or right."""
    if frame == 0:
        return base
    rows = np.flatnonzero(base.any(1))
    top, bottom = rows.min(), rows.max() + 1
    quarter = max(1, (bottom - top) // 3)
    shift = 1 if frame == 1 else -1
    out = base.copy()
    out[bottom - quarter : bottom] = np.roll(base[bottom - quarter : bottom], shift, axis=1)
    out[top : top + quarter] = np.roll(base[top : top + quarter], -shift, axis=1)
    if np.array_equal(out, base):  # a shape the swing leaves unchanged: crouch instead
        out[bottom - frame : bottom] = False
    return out


def draw_unit(name: str, building: bool) -> tuple[np.ndarray, np.ndarray]:
    """Draws one unit: rgba [P, 16, 16, 4] uint8 (unused poses zero) and footprints."""
    rng = _rng_for(name)
    h = int(rng.integers(3, 5)) if building else int(rng.integers(2, 4))
    w = int(rng.integers(3, 5)) if building else int(rng.integers(2, 4))
    h_px, w_px = h * CELL_PX, w * CELL_PX
    base = _blob(rng, h_px, w_px, building)
    body, trim, edge = _palette(rng)
    pattern = _pattern(rng, h_px, w_px)
    num = 1 if building else POSES_PER_CHARACTER
    rgba = np.zeros((POSES_PER_CHARACTER, 16, 16, 4), np.uint8)
    foot = np.zeros((POSES_PER_CHARACTER, 4, 4), bool)
    for p in range(num):
        mask = _pose(base, p)
        colour = np.where(pattern[..., None], trim, body)
        colour = np.where(_outline(mask)[..., None], edge, colour)
        img = np.concatenate([colour, mask[..., None].astype(float)], -1)
        rgba[p, :h_px, :w_px] = np.round(img * 255).astype(np.uint8) * mask[..., None]
        foot[p, :h, :w] = _footprint(mask)
        if foot[p].sum() < 4:  # never a footprint smaller than 2x2 cells
            foot[p, :2, :2] = True
    return rgba, foot


def build_library() -> SpriteLibrary:
    """Draws all units, buildings first (deterministic, no randomness from outside)."""
    names = tuple(BUILDINGS + EXTRA_BUILDINGS + CHARACTERS + EXTRA_CHARACTERS)
    is_building = tuple([True] * (len(BUILDINGS) + len(EXTRA_BUILDINGS))) + tuple(
        [False] * (len(CHARACTERS) + len(EXTRA_CHARACTERS))
    )
    drawn = [draw_unit(n, b) for n, b in zip(names, is_building, strict=True)]
    return SpriteLibrary(
        rgba=np.stack([d[0] for d in drawn]),
        footprint=np.stack([d[1] for d in drawn]),
        num_poses=np.array([1 if b else POSES_PER_CHARACTER for b in is_building], np.int32),
        names=names,
        is_building=is_building,
    )
