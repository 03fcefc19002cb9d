"""A symbolic EB-Habitat: the ReplicaCAD apartment's receptacles, movable objects by category, the held object,
the fridge and kitchen-counter drawers that open, EB-Habitat's five skills with the validity rules of its PDDL
domain (pddl_domain_replica_cad.yaml) and the feedback wording of EBHabEnv, and goal predicates for progress
and success. The episode around it is habitat_env.py's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple


@dataclass(frozen=True)
class Receptacle:
    key: str
    action_name: str  # the receptacle's name in EB-Habitat's action list
    handle: str  # its ReplicaCAD receptacle handle (what instructions.yaml and dataset.yaml name)
    articulated: Optional[str] = None  # the door/drawer it lies behind (a container), None for open air


RECEPTACLES: Dict[str, Receptacle] = {r.key: r for r in [
    Receptacle("chair", "chair 1", "receptacle_aabb_Chr1_Top1_frl_apartment_chair_01"),
    Receptacle("table_1", "table 1", "receptacle_aabb_Tbl1_Top1_frl_apartment_table_01"),
    Receptacle("table_2", "table 2", "receptacle_aabb_Tbl2_Top1_frl_apartment_table_02"),
    Receptacle("tv_stand", "TV stand", "receptacle_aabb_TvStnd1_Top1_frl_apartment_tvstand"),
    Receptacle("sink", "sink in the kitchen", "receptacle_aabb_sink_kitchen_counter"),
    Receptacle("right_counter", "right counter in the kitchen", "receptacle_aabb_counter_right_kitchen_counter"),
    Receptacle("left_counter", "left counter in the kitchen", "receptacle_aabb_counter_left_kitchen_counter"),
    Receptacle("sofa", "sofa", "receptacle_aabb_Sofa_frl_apartment_sofa"),
    Receptacle("fridge", "refrigerator", "receptacle_aabb_middle_topfrl_apartment_refrigerator", "refrigerator"),
    Receptacle("left_drawer", "left drawer of the kitchen counter",
               "receptacle_aabb_drawer_left_top_frl_apartment_kitchen_counter", "cabinet 7"),
    Receptacle("right_drawer", "right drawer of the kitchen counter",
               "receptacle_aabb_drawer_right_top_frl_apartment_kitchen_counter", "cabinet 5"),
]}
BY_HANDLE = {r.handle: r.key for r in RECEPTACLES.values()}
BY_ACTION_NAME = {r.action_name.lower(): r.key for r in RECEPTACLES.values()}

# The articulated parts and the PDDL constants (push points) that name them; the drawers cabinet 6 and 4 hold no
# receptacle of the task (dataset.yaml comments the middle drawer out) but open and close all the same.
ARTICULATED = {"refrigerator": "fridge_push_point", "cabinet 7": "cab_push_point_7", "cabinet 6": "cab_push_point_6",
               "cabinet 5": "cab_push_point_5", "cabinet 4": "cab_push_point_4"}
BY_MARKER = {v: k for k, v in ARTICULATED.items()}

# Navigation targets that are not receptacles: the fridge's push point and the drawers' handles.
MARKER_NAV = {"refrigerator push point": "refrigerator", "cabinet 7": "cabinet 7", "cabinet 6": "cabinet 6",
              "cabinet 5": "cabinet 5", "cabinet 4": "cabinet 4"}


def nav_targets() -> List[str]:
    return [r.action_name for r in RECEPTACLES.values()] + list(MARKER_NAV)


def _near(location: Optional[str]) -> Tuple[set, set]:
    """(receptacle keys, articulated parts) within reach of a navigation target. A door or drawer is reached from
    its push point and from the receptacle behind it, as both lie within robot_at's 2 m of each other."""
    if location is None:
        return set(), set()
    low = location.lower()
    arts = set()
    if low in MARKER_NAV:
        arts.add(MARKER_NAV[low])
    receps = set()
    if low in BY_ACTION_NAME:
        receps.add(BY_ACTION_NAME[low])
        art = RECEPTACLES[BY_ACTION_NAME[low]].articulated
        if art:
            arts.add(art)
    for r in RECEPTACLES.values():
        if r.articulated and r.articulated in arts:
            receps.add(r.key)
    return receps, arts


@dataclass
class HabitatScene:
    """Where each movable object lies (category -> receptacle key; one instance per category, as
    instructions.yaml's max_per_obj_count: 1) and which doors and drawers are open."""

    scene_id: str
    objects: Dict[str, str]
    open_parts: Dict[str, bool] = field(default_factory=dict)

    def __post_init__(self):
        for obj, recep in self.objects.items():
            if recep not in RECEPTACLES:
                raise ValueError(f"scene {self.scene_id}: object '{obj}' lies on unknown receptacle '{recep}'")
        for part in self.open_parts:
            if part not in ARTICULATED:
                raise ValueError(f"scene {self.scene_id}: unknown door/drawer '{part}' (one of {', '.join(ARTICULATED)})")
        for part in ARTICULATED:
            self.open_parts.setdefault(part, False)


class InvalidAction(Exception):
    pass


# EBHabEnv's reasons for an invalid action (SOURCE.md); the last two are embrl's own, for rules EB states in its
# prompt but reports with no reason of its own.
CANNOT_PICK_HOLDING = "Robot cannot pick any object when holding something. Please place the object before picking something."
CANNOT_PICK_FAR = "Robot cannot pick any object that is not near the robot. Navigate to other place to find the object."
CANNOT_PLACE_FAR = "Robot cannot place any object that is not near the robot. Navigate to other place to find the object."
CANNOT_PLACE_EMPTY = "Robot cannot place any object when not holding something. Please pick the object before place it."
CANNOT_OPEN = "Check whether the receptacle is already open or the robot is not near the receptacle."
CANNOT_CLOSE = "Check whether the receptacle is already closed or the robot is not near the receptacle."
CANNOT_PICK_CLOSED = "Robot cannot pick any object inside a closed receptacle. Open the receptacle first."
CANNOT_PLACE_CLOSED = "Robot cannot place any object into a closed receptacle. Open the receptacle first."


class HabitatWorld:
    """Scene + robot state + the dynamics of the five skills. Raises InvalidAction with EB-Habitat's reasons.

    protocol "embodiedbench" follows pddl_domain_replica_cad.yaml: `pick` is refused only for an object in a closed
    *cabinet* (its NAND over cab_type; the fridge is fridge_type, so picking from a closed fridge is valid), `place`
    has no closed-container condition, and a navigation's feedback carries no held object (EBHabEnv.py 219-241).
    "embrl_v0" is embrl's earlier reading (no pick or place through a closed door, navigation reports what is held)."""

    def __init__(self, scene: HabitatScene, protocol: str = "embrl_v0"):
        if protocol not in ("embodiedbench", "embrl_v0"):
            raise ValueError(f"unknown evaluation protocol '{protocol}' (embodiedbench | embrl_v0)")
        self.scene = scene
        self.eb = protocol == "embodiedbench"
        self.location: Optional[str] = None  # the navigation target the robot stands at (action-list name)
        self.holding: Optional[str] = None

    def near(self) -> Tuple[set, set]:
        return _near(self.location)

    def is_closed_in(self, recep_key: str) -> bool:
        art = RECEPTACLES[recep_key].articulated
        return art is not None and not self.scene.open_parts[art]

    def held_suffix(self) -> str:
        return f" and you are holding {self.holding}." if self.holding else " and you are holding nothing."

    def act(self, name: str) -> str:
        low = " ".join(name.strip().split()).lower()
        for prefix, fn in (("navigate to the ", self._nav), ("pick up the ", self._pick), ("place at the ", self._place),
                           ("open the ", self._open), ("close the ", self._close)):
            if low.startswith(prefix):
                return fn(low[len(prefix):])
        raise InvalidAction(f"'{name}' is not an action the robot can perform.")

    def _nav(self, target: str) -> str:
        names = {n.lower(): n for n in nav_targets()}
        if target not in names:
            raise InvalidAction(f"There is no {target} in the scene.")
        self.location = names[target]
        return "Last action executed successfully." if self.eb else "Last action executed successfully" + self.held_suffix()

    def _pick(self, category: str) -> str:
        if self.holding is not None:
            raise InvalidAction(CANNOT_PICK_HOLDING)
        receps, _ = self.near()
        where = self.scene.objects.get(category)
        if where is None or where not in receps:
            raise InvalidAction(CANNOT_PICK_FAR)
        if self.is_closed_in(where) and not (self.eb and RECEPTACLES[where].articulated == "refrigerator"):
            raise InvalidAction(CANNOT_PICK_CLOSED)
        del self.scene.objects[category]
        self.holding = category
        return "Last action executed successfully" + self.held_suffix()

    def _place(self, recep_name: str) -> str:
        if self.holding is None:
            raise InvalidAction(CANNOT_PLACE_EMPTY)
        key = BY_ACTION_NAME.get(recep_name)
        receps, _ = self.near()
        if key is None or key not in receps:
            raise InvalidAction(CANNOT_PLACE_FAR)
        if self.is_closed_in(key) and not self.eb:
            raise InvalidAction(CANNOT_PLACE_CLOSED)
        self.scene.objects[self.holding] = key
        self.holding = None
        return "Last action executed successfully" + self.held_suffix()

    def _articulate(self, part: str, want_open: bool) -> str:
        _, arts = self.near()
        if part not in ARTICULATED or part not in arts or self.scene.open_parts[part] == want_open:
            raise InvalidAction(CANNOT_OPEN if want_open else CANNOT_CLOSE)
        self.scene.open_parts[part] = want_open
        return f"Last action executed successfully and now {part} is {'open' if want_open else 'closed'}."

    def _open(self, part: str) -> str:
        return self._articulate(part, True)

    def _close(self, part: str) -> str:
        return self._articulate(part, False)


# ------------------------------------------------------------------------------------------------- goals

PREDICATES = ("on_top", "inside", "not_holding", "holding", "robot_at", "robot_at_obj",
              "opened_fridge", "closed_fridge", "opened_cab", "closed_cab")


@dataclass(frozen=True)
class Condition:
    """One grounded goal predicate: `on_top(apple, table_1)`, `not_holding()`, `opened_fridge(refrigerator)`..."""

    pred: str
    args: Tuple[str, ...] = ()

    def __post_init__(self):
        if self.pred not in PREDICATES:
            raise ValueError(f"unknown goal predicate '{self.pred}' (one of {', '.join(PREDICATES)})")

    def __str__(self) -> str:
        return f"{self.pred}({', '.join(self.args)})"


def holds(world: HabitatWorld, c: Condition) -> bool:
    objs = world.scene.objects
    if c.pred in ("on_top", "inside"):
        return objs.get(c.args[0]) == c.args[1]
    if c.pred == "not_holding":
        return world.holding is None
    if c.pred == "holding":
        return world.holding == c.args[0]
    if c.pred == "robot_at":
        receps, arts = world.near()
        return c.args[0] in receps or c.args[0] in arts
    if c.pred == "robot_at_obj":
        return objs.get(c.args[0]) in world.near()[0]
    if c.pred in ("opened_fridge", "opened_cab"):
        return world.scene.open_parts[c.args[0]]
    return not world.scene.open_parts[c.args[0]]  # closed_fridge / closed_cab


# ------------------------------------------------------------------------------------------------- progress


def core_predicates(world: HabitatWorld, relevant: set) -> frozenset:
    """The predicates EmbodiedBench's dataset validator tracks (dataset_validator.py 190-248 `_get_preds` with its core
    predicates): holding / not_holding, on_top (relevant objects) and inside (its `in`), robot_at the receptacles in
    reach and robot_at_obj the relevant objects in reach, and, only when a door or drawer is among the relevant
    entities, robot_at those and their opened/closed states."""
    arts_relevant = any(x in ARTICULATED for x in relevant)
    out = {Condition("holding", (world.holding,)) if world.holding else Condition("not_holding")}
    for obj, recep in world.scene.objects.items():
        if RECEPTACLES[recep].articulated:
            out.add(Condition("inside", (obj, recep)))
        elif obj in relevant:
            out.add(Condition("on_top", (obj, recep)))
    receps, arts = world.near()
    out |= {Condition("robot_at", (r,)) for r in receps}
    out |= {Condition("robot_at_obj", (o,)) for o, r in world.scene.objects.items() if o in relevant and r in receps}
    if arts_relevant:
        out |= {Condition("robot_at", (a,)) for a in arts}
        for part, is_open in world.scene.open_parts.items():
            kind = "fridge" if part == "refrigerator" else "cab"
            out.add(Condition(f"{'opened' if is_open else 'closed'}_{kind}", (part,)))
    return frozenset(out)


def expert_subgoals(scene: HabitatScene, expert_actions: List[str], relevant: set) -> List[frozenset]:
    """dataset_validator.py 409-470 `_compute_subgoals_from_sol`: after each expert action, the tracked predicates
    that hold now and did not at the start; each non-empty set is one subgoal (measures.py 77-100 counts the share of
    them ever reached)."""
    world = HabitatWorld(copy.deepcopy(scene), "embodiedbench")
    start = core_predicates(world, relevant)
    out = []
    for a in expert_actions:
        world.act(a)
        new = core_predicates(world, relevant) - start
        if new:
            out.append(new)
    return out
