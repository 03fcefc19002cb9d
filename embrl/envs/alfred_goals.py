"""ALFRED's goal conditions as EB-ALFRED scores them (ALFRED's tasks.py `goal_conditions_met`, which EmbodiedBench
calls for task_progress): per task type a fixed number of conditions, object types matched by substring of the
type name (`Pen` matches `Pencil`, `Knife` matches `ButterKnife`), a sliced target counting only slices."""

from __future__ import annotations

from typing import TYPE_CHECKING, List, Optional, Tuple

from embrl.envs.scene import Entity

if TYPE_CHECKING:
    from embrl.envs.alfred_world import Goal, SymbolicWorld

_STATE = {"pick_clean_then_place_in_recep": "clean", "pick_heat_then_place_in_recep": "hot", "pick_cool_then_place_in_recep": "cold"}


def _matching(world: "SymbolicWorld", target: str, pred=lambda e: True) -> List[Entity]:
    if not target:
        return []
    return [e for e in world.scene.entities.values() if target in e.type and pred(e)]


def _parent(world: "SymbolicWorld", e: Entity) -> Optional[Entity]:
    return world.scene.entities.get(e.parent) if e.parent else None


def alfred_goal_conditions(world: "SymbolicWorld", goal: "Goal") -> Tuple[int, int]:
    """(satisfied, total) under ALFRED's rules; success is satisfied == total."""
    objs = _matching(world, goal.object_target, lambda e: not goal.sliced or e.sliced)
    parents = {e.name for e in _matching(world, goal.parent_target, lambda e: e.is_receptacle)}
    in_parent = [o for o in objs if o.parent in parents]
    t = goal.task_type
    s, total = 0, 0
    if goal.sliced and t != "pick_two_obj_and_place":
        total += 1
        s += bool(objs)
    if t == "pick_and_place_simple":
        total += 1
        s += bool(in_parent)
    elif t in _STATE:
        done = [o for o in objs if getattr(o, _STATE[t])]
        total += 3
        s += bool(in_parent) + bool(done) + any(getattr(o, _STATE[t]) for o in in_parent)
    elif t == "pick_and_place_with_movable_recep":
        movables = {e.name for e in _matching(world, goal.mrecep_target)}
        obj_in_m = [o for o in objs if o.parent in movables]
        m_in_place = {m for m in movables if world.ent(m).parent in parents}
        total += 3
        s += bool(obj_in_m) + bool(m_in_place) + any(o.parent in m_in_place for o in obj_in_m)
    elif t == "pick_two_obj_and_place":
        total += 2
        if goal.sliced:  # min(slices, 2) of 2 (tasks.py 222-224): a cut object is two slices in the symbolic world
            total += 2
            s += min(len(objs), 2)
        per_recep = [sum(1 for o in objs if o.parent == r) for r in parents]
        s += min(max(per_recep, default=0), 2)
    elif t == "look_at_obj_in_light":
        total += 2
        s += any(o.name == world.holding for o in objs)
        # ALFRED asks for a toggled light that is visible: one where the robot stands
        s += any(x.is_on and world.place is not None and world.scene.place_of(x.name) == world.place
                 for x in _matching(world, goal.toggle_target))
    else:
        raise ValueError(f"unknown ALFRED task type '{t}'")
    return s, total
