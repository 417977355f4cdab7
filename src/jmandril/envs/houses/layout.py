"""Procedural floor plans: rooms and one-cell corridors by binary space partition,
one door per partition wall, furniture placed so that every free cell stays connected.

Room types repeat where houses repeat them (bedrooms, bathrooms), so that "the
bedroom" can be one of several; corridors are hallways; the largest room is the
living room.

A house is a [H, W] grid. `cls` holds each cell's solid class (wall, door, an object,
or VOID for open floor); `room` holds the room index of every floor, door-adjacent
and object cell (-1 on walls). Doors are passable; walls and objects are not.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from jmandril.envs.houses import classes as C

MIN_ROOM = 3  # cells of floor on each side of a partition
CORRIDOR_P = 0.5  # chance that a box long enough for two rooms and a corridor gets one
# Types of the rooms after the living room, drawn with replacement by these weights.
_TYPE_WEIGHTS = {"bedroom": 4, "bathroom": 2.5, "kitchen": 1.5, "office": 1.5,
                 "dining_room": 1, "laundry_room": 0.7, "storage": 0.7, "garage": 0.5}
OBJECTS_PER_CELLS = 6  # a room holds 1 .. 1 + area // 6 objects (at most MAX_OBJECTS)
MAX_OBJECTS = 5


@dataclasses.dataclass(frozen=True)
class House:
    """One floor plan.

    Attributes:
      cls: [H, W] uint8: VOID (open floor), WALL, DOOR or an object class.
      room: [H, W] int8: room index per cell, -1 on walls and doors.
      room_types: [R] int8: type index (into classes.ROOM_TYPES) of each room.
    """

    cls: np.ndarray
    room: np.ndarray
    room_types: np.ndarray

    @property
    def free(self) -> np.ndarray:
        """[H, W] bool, the walkable cells (open floor and doors)."""
        return (self.cls == C.VOID) | (self.cls == C.DOOR)

    @property
    def shape(self) -> tuple[int, int]:
        return self.cls.shape


def _split(rng, box, walls, min_room, corridors):
    """Recursively partitions box = (y0, x0, y1, x1) (interior, inclusive-exclusive);
    returns [(box, is_corridor)]."""
    y0, x0, y1, x1 = box
    h, w = y1 - y0, x1 - x0
    if corridors and max(h, w) >= 2 * min_room + 3 and rng.random() < CORRIDOR_P:
        # A one-cell corridor between walls at `cut` and `cut + 2`, across the long side.
        if h >= w:
            cut = int(rng.integers(y0 + min_room, y1 - min_room - 2))
            walls += [("h", cut, x0, x1), ("h", cut + 2, x0, x1)]
            return (_split(rng, (y0, x0, cut, x1), walls, min_room, False)
                    + [((cut + 1, x0, cut + 2, x1), True)]
                    + _split(rng, (cut + 3, x0, y1, x1), walls, min_room, False))
        cut = int(rng.integers(x0 + min_room, x1 - min_room - 2))
        walls += [("v", cut, y0, y1), ("v", cut + 2, y0, y1)]
        return (_split(rng, (y0, x0, y1, cut), walls, min_room, False)
                + [((y0, cut + 1, y1, cut + 2), True)]
                + _split(rng, (y0, cut + 3, y1, x1), walls, min_room, False))
    can_h, can_w = h >= 2 * min_room + 1, w >= 2 * min_room + 1
    if not (can_h or can_w) or (h * w <= 16 and rng.random() < 0.5):
        return [(box, False)]
    horizontal = can_h and (not can_w or (h > w) or (h == w and rng.random() < 0.5))
    if horizontal:
        cut = int(rng.integers(y0 + min_room, y1 - min_room))
        walls.append(("h", cut, x0, x1))
        return _split(rng, (y0, x0, cut, x1), walls, min_room, corridors) + _split(
            rng, (cut + 1, x0, y1, x1), walls, min_room, corridors)
    cut = int(rng.integers(x0 + min_room, x1 - min_room))
    walls.append(("v", cut, y0, y1))
    return _split(rng, (y0, x0, y1, cut), walls, min_room, corridors) + _split(
        rng, (y0, cut + 1, y1, x1), walls, min_room, corridors)


def _connected(free: np.ndarray) -> bool:
    cells = list(zip(*np.nonzero(free), strict=True))
    if not cells:
        return False
    seen, queue = {cells[0]}, collections.deque([cells[0]])
    while queue:
        y, x = queue.popleft()
        for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            n = (y + dy, x + dx)
            if 0 <= n[0] < free.shape[0] and 0 <= n[1] < free.shape[1] and free[n] \
                    and n not in seen:
                seen.add(n)
                queue.append(n)
    return len(seen) == len(cells)


def generate_house(rng: np.random.Generator, size: int = 12,
                   max_objects: int = MAX_OBJECTS) -> House:
    """Draws a connected house of size x size cells (walls on the border); houses of 12
    cells or more may have a corridor."""
    if size < 2 * MIN_ROOM + 3:
        raise ValueError(f"house size must be >= {2 * MIN_ROOM + 3}, got {size}.")
    for _ in range(100):
        house = _try_house(rng, size, max_objects)
        if house is not None:
            return house
    raise RuntimeError("could not draw a connected house in 100 tries.")


def _try_house(rng, size, max_objects):
    cls = np.full((size, size), C.WALL, np.uint8)
    room = np.full((size, size), -1, np.int8)
    walls = []
    parts = _split(rng, (1, 1, size - 1, size - 1), walls, MIN_ROOM, size >= 12)
    boxes = [b for b, _ in parts]
    for i, (y0, x0, y1, x1) in enumerate(boxes):
        cls[y0:y1, x0:x1] = C.VOID
        room[y0:y1, x0:x1] = i
    for kind, cut, a, b in walls:  # one door per partition, floor on both sides
        options = [p for p in range(a, b) if (
            kind == "h" and cls[cut - 1, p] == C.VOID and cls[cut + 1, p] == C.VOID) or (
            kind == "v" and cls[p, cut - 1] == C.VOID and cls[p, cut + 1] == C.VOID)]
        if not options:
            return None
        p = options[int(rng.integers(len(options)))]
        cls[(cut, p) if kind == "h" else (p, cut)] = C.DOOR
    # Room types: corridors are hallways, the largest other room the living room, the
    # rest drawn with replacement (a house may have several bedrooms).
    area = [(b[2] - b[0]) * (b[3] - b[1]) for b in boxes]
    names, weights = zip(*_TYPE_WEIGHTS.items(), strict=True)
    drawn = rng.choice(len(names), size=len(boxes), p=np.divide(weights, sum(weights)))
    types = np.array([C.ROOM_TYPES.index(names[d]) for d in drawn], np.int8)
    rooms = [i for i, (_, corridor) in enumerate(parts) if not corridor]
    types[[i for i, (_, corridor) in enumerate(parts) if corridor]] = \
        C.ROOM_TYPES.index("hallway")
    types[max(rooms, key=lambda i: area[i])] = C.ROOM_TYPES.index("living_room")
    # Furniture: objects whose rooms include this room's type, off door-adjacent cells,
    # never disconnecting the free cells.
    near_door = np.zeros_like(cls, bool)
    for y, x in zip(*np.nonzero(cls == C.DOOR), strict=True):
        near_door[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2] = True
    for i, rtype in enumerate(types):
        allowed = [j for j, o in enumerate(C.OBJECTS) if C.ROOM_TYPES[rtype] in o.rooms]
        count = int(rng.integers(1, min(max_objects, 1 + area[i] // OBJECTS_PER_CELLS) + 1))
        for j in rng.permutation(allowed)[:count]:
            cells = [c for c in zip(*np.nonzero((room == i) & (cls == C.VOID) & ~near_door),
                                    strict=True)]
            for k in rng.permutation(len(cells)):
                trial = cls.copy()
                trial[cells[k]] = C.OBJECT_BASE + j
                if _connected((trial == C.VOID) | (trial == C.DOOR)):
                    cls = trial
                    break
    if not _connected((cls == C.VOID) | (cls == C.DOOR)):
        return None
    return House(cls=cls, room=room, room_types=types)
