"""The 61 semantic classes of the Houses environment, in one table.

A panorama pixel holds one class index (uint8); the reward net one-hot encodes it.
Classes 0-3 are structure, 4-13 room types (a floor pixel takes the type of the room
it belongs to, so rooms are visible), 14-60 object categories. Each object has a
height (in wall heights; walls are 1.0, the camera is at 0.5), whether it can be
picked up (PICK tasks), and the room types it is placed in.
"""

from __future__ import annotations

import dataclasses

STRUCTURE = ("void", "wall", "door", "ceiling")
ROOM_TYPES = ("kitchen", "bedroom", "living_room", "bathroom", "hallway", "dining_room",
              "office", "garage", "laundry_room", "storage")


@dataclasses.dataclass(frozen=True)
class ObjectClass:
    name: str
    height: float  # 1.0 = wall height
    pickable: bool
    rooms: tuple[str, ...]


_K, _B, _L, _BA, _H, _D, _O, _G, _LA, _S = ROOM_TYPES
_ANY = ROOM_TYPES
OBJECTS = (
    ObjectClass("fridge", 1.0, False, (_K,)),
    ObjectClass("oven", 0.45, False, (_K,)),
    ObjectClass("kitchen_sink", 0.45, False, (_K,)),
    ObjectClass("dishwasher", 0.45, False, (_K,)),
    ObjectClass("kitchen_cabinet", 0.45, False, (_K, _LA)),
    ObjectClass("microwave", 0.2, True, (_K,)),
    ObjectClass("bed", 0.3, False, (_B,)),
    ObjectClass("wardrobe", 1.0, False, (_B,)),
    ObjectClass("nightstand", 0.3, False, (_B,)),
    ObjectClass("dresser", 0.5, False, (_B,)),
    ObjectClass("sofa", 0.4, False, (_L,)),
    ObjectClass("armchair", 0.4, False, (_L, _O)),
    ObjectClass("coffee_table", 0.25, False, (_L,)),
    ObjectClass("tv_stand", 0.5, False, (_L, _B)),
    ObjectClass("fireplace", 0.6, False, (_L,)),
    ObjectClass("piano", 0.5, False, (_L,)),
    ObjectClass("bookshelf", 1.0, False, (_L, _O)),
    ObjectClass("toilet", 0.4, False, (_BA,)),
    ObjectClass("bathtub", 0.3, False, (_BA,)),
    ObjectClass("shower", 1.0, False, (_BA,)),
    ObjectClass("bathroom_sink", 0.45, False, (_BA,)),
    ObjectClass("towel", 0.15, True, (_BA, _LA)),
    ObjectClass("coat_rack", 0.9, False, (_H,)),
    ObjectClass("shoe_rack", 0.3, False, (_H, _G)),
    ObjectClass("console_table", 0.4, False, (_H,)),
    ObjectClass("dining_table", 0.4, False, (_D,)),
    ObjectClass("dining_chair", 0.45, False, (_D,)),
    ObjectClass("sideboard", 0.45, False, (_D,)),
    ObjectClass("desk", 0.4, False, (_O,)),
    ObjectClass("office_chair", 0.45, False, (_O,)),
    ObjectClass("filing_cabinet", 0.6, False, (_O,)),
    ObjectClass("car", 0.6, False, (_G,)),
    ObjectClass("workbench", 0.45, False, (_G,)),
    ObjectClass("bicycle", 0.5, False, (_G,)),
    ObjectClass("washer", 0.45, False, (_LA,)),
    ObjectClass("dryer", 0.45, False, (_LA,)),
    ObjectClass("ironing_board", 0.4, False, (_LA,)),
    ObjectClass("shelf", 1.0, False, (_S, _G)),
    ObjectClass("storage_box", 0.3, False, (_S,)),
    ObjectClass("plant", 0.5, True, (_L, _H, _O, _D)),
    ObjectClass("lamp", 0.7, True, (_L, _B, _O)),
    ObjectClass("laptop", 0.1, True, (_O, _L, _B)),
    ObjectClass("book", 0.1, True, (_O, _L, _B)),
    ObjectClass("vase", 0.3, True, (_D, _L, _H)),
    ObjectClass("toy", 0.15, True, (_B, _L)),
    ObjectClass("trash_can", 0.3, True, _ANY),
    ObjectClass("basket", 0.2, True, (_LA, _S, _BA)),
)

NAMES = STRUCTURE + ROOM_TYPES + tuple(o.name for o in OBJECTS)
NUM_CLASSES = len(NAMES)
VOID, WALL, DOOR, CEILING = range(4)
ROOM_BASE = len(STRUCTURE)  # class of room type i is ROOM_BASE + i
OBJECT_BASE = ROOM_BASE + len(ROOM_TYPES)  # class of object j is OBJECT_BASE + j
PICKABLE = tuple(j for j, o in enumerate(OBJECTS) if o.pickable)  # object indices

assert NUM_CLASSES == 61, NUM_CLASSES


def class_of(name: str) -> int:
    """The class index of a structure, room type or object name."""
    try:
        return NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown Houses class {name!r}.") from None


def table() -> str:
    """The class table as Markdown (index, name, kind, height, pickable, rooms)."""
    lines = ["| class | name | kind | height | pickable | rooms |", "|---|---|---|---|---|---|"]
    for i, name in enumerate(STRUCTURE):
        lines.append(f"| {i} | {name} | structure | | | |")
    for i, name in enumerate(ROOM_TYPES):
        lines.append(f"| {ROOM_BASE + i} | {name} | room (floor) | | | |")
    for j, o in enumerate(OBJECTS):
        lines.append(f"| {OBJECT_BASE + j} | {o.name} | object | {o.height} | "
                     f"{'yes' if o.pickable else ''} | {', '.join(o.rooms)} |")
    return "\n".join(lines)
