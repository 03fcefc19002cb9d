"""The symbolic EB-ALFRED world: a `Scene`, the robot's state and the dynamics of EmbodiedBench's high-level actions,
with their validity rules and feedback (the episode around it, with goals and limits, is alfred_env.py's)."""

from __future__ import annotations

import copy
import re
import string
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
_SUFFIX = re.compile(r"_\d+$")


def eb_word(token: str) -> str:
    """EB-ALFRED's `natural_word_to_ithor_name` (utils.py 109-119), which every feedback name goes through: an instance
    name with a digit as it is, otherwise `string.capwords` per word (`CounterTop` -> `Countertop`)."""
    if any(c.isdigit() for c in token) or token == "CD":
        return token
    return "".join(string.capwords(w) for w in token.split())


class SymbolicWorld:
    """Scene + agent state + the dynamics of each action. Raises InvalidAction with EB-style reasons.

    protocol "embodiedbench" keeps EmbodiedBench's bookkeeping (thor_connector.py): `put down` goes into the target of
    the last `find`, which every action but put/open forgets, and drops the object when there is none; its feedback
    strings are EmbodiedBench's. "embrl_v0" is embrl's earlier reading (put down falls back to where the robot is)."""

    def __init__(self, scene: Scene, protocol: str = "embrl_v0", put_counts: Optional[Dict[str, int]] = None, scene_id: str = ""):
        if protocol not in PROTOCOLS:
            raise ValueError(f"unknown evaluation protocol '{protocol}' ({' | '.join(PROTOCOLS)})")
        self.scene = scene
        self.eb = protocol == "embodiedbench"
        self.place: Optional[str] = None  # the fixed entity the robot stands at
        self.focus: Optional[str] = None  # the entity it found last (the receptacle `put down` targets)
        self.focus_missing: Optional[str] = None  # EmbodiedBench keeps a `find` target that does not exist, too
        self.holding: Optional[str] = None
        # EmbodiedBench's put_count_dict: put attempts per receptacle. Its ThorConnector lives for a whole subset and
        # never resets it (thor_connector.py 32, 34-38; eb_alfred_evaluator.py 49-55), so the evaluator passes one dict for all of a subset's episodes
        self.put_counts: Dict[str, int] = {} if put_counts is None else put_counts
        self.scene_id = scene_id  # the floor plan: with the instance name, what an AI2-THOR objectId names
        # the types EBAlfEnv maps to objectIds (2+ instances, counted at reset: EBAlfEnv.py 146-212)
        self.multi = set(scene.instance_counts())
        self.cut_pieces = True  # a cut adds its second slice (the expert-plan builder, which names instances, does not)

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
            name = eb_word(token)
            eb = {"find": f"Cannot find {name}. This object may not exist in this scene. Try to explore other instances instead.",
                  "pick up": f"Cannot find {name} to pick up. Find the object before picking up it",
                  "open": f"Cannot find {name} to open. Find the object before opening it"}.get(verb, f"Cannot find {name} to {verb}")
            raise InvalidAction(self._say(f"Cannot {verb} {token}: there is no {token} in the scene.", eb))
        return ents

    def eb_named(self, token: str) -> str:
        """The name EmbodiedBench's find/open/close/put feedback gives: EBAlfEnv turns a multi-instance name into an
        objectId (EBAlfEnv.py 304-307), whose messages then say the type; any other goes through eb_word."""
        kind = _SUFFIX.sub("", token)
        return kind if kind in self.multi else eb_word(token)

    def put_key(self, name: str) -> str:
        """put_count_dict's key: the objectId for a multi-instance type (the floor plan's, so episodes in one floor
        plan share it), else the name as written."""
        kind = _SUFFIX.sub("", name)
        return f"{self.scene_id}|{name}" if kind in self.multi else name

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
                        self.focus = self.focus_missing = None
        raise InvalidAction(f"'{name}' is not an action the robot can perform.")

    def _do_find(self, token: str) -> str:
        if self.eb:
            return self._do_find_eb(token)
        ents = self._existing(token, "find")
        free = [e for e in ents if not self._in_held(e)]
        if not free:
            raise InvalidAction(f"The {token} is in the robot's hand already.")
        target = free[0]
        self.place = self.scene.place_of(target.name)
        self.focus = target.name
        return OK

    def _do_find_eb(self, token: str) -> str:
        # cur_receptacle is set before navigating (thor_connector.py 78-82): a missing object is still put's target
        self.focus, self.focus_missing = None, token
        ents = self._existing(token, "find")
        target = ents[0]  # the bare name's objectId is its first instance, held or not (EBAlfEnv.py 304-307)
        if not self._in_held(target):  # navigating to the object in hand leaves the robot where it is
            self.place = self.scene.place_of(target.name)
        self.focus, self.focus_missing = target.name, None
        return OK

    def _do_pickup(self, token: str) -> str:
        if self.eb:
            return self._do_pickup_eb(token)
        ents = self._existing(token, "pick up")
        if ents[0].type not in PICKABLE:
            raise InvalidAction(f"The {token} cannot be picked up.")
        if self.holding is not None:
            raise InvalidAction(f"The robot is already holding the {self.holding}; put it down before picking up another object.")
        close = self._close_candidates(token)
        if not close:
            raise InvalidAction(f"The {token} is not near the robot; find it first.")
        reachable = [e for e in close if not self.enclosed(e)]
        if not reachable:
            raise InvalidAction(f"The {token} is inside a closed receptacle; open it first.")
        e = reachable[0]
        e.parent = None
        self.holding = e.name
        if self.focus == e.name:
            self.focus = self.place
        return OK

    def _do_pickup_eb(self, token: str) -> str:
        """thor_connector.py `pick` (297-336): the nearest pickable instance, visible ones first; one not visible is
        reported in its receptacle (EBAlfEnv.py 344-365 names it); a visible one fails when the hand is full."""
        name = eb_word(token)
        ents = [e for e in self._resolve(token) if e.type in PICKABLE]
        if not ents:
            raise InvalidAction(f"Cannot find {name} to pick up. Find the object before picking up it")
        held = self.ent(self.holding) if self.holding is not None else None
        visible = [e for e in self._close_candidates(token) if e.type in PICKABLE and not self.enclosed(e)]
        if held is not None and (visible or held.type == ents[0].type):
            raise InvalidAction(f"Robot is currently holding {held.type}")
        if not visible:
            # distance order, with get_obj_id_from_name's penalty for an object in a closed receptacle
            hidden = sorted((e for e in ents if not self._in_held(e)), key=lambda e: (self.enclosed(e), not self.is_close(e.name), e.index))
            if hidden and hidden[0].parent is not None:
                raise InvalidAction(f"{name} is not visible because it is in {hidden[0].parent}. Go there to pick the object instead.")
            raise InvalidAction("Robot is not holding any object")  # PickupObject failed with an empty hand
        e = visible[0]
        e.parent = None
        self.holding = e.name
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
        """thor_connector.py 91-108 and `put` (338-426): every put on the found receptacle counts; PutObject (with
        forceAction, so distance is no condition) tries the found instance, then the nearest other instance of its
        type; from the count's third, a failed put drops the object."""
        if self.focus is None and self.focus_missing is None:  # nothing found since the last other action: a drop
            return self._do_drop()
        key = self.focus_missing or self.put_key(self.focus)
        self.put_counts[key] = self.put_counts.get(key, 0) + 1
        tries: List[Entity] = []
        if self.focus is not None:
            found = self.ent(self.focus)
            others = [e for e in self.scene.of_type(found.type) if e.name != found.name and not self._in_held(e)]
            # no distances here: the other instance where the robot stands, else the lowest-numbered one
            others.sort(key=lambda e: (not self.is_close(e.name), e.index))
            tries = [found] + others[:1]
        for target in tries:
            if target.is_receptacle and not self._in_held(target) and not (target.openable and not target.is_open):
                self.ent(self.holding).parent = target.name
                self.holding = None
                return OK
        # the last lookup of the loop finds no further receptacle: this wording, with the name put() was given
        msg = (f"Putting the object on {self.eb_named(self.focus_missing or self.focus)} failed. First check whether the "
               "receptacle is open or not. Also try other instances of the receptacle")
        if self.put_counts[key] >= 3:
            self._do_drop()
            msg += ". The robot dropped the object instead."
        raise InvalidAction(msg)

    def _do_drop(self) -> str:
        if self.holding is None:  # DropHandObject fails with an empty hand (thor_connector.py 428-444)
            raise InvalidAction(self._say("The robot is not holding any object.", "Robot is not holding any object"))
        floor = self.scene.ensure("Floor", fixed=True)
        self.ent(self.holding).parent = floor.name
        self.holding = None
        return OK

    def _eb_target(self, token: str, what: str, toggles: bool = False):
        """The instance open/close/turn on/off/slice act on (get_obj_id_from_name: the nearest, any distance) and
        whether the robot is near enough for AI2-THOR's action to succeed; 'Cannot find' only when there is none."""
        ents = [e for e in self._resolve(token) if e.toggleable or not toggles]
        name = self.eb_named(token) if what in ("open", "close") else eb_word(token)
        if not ents:
            raise InvalidAction(f"Cannot find {name} to open. Find the object before opening it" if what == "open"
                                else f"Cannot find {name} to {what}")
        names = {e.name for e in ents}
        close = [e for e in self._close_candidates(token) if e.name in names and not self._in_held(e)]
        return (close[0] if close else ents[0]), bool(close), name

    def _one_close(self, token: str, what: str, pred) -> Entity:
        ents = self._existing(token, what)
        if not pred(ents[0]):
            past = {"open": "opened", "close": "closed", "turn on": "turned on", "turn off": "turned off"}[what]
            raise InvalidAction(f"The {token} cannot be {past}.")
        close = self._close_candidates(token)
        if not close:
            raise InvalidAction(f"The robot is not near the {token}; find it first.")
        return close[0]

    def _do_open(self, token: str) -> str:
        if self.eb:  # thor_connector.py `open` (446-494)
            e, near, name = self._eb_target(token, "open")
            if e.openable and e.is_open:
                raise InvalidAction(f"Open action failed. The {name} is already open")
            if not (e.openable and near):
                raise InvalidAction("Open action failed.")
            e.is_open = True
            return OK
        e = self._one_close(token, "open", lambda x: x.openable)
        if e.is_open:
            raise InvalidAction(f"The {e.name} is already open.")
        if self._in_held(e):
            raise InvalidAction(f"The {e.name} is in the robot's hand.")
        e.is_open = True
        return OK

    def _do_close(self, token: str) -> str:
        if self.eb:  # thor_connector.py `close` (496-521)
            e, near, name = self._eb_target(token, "close")
            if e.openable and not e.is_open:
                raise InvalidAction(f"Close action failed. The {name} is already closed")
            if not (e.openable and near):
                raise InvalidAction("Close action failed")
        else:
            e = self._one_close(token, "close", lambda x: x.openable)
            if not e.is_open:
                raise InvalidAction(f"The {e.name} is already closed.")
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
        if self.eb:  # thor_connector.py `toggleon` (523-541): only toggleable instances are looked up
            e, near, _ = self._eb_target(token, "turn on", toggles=True)
            if e.is_on or not near or (e.type == "Microwave" and e.is_open):
                raise InvalidAction("Turn on action failed")
        else:
            e = self._one_close(token, "turn on", lambda x: x.toggleable)
            if e.is_on:
                raise InvalidAction(f"The {e.name} is already turned on.")
            if e.type == "Microwave" and e.is_open:
                raise InvalidAction(f"The {e.name} is open; close it before turning it on.")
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
        if self.eb:  # thor_connector.py `toggleoff` (543-558)
            e, near, _ = self._eb_target(token, "turn off", toggles=True)
            if not e.is_on or not near:
                raise InvalidAction("Turn off action failed")
        else:
            e = self._one_close(token, "turn off", lambda x: x.toggleable)
            if not e.is_on:
                raise InvalidAction(f"The {e.name} is already turned off.")
        e.is_on = False
        return OK

    def _do_slice_eb(self, token: str) -> str:
        """thor_connector.py `slice` (560-575) sends SliceObject straight to AI2-THOR (ThorEnv.step, not ALFRED's
        to_thor_api_exec with its knife check): no knife needed. AI2-THOR replaces the object by its slices, each a
        pickable object that goal conditions count (tasks.py 222-231)."""
        if not self._resolve(token):
            raise InvalidAction(f"Cannot find {eb_word(token)} to slice")
        close = [e for e in self._close_candidates(token) if not self.enclosed(e) and not self._in_held(e)]
        whole = [e for e in close if not e.sliced]
        if not whole or whole[0].type not in SLICEABLE:
            raise InvalidAction("Slice action failed")
        e = whole[0]
        e.sliced = True
        if not self.cut_pieces:
            return OK
        piece = copy.copy(e)  # a second slice where the first lies, with the same states (hot, cold, clean)
        piece.name = piece.key = f"{e.name}|slice2"
        self.scene.entities[piece.name] = piece
        self.scene.order.insert(self.scene.order.index(e.name) + 1, piece.name)
        return OK

    def _do_slice(self, token: str) -> str:
        if self.eb:
            return self._do_slice_eb(token)
        ents = self._existing(token, "slice")
        if ents[0].type not in SLICEABLE:
            raise InvalidAction(f"The {token} is not sliceable.")
        # embrl_v0 keeps ALFRED's own rule (thor_env.py's to_thor_api_exec): a knife in hand
        if self.holding is None or self.ent(self.holding).type not in CUTTERS:
            raise InvalidAction("The robot must hold a knife to slice.")
        close = [e for e in self._close_candidates(token) if not self.enclosed(e)]
        if not close:
            raise InvalidAction(f"The {token} is not near the robot; find it first.")
        whole = [e for e in close if not e.sliced]
        e = whole[0] if whole else close[0]
        if e.sliced:
            raise InvalidAction(f"The {e.name} is already sliced.")
        e.sliced = True
        return OK
