"""The 61 semantic classes of the Houses environment, in one table.

A panorama pixel holds one class index (uint8); the reward net one-hot encodes it.
Classes 0-3 are structure (floor, wall, door, ceiling), 4-60 object categories, as in
House3D's semantic rendering (`metadata/colormap_coarse.csv`): one floor class for
every room, so a room's type shows only through its furniture. Each object has a
height (in wall heights; walls are 1.0, the camera is at 0.5), whether it can be
picked up (PICK tasks), the room types it is placed in, and a group of similar
categories (seats, tables, ...): object tasks have a distractor of the target's group.
"""

from __future__ import annotations

import dataclasses

STRUCTURE = ("floor", "wall", "door", "ceiling")
ROOM_TYPES = ("kitchen", "bedroom", "living_room", "bathroom", "hallway", "dining_room",
              "office", "garage", "laundry_room", "storage")


@dataclasses.dataclass(frozen=True)
class ObjectClass:
    name: str
    height: float  # 1.0 = wall height
    pickable: bool
    rooms: tuple[str, ...]
    group: str  # similar categories; every pickable object is in group "portable"


_K, _B, _L, _BA, _H, _D, _O, _G, _LA, _S = ROOM_TYPES
_ANY = ROOM_TYPES
OBJECTS = (
    ObjectClass("fridge", 1.0, False, (_K,), "appliance"),
    ObjectClass("oven", 0.45, False, (_K,), "appliance"),
    ObjectClass("kitchen_sink", 0.45, False, (_K,), "fixture"),
    ObjectClass("dishwasher", 0.45, False, (_K,), "appliance"),
    ObjectClass("kitchen_cabinet", 0.45, False, (_K, _LA), "storage"),
    ObjectClass("microwave", 0.2, True, (_K,), "portable"),
    ObjectClass("bed", 0.3, False, (_B,), "large"),
    ObjectClass("wardrobe", 1.0, False, (_B,), "storage"),
    ObjectClass("nightstand", 0.3, False, (_B,), "table"),
    ObjectClass("dresser", 0.5, False, (_B,), "storage"),
    ObjectClass("sofa", 0.4, False, (_L,), "seat"),
    ObjectClass("armchair", 0.4, False, (_L, _O), "seat"),
    ObjectClass("coffee_table", 0.25, False, (_L,), "table"),
    ObjectClass("tv_stand", 0.5, False, (_L, _B), "storage"),
    ObjectClass("fireplace", 0.6, False, (_L,), "fixture"),
    ObjectClass("piano", 0.5, False, (_L,), "large"),
    ObjectClass("bookshelf", 1.0, False, (_L, _O), "storage"),
    ObjectClass("toilet", 0.4, False, (_BA,), "fixture"),
    ObjectClass("bathtub", 0.3, False, (_BA,), "fixture"),
    ObjectClass("shower", 1.0, False, (_BA,), "fixture"),
    ObjectClass("bathroom_sink", 0.45, False, (_BA,), "fixture"),
    ObjectClass("towel", 0.15, True, (_BA, _LA), "portable"),
    ObjectClass("coat_rack", 0.9, False, (_H,), "large"),
    ObjectClass("shoe_rack", 0.3, False, (_H, _G), "storage"),
    ObjectClass("console_table", 0.4, False, (_H,), "table"),
    ObjectClass("dining_table", 0.4, False, (_D,), "table"),
    ObjectClass("dining_chair", 0.45, False, (_D,), "seat"),
    ObjectClass("sideboard", 0.45, False, (_D,), "storage"),
    ObjectClass("desk", 0.4, False, (_O,), "table"),
    ObjectClass("office_chair", 0.45, False, (_O,), "seat"),
    ObjectClass("filing_cabinet", 0.6, False, (_O,), "storage"),
    ObjectClass("car", 0.6, False, (_G,), "large"),
    ObjectClass("workbench", 0.45, False, (_G,), "table"),
    ObjectClass("bicycle", 0.5, False, (_G,), "large"),
    ObjectClass("washer", 0.45, False, (_LA,), "appliance"),
    ObjectClass("dryer", 0.45, False, (_LA,), "appliance"),
    ObjectClass("ironing_board", 0.4, False, (_LA,), "large"),
    ObjectClass("shelf", 1.0, False, (_S, _G), "storage"),
    ObjectClass("storage_box", 0.3, False, (_S,), "storage"),
    ObjectClass("plant", 0.5, True, (_L, _H, _O, _D), "portable"),
    ObjectClass("lamp", 0.7, True, (_L, _B, _O), "portable"),
    ObjectClass("laptop", 0.1, True, (_O, _L, _B), "portable"),
    ObjectClass("book", 0.1, True, (_O, _L, _B), "portable"),
    ObjectClass("vase", 0.3, True, (_D, _L, _H), "portable"),
    ObjectClass("toy", 0.15, True, (_B, _L), "portable"),
    ObjectClass("trash_can", 0.3, True, _ANY, "portable"),
    ObjectClass("basket", 0.2, True, (_LA, _S, _BA), "portable"),
    # Ten more categories of House3D's coarse map in place of the room-type floors.
    ObjectClass("chair", 0.45, False, (_K, _D, _O), "seat"),
    ObjectClass("ottoman", 0.3, False, (_L, _B), "seat"),
    ObjectClass("table", 0.4, False, (_K, _L, _O), "table"),
    ObjectClass("dressing_table", 0.45, False, (_B,), "table"),
    ObjectClass("television", 0.55, False, (_L, _B, _O), "appliance"),
    ObjectClass("heater", 0.35, False, (_BA, _B, _H, _G), "appliance"),
    ObjectClass("shoes_cabinet", 0.4, False, (_H,), "storage"),
    ObjectClass("gym_equipment", 0.6, False, (_G, _S), "large"),
    ObjectClass("mirror", 0.9, False, (_BA, _B, _H), "fixture"),
    ObjectClass("bench", 0.35, False, (_H, _G, _D), "seat"),
)

NAMES = STRUCTURE + tuple(o.name for o in OBJECTS)
NUM_CLASSES = len(NAMES)
FLOOR, WALL, DOOR, CEILING = range(4)
VOID = FLOOR  # open floor in a house's `cls`
OBJECT_BASE = len(STRUCTURE)  # class of object j is OBJECT_BASE + j
PICKABLE = tuple(j for j, o in enumerate(OBJECTS) if o.pickable)  # object indices

assert NUM_CLASSES == 61, NUM_CLASSES


def class_of(name: str) -> int:
    """The class index of a structure or object name."""
    try:
        return NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown Houses class {name!r}.") from None


def table() -> str:
    """The class table as Markdown (index, name, kind, height, pickable, rooms, group)."""
    lines = ["| class | name | kind | height | pickable | rooms | group |",
             "|---|---|---|---|---|---|---|"]
    for i, name in enumerate(STRUCTURE):
        lines.append(f"| {i} | {name} | structure | | | | |")
    for j, o in enumerate(OBJECTS):
        lines.append(f"| {OBJECT_BASE + j} | {o.name} | object | {o.height} | "
                     f"{'yes' if o.pickable else ''} | {', '.join(o.rooms)} | {o.group} |")
    return "\n".join(lines)
