"""The symbolic EB-ALFRED world: a `Scene`, the robot's state and the dynamics of EmbodiedBench's high-level actions,
with their validity rules and feedback (the episode around it, with goals and limits, is alfred_env.py's)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Dict, List, Optional

from embrl.actions import eb_alfred_objects
from embrl.envs.scene import CUTTERS, SLICEABLE, Entity, Scene

OK = "Last action executed successfully."
_INSTANCE = re.compile(r"^\w+_\d+$")
PICKABLE = set(eb_alfred_objects()["pick_up"])
_PATTERNS = [
    ("find", re.compile(r"^find an? (\S+)$")),
    ("pickup", re.compile(r"^pick up the (\S+)$")),
    ("put", re.compile(r"^put down the object in hand$")),
    ("drop", re.compile(r"^drop the object in hand$")),
    ("open", re.compile(r"^open the (\S+)$")),
    ("close", re.compile(r"^close the (\S+)$")),
    ("on", re.compile(r"^turn on the (\S+)$")),
    ("off", re.compile(r"^turn off the (\S+)$")),
    ("slice", re.compile(r"^slice the (\S+)$")),
]


class InvalidAction(Exception):
    pass


@dataclass
class Goal:
    task_type: str
    object_target: str
    parent_target: str = ""
    mrecep_target: str = ""
    toggle_target: str = ""
    sliced: bool = False


PROTOCOLS = ("embodiedbench", "embrl_v0")


class SymbolicWorld:
    """Scene + agent state + the dynamics of each action. Raises InvalidAction with EB-style reasons.

    protocol "embodiedbench" keeps EmbodiedBench's bookkeeping (thor_connector.py): `put down` goes into the target of
    the last `find`, which every action but put/open forgets, and drops the object when there is none; its feedback
    strings are EmbodiedBench's. "embrl_v0" is embrl's earlier reading (put down falls back to where the robot is)."""

    def __init__(self, scene: Scene, protocol: str = "embrl_v0"):
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown evaluation protocol '{protocol}' ({' | '.join(PROTOCOLS)})")
        self.scene = scene
        self.eb = protocol == "embodiedbench"
        self.place: Optional[str] = None  # the fixed entity the robot stands at
        self.focus: Optional[str] = None  # the entity it found last (the receptacle `put down` targets)
        self.holding: Optional[str] = None
        self.put_counts: Dict[str, int] = {}  # EmbodiedBench's put_count_dict: put attempts per receptacle this episode

    # ------------------------------------------------------------------ queries
    def ent(self, name: str) -> Entity:
        return self.scene.entities[name]

    def _in_held(self, e: Entity) -> bool:
        cur, hops = e, 0
        while cur.parent is not None and hops < 16:
            if cur.parent == self.holding:
                return True
            cur, hops = self.ent(cur.parent), hops + 1
        return e.name == self.holding

    def is_close(self, name: str) -> bool:
        e = self.ent(name)
        if self._in_held(e):
            return False
        return self.place is not None and self.scene.place_of(name) == self.place

    def enclosed(self, e: Entity) -> bool:
        """Inside a closed receptacle (somewhere up its parent chain)."""
        cur, hops = e, 0
        while cur.parent is not None and hops < 16:
            p = self.ent(cur.parent)
            if p.openable and not p.is_open:
                return True
            cur, hops = p, hops + 1
        return False

    def _resolve(self, token: str) -> List[Entity]:
        """`X_2` names one instance; a bare type name means any instance of it (EB-ALFRED's `pick up the X`)."""
        if _INSTANCE.match(token) and token in self.scene.entities:
            return [self.ent(token)]
        # by instance number, not creation order: a bare name means instance 1 (EB-ALFRED's first in metadata order)
        return sorted(self.scene.of_type(token), key=lambda e: e.index)

    def _existing(self, token: str, verb: str) -> List[Entity]:
        ents = self._resolve(token)
        if not ents:
            eb = {"find": f"Cannot find {token}. This object may not exist in this scene. Try to explore other instances instead.",
                  "pick up": f"Cannot find {token} to pick up. Find the object before picking up it",
                  "open": f"Cannot find {token} to open. Find the object before opening it"}.get(verb, f"Cannot find {token} to {verb}")
            raise InvalidAction(self._say(f"Cannot {verb} {token}: there is no {token} in the scene.", eb))
        return ents

    def _say(self, v0: str, eb: str) -> str:
        return eb if self.eb else v0

    def _close_candidates(self, token: str) -> List[Entity]:
        cands = [e for e in self._resolve(token) if self.is_close(e.name)]
        if self.focus is not None:  # the one just found comes first
            cands.sort(key=lambda e: e.name != self.focus)
        return cands

    # ------------------------------------------------------------------ actions
    def act(self, name: str) -> str:
        for kind, pat in _PATTERNS:
            m = pat.match(name.strip())
            if m:
                try:
                    return getattr(self, f"_do_{kind}")(*m.groups())
                finally:
                    # EmbodiedBench's cur_receptacle: find sets it, put and open keep it, all else forgets it (after
                    # acting: the instance just found is still the nearest one to pick up or slice)
                    if self.eb and kind not in ("find", "put", "open"):
                        self.focus = None
        raise InvalidAction(f"'{name}' is not an action the robot can perform.")

    def _do_find(self, token: str) -> str:
        ents = self._existing(token, "find")
        free = [e for e in ents if not self._in_held(e)]
        if not free:
            raise InvalidAction(self._say(f"The {token} is in the robot's hand already.", f"Cannot move to {token}"))
        target = free[0]
        self.place = self.scene.place_of(target.name)
        self.focus = target.name
        return OK

    def _do_pickup(self, token: str) -> str:
        ents = self._existing(token, "pick up")
        if ents[0].type not in PICKABLE:
            raise InvalidAction(self._say(f"The {token} cannot be picked up.", f"Cannot find {token} to pick up. Find the object before picking up it"))
        if self.holding is not None:
            raise InvalidAction(self._say(f"The robot is already holding the {self.holding}; put it down before picking up another object.",
                                          f"Robot is currently holding {self.ent(self.holding).type}"))
        close = self._close_candidates(token)
        if not close:
            raise InvalidAction(self._say(f"The {token} is not near the robot; find it first.",
                                          f"Cannot find {token} to pick up. Find the object before picking up it"))
        reachable = [e for e in close if not self.enclosed(e)]
        if not reachable:
            raise InvalidAction(self._say(f"The {token} is inside a closed receptacle; open it first.",
                                          f"{token} is not visible because it is in {close[0].parent}. Go there to pick the object instead."))
        e = reachable[0]
        e.parent = None
        self.holding = e.name
        if self.focus == e.name:
            self.focus = self.place
        return OK

    def _put_target(self) -> Optional[Entity]:
        cand = self.focus if self.focus is not None else self.place
        if cand is None:
            return None
        e = self.ent(cand)
        if not e.is_receptacle or self._in_held(e) or not self.is_close(e.name):
            if e.parent is not None and not self._in_held(self.ent(e.parent)):
                return self.ent(e.parent) if self.ent(e.parent).is_receptacle else None
            return self.ent(self.place) if self.place and self.ent(self.place).is_receptacle else None
        return e

    def _do_put(self) -> str:
        if self.holding is None:
            raise InvalidAction(self._say("The robot is not holding any object.", "Robot is not holding any object"))
        if self.eb:
            return self._do_put_eb()
        target = self._put_target()
        if target is None:
            raise InvalidAction("There is no receptacle near the robot to put the object in; find one first.")
        if target.openable and not target.is_open:
            raise InvalidAction(f"The {target.name} is closed; open it before putting an object in.")
        held = self.ent(self.holding)
        held.parent = target.name
        self.holding = None
        self.focus = target.name
        return OK

    def _do_put_eb(self) -> str:
        if self.focus is None:  # nothing found since the last other action: EmbodiedBench drops the object
            return self._do_drop()
        target = self.ent(self.focus)
        self.put_counts[target.name] = self.put_counts.get(target.name, 0) + 1
        fails = (not target.is_receptacle or self._in_held(target) or not self.is_close(target.name)
                 or (target.openable and not target.is_open))
        if fails:
            msg = (f"Putting the object on {target.name} failed. First check whether the receptacle is open or not. "
                   "Also try other instances of the receptacle")
            if self.put_counts[target.name] >= 3:  # the third attempt on one receptacle drops the object (still invalid)
                self._do_drop()
                msg += ". The robot dropped the object instead."
            raise InvalidAction(msg)
        self.ent(self.holding).parent = target.name
        self.holding = None
        return OK

    def _do_drop(self) -> str:
        if self.holding is None:
            raise InvalidAction(self._say("The robot is not holding any object.", "Drop action failed"))
        floor = self.scene.ensure("Floor", fixed=True)
        self.ent(self.holding).parent = floor.name
        self.holding = None
        return OK

    def _one_close(self, token: str, what: str, pred) -> Entity:
        ents = self._existing(token, what)
        eb_missing = {"open": f"Cannot find {token} to open. Find the object before opening it"}.get(what, f"Cannot find {token} to {what}")
        if not pred(ents[0]):
            past = {"open": "opened", "close": "closed", "turn on": "turned on", "turn off": "turned off"}[what]
            raise InvalidAction(self._say(f"The {token} cannot be {past}.", self._failed(what, token)))
        close = self._close_candidates(token)
        if not close:
            raise InvalidAction(self._say(f"The robot is not near the {token}; find it first.", eb_missing))
        return close[0]

    @staticmethod
    def _failed(what: str, token: str) -> str:
        return {"open": f"Open action failed. The {token} is already open", "close": f"Close action failed. The {token} is already closed",
                "turn on": "Turn on action failed", "turn off": "Turn off action failed"}[what]

    def _do_open(self, token: str) -> str:
        e = self._one_close(token, "open", lambda x: x.openable)
        if e.is_open:
            raise InvalidAction(self._say(f"The {e.name} is already open.", self._failed("open", token)))
        if self._in_held(e):
            raise InvalidAction(self._say(f"The {e.name} is in the robot's hand.", self._failed("open", token)))
        e.is_open = True
        return OK

    def _do_close(self, token: str) -> str:
        e = self._one_close(token, "close", lambda x: x.openable)
        if not e.is_open:
            raise InvalidAction(self._say(f"The {e.name} is already closed.", self._failed("close", token)))
        e.is_open = False
        if e.type == "Fridge":  # cooling: an object left in the closed fridge gets cold
            for c in self._contents(e.name):
                c.cold, c.hot = True, False
        return OK

    def _contents(self, name: str) -> List[Entity]:
        out, stack = [], [name]
        while stack:
            for c in self.scene.children(stack.pop()):
                out.append(c)
                stack.append(c.name)
        return out

    def _do_on(self, token: str) -> str:
        e = self._one_close(token, "turn on", lambda x: x.toggleable)
        if e.is_on:
            raise InvalidAction(self._say(f"The {e.name} is already turned on.", self._failed("turn on", token)))
        if e.type == "Microwave" and e.is_open:
            raise InvalidAction(self._say(f"The {e.name} is open; close it before turning it on.", self._failed("turn on", token)))
        e.is_on = True
        if e.type == "Microwave":  # heating
            for c in self._contents(e.name):
                c.hot, c.cold = True, False
        if e.type == "Faucet":  # cleaning: running water over whatever is in the sinks
            for sink in self.scene.of_type("Sink") + self.scene.of_type("Bathtub"):
                for c in self._contents(sink.name):
                    c.clean = True
        return OK

    def _do_off(self, token: str) -> str:
        e = self._one_close(token, "turn off", lambda x: x.toggleable)
        if not e.is_on:
            raise InvalidAction(self._say(f"The {e.name} is already turned off.", self._failed("turn off", token)))
        e.is_on = False
        return OK

    def _do_slice(self, token: str) -> str:
        ents = self._existing(token, "slice")
        if ents[0].type not in SLICEABLE:
            raise InvalidAction(self._say(f"The {token} is not sliceable.", "Slice action failed"))
        # a knife in hand, as ALFRED's thor_env requires before it sends SliceObject to AI2-THOR
        if self.holding is None or self.ent(self.holding).type not in CUTTERS:
            raise InvalidAction(self._say("The robot must hold a knife to slice.", "Slice action failed"))
        close = [e for e in self._close_candidates(token) if not self.enclosed(e)]
        if not close:
            raise InvalidAction(self._say(f"The {token} is not near the robot; find it first.", f"Cannot find {token} to slice"))
        whole = [e for e in close if not e.sliced]
        e = whole[0] if whole else close[0]
        if e.sliced:
            raise InvalidAction(self._say(f"The {e.name} is already sliced.", "Slice action failed"))
        e.sliced = True
        return OK
