"""Action spaces with id <-> name lookup: the paper's 225-action RFT map, EB-ALFRED's global 162 actions
(plus per-scene instances), and EB-Habitat's 70 actions (paper appendix F.2)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Dict, List, Mapping, Optional, Sequence

from embrl.plan import normalize_name

ASSETS = os.path.join(os.path.dirname(__file__), "assets")

# ALFRED verb -> RFT verb (docs/DESIGN.md "The method", item 1); NoOp is not an action
ALFRED_VERBS = {
    "GotoLocation": "goto",
    "PickupObject": "pickup",
    "PutObject": "put",
    "ToggleObject": "toggle",
    "CoolObject": "cool",
    "SliceObject": "slice",
    "CleanObject": "clean",
    "HeatObject": "heat",
}


@dataclass
class ActionSpace:
    name: str
    actions: List[str]  # index = action id
    _by_name: Dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self._by_name = {}
        for i, a in enumerate(self.actions):
            self._by_name.setdefault(normalize_name(a), i)

    def __len__(self) -> int:
        return len(self.actions)

    def name_of(self, action_id: int) -> str:
        return self.actions[action_id]

    def id_of(self, name: str) -> int:
        key = normalize_name(name)
        if key not in self._by_name:
            raise KeyError(f"'{name}' is not an action of the {self.name} action space")
        return self._by_name[key]

    def __contains__(self, name: str) -> bool:
        return normalize_name(name) in self._by_name

    def as_map(self) -> Dict[int, str]:
        """id -> normalised name, the shape the reward's format check takes."""
        return {i: normalize_name(a) for i, a in enumerate(self.actions)}

    def numbered(self, only: Optional[Sequence[int]] = None, order: str = "id_first") -> str:
        """The prompt's action list: 'action id 0: goto alarmclock, action id 1: ...'; `only`: those ids (their own
        numbers kept, so a plan means the same actions whichever list the prompt showed); order name_first:
        'goto alarmclock: action id 0, ...' (data.action_list_order)."""
        ids = range(len(self.actions)) if only is None else only
        if order == "name_first":
            return ", ".join(f"{self.actions[i]}: action id {i}" for i in ids)
        if order != "id_first":
            raise ValueError(f"'data.action_list_order' is '{order}'; expected id_first or name_first")
        return ", ".join(f"action id {i}: {self.actions[i]}" for i in ids)


@lru_cache(maxsize=4)
def rft225(path: Optional[str] = None) -> ActionSpace:
    with open(path or os.path.join(ASSETS, "alfred_action_map.json")) as f:
        raw = json.load(f)
    ids = sorted(int(k) for k in raw)
    if ids != list(range(len(ids))):
        raise ValueError(f"action map {path}: ids must be 0..N-1 without gaps")
    return ActionSpace("rft225", [raw[str(i)] for i in ids])


@lru_cache(maxsize=1)
def eb_alfred_objects() -> Dict[str, List[str]]:
    with open(os.path.join(ASSETS, "eb_alfred_objects.json")) as f:
        return json.load(f)


def eb_alfred_global() -> List[str]:
    """EB-ALFRED's global action order (EmbodiedBench's utils.py): 162 actions, ids 0..161."""
    o = eb_alfred_objects()
    acts = [f"find a {x}" for x in o["find"]]
    acts += [f"pick up the {x}" for x in o["pick_up"]]
    acts += ["put down the object in hand", "drop the object in hand"]
    for x in o["open_close"]:
        acts += [f"open the {x}", f"close the {x}"]
    for x in o["turn_on_off"]:
        acts += [f"turn on the {x}", f"turn off the {x}"]
    acts += [f"slice the {x}" for x in o["slice"]]
    return acts


def eb_alfred(instance_counts: Optional[Mapping[str, int]] = None) -> ActionSpace:
    """The global 162 actions, then per-scene extra instances (`find a Cabinet_2`, `open the Cabinet_2`, ...)
    for every object with several instances, in sorted name order."""
    acts = eb_alfred_global()
    openable = set(eb_alfred_objects()["open_close"])
    for obj in sorted(instance_counts or {}):
        for i in range(2, int(instance_counts[obj]) + 1):
            acts.append(f"find a {obj}_{i}")
            if obj in openable:
                acts += [f"open the {obj}_{i}", f"close the {obj}_{i}"]
    return ActionSpace("eb_alfred", acts)


@lru_cache(maxsize=1)
def eb_habitat() -> ActionSpace:
    with open(os.path.join(ASSETS, "eb_habitat_actions.json")) as f:
        return ActionSpace("eb_habitat", json.load(f))


def get_action_space(name: str, path: Optional[str] = None) -> ActionSpace:
    if name == "rft225":
        return rft225(path)
    if name == "eb_alfred":
        return eb_alfred()
    if name == "eb_habitat":
        return eb_habitat()
    raise ValueError(f"unknown action space '{name}' (rft225 | eb_alfred | eb_habitat)")
