"""The symbolic ALFRED scene: entities (objects and receptacles, with instances) and their states.

Built from a compact ALFRED record: the scene's movable objects, the receptacles and appliances the plan and
`pddl_params` need, and a few scene-type distractors. Names follow EB-ALFRED (CamelCase; `X`, `X_2`, ...).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Dict, List, Optional

from embrl.actions import eb_alfred_objects

SPECIAL_NAMES = {"sinkbasin": "Sink", "bathtubbasin": "Bathtub", "handtowelholder": "HandTowelHolder"}
OPENABLE = {"Safe", "Laptop", "Fridge", "Box", "Microwave", "Cabinet", "Drawer"}
TOGGLEABLE = {"Microwave", "DeskLamp", "FloorLamp", "Faucet"}
SLICEABLE = {"Potato", "Lettuce", "Tomato", "Apple", "Bread"}
CUTTERS = {"Knife", "ButterKnife"}
FIXED_EXTRA = {"HandTowelHolder", "Faucet", "DeskLamp", "FloorLamp"}  # fixed, not receptacles of movable objects

# distractor receptacles by ALFRED floor-plan range (kitchens 1-30, living rooms 201-230, bedrooms 301-330, baths 401-430)
ROOM_RECEPTACLES = {
    "kitchen": ["CounterTop", "Cabinet", "Drawer", "Fridge", "Microwave", "Sink", "StoveBurner", "DiningTable", "GarbageCan", "CoffeeMachine", "Shelf"],
    "living": ["Sofa", "CoffeeTable", "SideTable", "ArmChair", "Drawer", "Cabinet", "Shelf", "GarbageCan", "Dresser"],
    "bedroom": ["Bed", "Desk", "Dresser", "Drawer", "SideTable", "Shelf", "GarbageCan", "Safe"],
    "bathroom": ["Sink", "Bathtub", "Toilet", "CounterTop", "Cabinet", "Drawer", "GarbageCan", "ToiletPaperHanger", "Shelf"],
}


def room_of(scene_num: Optional[int]) -> str:
    n = int(scene_num or 1)
    return "kitchen" if n < 100 else "living" if n < 300 else "bedroom" if n < 400 else "bathroom"


def _lower_lookup() -> Dict[str, str]:
    o = eb_alfred_objects()
    names = set(o["find"]) | set(o["pick_up"]) | set(o["receptacles"]) | set(o["open_close"]) | set(o["turn_on_off"]) | set(o["slice"])
    table = {n.lower(): n for n in names}
    table.update(SPECIAL_NAMES)
    return table


_LOOKUP = None


def eb_name(alfred_name: str) -> str:
    """ALFRED's lower-case argument -> EB-ALFRED's CamelCase type name."""
    global _LOOKUP
    if _LOOKUP is None:
        _LOOKUP = _lower_lookup()
    key = alfred_name.strip().lower()
    return _LOOKUP.get(key, alfred_name[:1].upper() + alfred_name[1:])


def instance_name(obj_type: str, index: int) -> str:
    return obj_type if index == 1 else f"{obj_type}_{index}"


@dataclass
class Entity:
    name: str  # instance name: Apple, Apple_2
    type: str
    index: int
    fixed: bool  # receptacles and appliances never move
    parent: Optional[str] = None  # the entity it is in/on (movable objects)
    is_open: bool = False
    is_on: bool = False
    sliced: bool = False
    clean: bool = False
    hot: bool = False
    cold: bool = False
    key: str = ""  # the instance name in creation order: what scene building keys on, whatever the numbering

    @property
    def openable(self) -> bool:
        return self.type in OPENABLE

    @property
    def toggleable(self) -> bool:
        return self.type in TOGGLEABLE

    @property
    def is_receptacle(self) -> bool:
        return self.type in RECEPTACLE_TYPES


RECEPTACLE_TYPES = set(eb_alfred_objects()["receptacles"]) | {"HandTowelHolder"}


@dataclass
class Scene:
    entities: Dict[str, Entity] = field(default_factory=dict)
    order: List[str] = field(default_factory=list)  # creation order (the builder's); instance numbers may differ
    # type -> the instance number of its k-th created entity (a permutation of 1..n); absent: creation order
    numbering: Dict[str, List[int]] = field(default_factory=dict)

    def add(self, obj_type: str, fixed: bool, parent: Optional[str] = None) -> Entity:
        k = sum(1 for e in self.entities.values() if e.type == obj_type)
        perm = self.numbering.get(obj_type, [])
        index = perm[k] if k < len(perm) else max(len(perm), k) + 1
        e = Entity(instance_name(obj_type, index), obj_type, index, fixed, parent, key=instance_name(obj_type, k + 1))
        self.entities[e.name] = e
        self.order.append(e.name)
        return e

    def of_type(self, obj_type: str) -> List[Entity]:
        return [self.entities[n] for n in self.order if self.entities[n].type == obj_type]

    def first(self, obj_type: str) -> Optional[Entity]:
        found = self.of_type(obj_type)
        return found[0] if found else None

    def ensure(self, obj_type: str, fixed: bool) -> Entity:
        return self.first(obj_type) or self.add(obj_type, fixed)

    def children(self, name: str) -> List[Entity]:
        return [self.entities[n] for n in self.order if self.entities[n].parent == name]

    def place_of(self, name: str) -> str:
        """The top-level fixed entity an entity sits in/on (where the agent stands to reach it)."""
        e = self.entities[name]
        seen = 0
        while e.parent is not None and e.parent in self.entities and seen < 16:
            e = self.entities[e.parent]
            seen += 1
        return e.name

    def instance_counts(self) -> Dict[str, int]:
        counts: Dict[str, int] = {}
        for e in self.entities.values():
            counts[e.type] = counts.get(e.type, 0) + 1
        return {t: c for t, c in counts.items() if c > 1}


def stable_choice(key: str, options: List[str]) -> str:
    h = int(hashlib.sha256(key.encode()).hexdigest(), 16)
    return options[h % len(options)]
