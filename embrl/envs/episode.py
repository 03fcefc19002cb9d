"""Building an episode from an ALFRED record: the scene with the plan's objects placed where its expert finds
them, the goal from pddl_params, and the expert plan translated to EB-ALFRED actions (in EB-ALFRED's own
style: find, open, put down, close, turn on/off the microwave or faucet...)."""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

from PIL import Image

from embrl.actions import eb_alfred_objects
from embrl.envs.alfred_env import AlfredEnv
from embrl.envs.alfred_world import Goal, InvalidAction, SymbolicWorld
from embrl.envs.limits import MAX_ENV_STEPS, MAX_INVALID_ACTIONS
from embrl.envs.render import render_world
from embrl.envs.scene import FIXED_EXTRA, ROOM_RECEPTACLES, Entity, Scene, eb_name, room_of, stable_choice

_O = eb_alfred_objects()
PICKABLE = set(_O["pick_up"])
FINDABLE = set(_O["find"])
SURFACES = ["CounterTop", "DiningTable", "Desk", "SideTable", "Dresser", "CoffeeTable", "Shelf", "Bed", "Sofa", "Toilet"]


class ExpertError(ValueError):
    pass


EXPERT_FINDS = ("receptacle", "object")
# the ALFRED steps that act on an object, not on the receptacle the GotoLocation before them went to
_OBJECT_STEPS = ("PickupObject", "SliceObject")


@dataclass
class Episode:
    uid: str
    task_type: str
    instruction: str
    scene: Scene
    goal: Goal
    expert_actions: List[str]
    step_spans: List[Tuple[int, int]] = field(default_factory=list)  # ALFRED high step -> [start, end) of expert_actions

    protocol: str = "embrl_v0"
    scene_id: str = ""  # ALFRED's floor plan number

    def make_env(self, max_steps: int = MAX_ENV_STEPS, max_invalid: int = MAX_INVALID_ACTIONS, render: bool = True,
                 put_counts: Optional[Dict[str, int]] = None) -> AlfredEnv:
        """put_counts: one dict for episodes that share EmbodiedBench's put-down counter (a subset's); None: this
        episode's own."""
        return AlfredEnv(self.scene, self.goal, self.instruction, max_steps, max_invalid, render, self.protocol, put_counts, self.scene_id)


class _Builder:
    def __init__(self, rec: dict, protocol: str = "embrl_v0", numbering: Optional[Dict[str, List[int]]] = None,
                 expert_find: str = "receptacle"):
        self.rec = rec
        self.protocol = protocol
        if expert_find not in EXPERT_FINDS:
            raise ValueError(f"'data.expert_find' is '{expert_find}'; expected one of {', '.join(EXPERT_FINDS)}")
        # object: the plan finds what it picks up or slices by that object's own name, as EmbodiedBench's examples
        # do, instead of first going to ALFRED's location for it (a receptacle the instruction rarely names)
        self.find_objects = expert_find == "object"
        self.scene = Scene(numbering=dict(numbering or {}))
        self.world = SymbolicWorld(self.scene, protocol)
        self.world.cut_pieces = False  # its plan names the instances it acts on; the episode's world has the slices
        self.careful = False  # find every instance before taking it (a retry when the plain plan fails)
        self.allocated: Dict[str, int] = {}  # type -> instances handed to the plan
        self.current: Dict[str, str] = {}  # type -> the instance the plan is working with
        self.initial_parent: Dict[str, Optional[str]] = {}
        self.actions: List[str] = []
        self.last_loc: Optional[Entity] = None
        self.preload: Dict[str, str] = {}
        p = rec.get("pddl_params", {})
        if rec.get("task_type") == "pick_and_place_with_movable_recep" and p.get("mrecep_target"):
            fills = [s for s in rec.get("high_pddl", []) if s.get("discrete_action", {}).get("action") == "PutObject"
                     and eb_name((s["discrete_action"].get("args") or ["", ""])[-1]) == eb_name(p["mrecep_target"])]
            if not fills:
                self.preload = {"container": eb_name(p["mrecep_target"]), "object": eb_name(p["object_target"])}

    # -------------------------------------------------------------- scene
    def fixed(self, t: str) -> Entity:
        return self.scene.ensure(t, fixed=True)

    def default_surface(self) -> Entity:
        for t in SURFACES:
            e = self.scene.first(t)
            if e is not None and e.fixed:
                return e
        return self.fixed("CounterTop")

    def allocate(self, t: str, at: Optional[Entity]) -> Entity:
        n = self.allocated.get(t, 0) + 1
        existing = self.scene.of_type(t)
        e = existing[n - 1] if len(existing) >= n else self.scene.add(t, fixed=False)
        self.allocated[t] = n
        parent = at if (at is not None and at.is_receptacle and at.name != e.name) else self.default_surface()
        e.parent = parent.name
        self.initial_parent[e.name] = e.parent
        self.current[t] = e.name
        if t == self.preload.get("container"):
            # the plan carries the container without ever filling it: ALFRED's scene had the object inside
            inner = self.allocate(self.preload.pop("object"), e)
            self.preload.clear()
            self.current[inner.type] = inner.name
        return e

    # -------------------------------------------------------------- expert
    def emit(self, action: str) -> None:
        try:
            self.world.act(action)
        except InvalidAction as err:
            raise ExpertError(f"expert action '{action}' is invalid: {err}") from err
        self.actions.append(action)

    def ensure_close(self, e: Entity) -> None:
        if not self.world.is_close(e.name) or (e.parent and self.world.enclosed(e) and not self.world.is_close(e.parent)):
            self.emit(f"find a {e.name}")

    def ensure_focus(self, e: Entity) -> None:
        if self.world.focus != e.name or not self.world.is_close(e.name):
            self.emit(f"find a {e.name}")

    def held(self, what: str) -> Entity:
        if self.world.holding is None:
            raise ExpertError(f"{what}: the expert holds nothing")
        return self.world.ent(self.world.holding)

    def open_if_closed(self, e: Entity) -> bool:
        if e.openable and not e.is_open:
            self.emit(f"open the {e.name}")
            return True
        return False

    def closed_ancestor(self, e: Entity) -> Entity:
        cur = e
        while cur.parent is not None:
            cur = self.world.ent(cur.parent)
            if cur.openable and not cur.is_open:
                return cur
        raise ExpertError(f"{e.name} is not enclosed")

    def pick_instance(self, inst: Entity) -> None:
        """`pick up the <Type>` (EB-ALFRED has no per-instance pick-up): make sure the wanted instance is the one
        the robot would take, by finding it when another instance of the type is also within reach."""
        cands = [e for e in self.world._close_candidates(inst.type) if not self.world.enclosed(e)]
        if not cands or cands[0].name != inst.name or self._may_meet_another(inst):
            self.emit(f"find a {inst.name}")
        self.emit(f"pick up the {inst.type}")
        if self.world.holding != inst.name:
            raise ExpertError(f"picked {self.world.holding} instead of {inst.name}")

    def _may_meet_another(self, inst: Entity) -> bool:
        """Under shuffled numbering an instance the plan allocates later may start beside this one with a lower
        number, and `pick up the X` would take it: find this one first (the found one is the nearest)."""
        return self.careful and self.world.focus != inst.name and len(self.scene.of_type(inst.type)) > 1

    def pickup(self, t: str) -> None:
        cur = self.current.get(t)
        inst = self.world.ent(cur) if cur and self.world.ent(cur).parent is not None and (self.world.ent(cur).sliced or not self._placed_by_plan(cur)) else None
        if inst is None:
            inst = self.allocate(t, self.last_loc)
        if inst.parent is not None and self.world.enclosed(inst):
            parent = self.closed_ancestor(inst)
            self.ensure_close(parent)
            opened = self.open_if_closed(parent)
            self.pick_instance(inst)
            if opened:
                self.emit(f"close the {parent.name}")
        else:
            self.ensure_close(inst)
            self.pick_instance(inst)
        self.current[t] = inst.name

    def _placed_by_plan(self, name: str) -> bool:
        """An instance the plan already put at a goal-like spot (not to be picked as 'new')."""
        return name in self._put_done

    def put(self, r: str) -> None:
        held = self.held("PutObject")
        if r in PICKABLE:  # a movable receptacle (Pan, Plate, Box...)
            cur = self.current.get(r)
            target = self.world.ent(cur) if cur else self.allocate(r, self.last_loc)
        else:
            target = self.fixed(r)
        self.ensure_focus(target)
        opened = self.open_if_closed(target)
        self.emit("put down the object in hand")
        if opened:
            self.emit(f"close the {target.name}")
        self._put_done.add(held.name)

    def appliance(self, t: str) -> Entity:
        e = self.fixed(t)
        if self.world.eb:  # put down goes where the last find went
            self.ensure_focus(e)
        else:
            self.ensure_close(e)
        return e

    def run(self) -> Tuple[List[str], List[Tuple[int, int]]]:
        self._put_done = set()
        spans = []
        steps = self.rec["high_pddl"]
        for i, step in enumerate(steps):
            start = len(self.actions)
            da = step.get("discrete_action", {})
            verb, args = da.get("action"), [a for a in da.get("args", [])]
            if verb == "NoOp":
                break
            arg = eb_name(args[0]) if args and args[0] else None
            if verb == "GotoLocation":
                loc = arg
                if loc in PICKABLE:
                    self.last_loc = None
                else:
                    ent = self.fixed(loc)
                    self.last_loc = ent
                    nxt = steps[i + 1].get("discrete_action", {}).get("action") if i + 1 < len(steps) else None
                    if loc in FINDABLE and not (self.find_objects and nxt in _OBJECT_STEPS):
                        self.emit(f"find a {ent.name}")
            elif verb == "PickupObject":
                self.pickup(arg)
            elif verb == "PutObject":
                self.put(eb_name(args[1]))
            elif verb == "ToggleObject":
                lamp = self.fixed(arg)
                self.ensure_close(lamp)
                self.emit(f"turn on the {lamp.name}")
            elif verb == "HeatObject":
                obj = self.held("HeatObject")
                mw = self.appliance("Microwave")
                self.open_if_closed(mw)
                self.emit("put down the object in hand")
                self.emit(f"close the {mw.name}")
                self.emit(f"turn on the {mw.name}")
                self.emit(f"turn off the {mw.name}")
                self.emit(f"open the {mw.name}")
                self.pick_instance(obj)
                self.emit(f"close the {mw.name}")
            elif verb == "CoolObject":
                obj = self.held("CoolObject")
                fr = self.appliance("Fridge")
                self.open_if_closed(fr)
                self.emit("put down the object in hand")
                self.emit(f"close the {fr.name}")
                self.emit(f"open the {fr.name}")
                self.pick_instance(obj)
                self.emit(f"close the {fr.name}")
            elif verb == "CleanObject":
                obj = self.held("CleanObject")
                sink = self.fixed("Sink")
                self.ensure_focus(sink)
                self.emit("put down the object in hand")
                faucet = self.fixed("Faucet")
                self.emit(f"find a {faucet.name}")
                self.emit(f"turn on the {faucet.name}")
                self.emit(f"turn off the {faucet.name}")
                self.emit(f"find a {obj.name}")
                self.pick_instance(obj)
            elif verb == "SliceObject":
                cur = self.current.get(arg)
                reuse = cur and self.world.ent(cur).parent is not None and not self.world.ent(cur).sliced
                inst = self.world.ent(cur) if reuse else self.allocate(arg, self.last_loc)
                if self.world.enclosed(inst):
                    p = self.closed_ancestor(inst)
                    self.ensure_close(p)
                    self.open_if_closed(p)
                self.ensure_close(inst)
                cands = [e for e in self.world._close_candidates(arg) if not self.world.enclosed(e)]
                if cands and cands[0].name != inst.name or self._may_meet_another(inst):
                    self.emit(f"find a {inst.name}")
                self.emit(f"slice the {arg}")
                self.current[arg] = inst.name
            else:
                raise ExpertError(f"unknown ALFRED verb '{verb}' at high_pddl[{i}]")
            spans.append((start, len(self.actions)))
        return self.actions, spans


def _prepare_scene(b: _Builder, rec: dict) -> None:
    """Fixed entities the plan and goal need, then the scene's movable objects (placed later)."""
    p = rec.get("pddl_params", {})
    scene = rec.get("scene", {}) or {}
    need = set()
    for step in rec.get("high_pddl", []):
        da = step.get("discrete_action", {})
        for a in da.get("args", []) or []:
            if a:
                t = eb_name(a)
                if t not in PICKABLE:
                    need.add(t)
        if da.get("action") == "HeatObject":
            need.add("Microwave")
        if da.get("action") == "CoolObject":
            need.add("Fridge")
        if da.get("action") == "CleanObject":
            need |= {"Sink", "Faucet"}
    for key in ("parent_target", "toggle_target"):
        if p.get(key):
            t = eb_name(p[key])
            if t not in PICKABLE:
                need.add(t)
    for tog in scene.get("object_toggles", []) or []:
        need.add(eb_name(tog.get("objectType", "")))
    need |= set(ROOM_RECEPTACLES[room_of(scene.get("scene_num"))])
    if "Sink" in need:
        need.add("Faucet")
    for t in sorted(need):
        if t:
            b.fixed(t)
    for t, n in sorted((scene.get("objects") or {}).items()):
        for _ in range(int(n)):
            b.scene.add(eb_name(t), fixed=False)


def _place_distractors(b: _Builder, uid: str, goal: Goal) -> None:
    fixed = [e.name for e in b.scene.entities.values() if e.fixed and e.is_receptacle and e.type not in FIXED_EXTRA]
    open_spots = [n for n in fixed if not b.scene.entities[n].openable] or fixed
    for name in list(b.scene.order):
        e = b.scene.entities[name]
        if e.fixed or name in b.initial_parent:
            continue
        # keyed on the creation name, so that renumbering instances moves no distractor
        spots = fixed if stable_choice(uid + e.key + "o", ["a", "b", "c"]) == "a" else open_spots
        if b.world.eb and _goal_typed(e.type, goal):
            # a target-type distractor already in the goal receptacle would hand out progress (or success) for free
            spots = [n for n in spots if not (goal.parent_target and goal.parent_target in b.scene.entities[n].type)] or spots
        e.parent = stable_choice(uid + e.key, spots)
        b.initial_parent[name] = e.parent


def _goal_typed(t: str, goal: Goal) -> bool:
    """Counts toward a goal condition under ALFRED's substring match (Pen -> Pencil)."""
    return any(x and x in t for x in (goal.object_target, goal.mrecep_target))


def _reset_states(b: _Builder) -> None:
    for name in [n for n in b.scene.order if "|slice" in n]:  # the slices the expert's cut made (embodiedbench)
        b.scene.entities.pop(name)
        b.scene.order.remove(name)
    for name, e in b.scene.entities.items():
        e.is_open = e.is_on = e.sliced = e.clean = e.hot = e.cold = False
        e.parent = b.initial_parent.get(name) if not e.fixed else None
    b.scene.entities.pop("Floor", None)
    if "Floor" in b.scene.order:
        b.scene.order.remove("Floor")


EPISODE_STEP_LIMIT = MAX_ENV_STEPS


def _succeeds(scene: Scene, goal: Goal, actions: List[str], protocol: str) -> bool:
    env = AlfredEnv(scene, goal, "", max_steps=10_000, max_invalid=1, render=False, protocol=protocol)
    for a in actions:
        _, _, done, info = env.step(a)
        if not info["last_action_success"]:
            return False
        if done:
            return True
    return env.success


def _compact(scene: Scene, goal: Goal, actions: List[str], spans: List[Tuple[int, int]], protocol: str):
    """ALFRED's planner sometimes wanders (Goto then Goto elsewhere, close-then-reopen); when the translated plan
    exceeds the episode's step limit, drop each such redundancy that the simulation shows changes nothing."""
    keep = list(range(len(actions)))
    i = 0
    while i < len(keep) - 1 and len(keep) > EPISODE_STEP_LIMIT:
        a, b = actions[keep[i]], actions[keep[i + 1]]
        redundant = (a.startswith("find a ") and b.startswith("find a ")) or (
            a.startswith("close the ") and b == "open the " + a[len("close the "):])
        if redundant:
            trial = keep[:i] + keep[i + (1 if a.startswith("find") else 2):]
            if _succeeds(scene, goal, [actions[k] for k in trial], protocol):
                keep = trial
                continue
        i += 1
    pos = {k: j for j, k in enumerate(keep)}

    def remap(x: int) -> int:
        return next((pos[k] for k in range(x, len(actions)) if k in pos), len(keep))

    return [actions[k] for k in keep], [(remap(a), remap(b)) for a, b in spans]


def _numbering(counts: Dict[str, int], uid: str) -> Dict[str, List[int]]:
    """A seeded shuffle of each multi-instance type's numbers: which instance is `X` (= X_1) is unrelated to the plan,
    as AI2-THOR's metadata order is to ALFRED's targets."""
    out = {}
    for t, n in sorted(counts.items()):
        perm = list(range(1, n + 1))
        random.Random(f"{uid}/{t}").shuffle(perm)
        out[t] = perm
    return out


def build_episode(rec: dict, instruction: Optional[str] = None, annotation: int = 0, protocol: str = "embrl_v0",
                  expert_find: str = "receptacle") -> Episode:
    """Raises ExpertError when the plan cannot be executed in the symbolic scene (reported by the caller).

    expert_find (data.expert_find) changes the expert's actions only: the scene is built the same either way.

    protocol "embodiedbench": instances numbered by a seeded shuffle (a first build counts them), no target-type
    distractor in the goal receptacle, and the expert translated under EmbodiedBench's put-down bookkeeping."""
    uid = f"{rec.get('task_dir', '')}/{rec.get('trial', '')}"
    goal = _goal(rec)
    numbering, placed = None, {}
    if protocol == "embodiedbench":
        first = _Builder(rec, protocol, expert_find=expert_find)
        _prepare_scene(first, rec)
        first.run()
        _reset_states(first)
        counts = {t: len(first.scene.of_type(t)) for t in {e.type for e in first.scene.entities.values()}}
        numbering = _numbering({t: n for t, n in counts.items() if n > 1}, uid)
        fresh = {e.key for e in first.scene.entities.values() if not e.fixed and e.name not in first.initial_parent}
        _place_distractors(first, uid, goal)
        # where each distractor sits, by creation name: the second build places them before its expert runs, so
        # that the expert's `pick up the X` takes the instance it means with the distractors in the scene
        placed = {k: first.scene.entities[n].key for k, n in ((e.key, e.parent) for e in first.scene.entities.values() if e.key in fresh)}
    for careful in (False, True):
        b = _Builder(rec, protocol, numbering, expert_find)
        b.careful = careful
        _prepare_scene(b, rec)
        _preplace(b, placed)
        actions, spans = b.run()
        _reset_states(b)
        _place_distractors(b, uid, goal)
        if protocol != "embodiedbench" or _succeeds(b.scene, goal, actions, protocol):
            break
    if len(actions) > EPISODE_STEP_LIMIT:
        actions, spans = _compact(b.scene, goal, actions, spans, protocol)
    if instruction is None:
        anns = rec.get("anns") or [{"task_desc": ""}]
        instruction = anns[min(annotation, len(anns) - 1)].get("task_desc", "")
    return Episode(uid, rec["task_type"], instruction, b.scene, goal, actions, spans, protocol,
                   str((rec.get("scene") or {}).get("scene_num", "")))


def _preplace(b: _Builder, placed: Dict[str, str]) -> None:
    by_key = {e.key: e for e in b.scene.entities.values()}
    for key, spot_key in placed.items():
        spot = by_key.get(spot_key)
        if spot is None:  # a receptacle the first build's expert created on the way: the same one, made earlier
            spot = b.fixed(spot_key.rsplit("_", 1)[0] if "_" in spot_key and spot_key.rsplit("_", 1)[1].isdigit() else spot_key)
            by_key[spot.key] = spot
        if key in by_key:
            by_key[key].parent = spot.name
            b.initial_parent[by_key[key].name] = spot.name


def _goal(rec: dict) -> Goal:
    p = rec.get("pddl_params", {})
    return Goal(
        task_type=rec["task_type"], object_target=eb_name(p.get("object_target", "")),
        parent_target=eb_name(p["parent_target"]) if p.get("parent_target") else "",
        mrecep_target=eb_name(p["mrecep_target"]) if p.get("mrecep_target") else "",
        toggle_target=eb_name(p["toggle_target"]) if p.get("toggle_target") else "",
        sliced=bool(p.get("object_sliced")),
    )


def render_trajectory(traj) -> List[Image.Image]:
    """One view per ALFRED high-level step n: the scene after the expert's EB-ALFRED actions of steps 0..n-1."""
    rec = {"task_dir": traj.task_dir, "trial": traj.trial, "task_type": traj.task_type, "pddl_params": traj.pddl_params,
           "scene": traj.scene, "anns": traj.anns, "high_pddl": traj.high_pddl}
    try:
        ep = build_episode(rec)
    except (ExpertError, KeyError, ValueError):
        return []
    env = ep.make_env(max_steps=10_000, render=False)
    views, done = [], 0
    for start, end in ep.step_spans:
        views.append(render_world(env.world))
        for a in ep.expert_actions[done:end]:
            if not env.done:
                env.step(a)
        done = end
    return views
