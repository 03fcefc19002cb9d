"""A symbolic EB-ALFRED episode: EmbodiedBench's high-level actions, validity rules and goal checks over a `Scene`
(the world and its actions: alfred_world.py; EB-ALFRED's goal conditions: alfred_goals.py).

Interface mirrors EmbodiedBench's env: `reset() -> obs`, `step(action_id | action_name) -> obs, reward, done, info`
with task_success, task_progress, env_step, env_feedback, last_action_success, action_id, action_description.
"""

from __future__ import annotations

import copy
from typing import Any, Dict, List, Optional, Tuple

from embrl.actions import ActionSpace, eb_alfred
from embrl.envs.alfred_goals import alfred_goal_conditions
from embrl.envs.alfred_world import PICKABLE, Goal, InvalidAction, SymbolicWorld
from embrl.envs.limits import MAX_ENV_STEPS, MAX_INVALID_ACTIONS
from embrl.envs.render import render_world
from embrl.envs.scene import RECEPTACLE_TYPES, Entity, Scene
from embrl.envs.stepping import LimitedEpisode

# ------------------------------------------------------------------------------------------------- goals


def goal_conditions(world: SymbolicWorld, goal: Goal) -> List[bool]:
    """ALFRED's goal conditions for each of the seven task types, derived from pddl_params."""
    s = world.scene
    objs = s.of_type(goal.object_target)
    if goal.sliced:
        objs = [o for o in objs if o.sliced]

    def parent_type(o: Entity) -> Optional[str]:
        return s.entities[o.parent].type if o.parent in s.entities else None

    conds: List[bool] = []
    if goal.sliced:
        conds.append(bool(objs))
    t = goal.task_type
    if t == "look_at_obj_in_light":
        conds.append(any(o.name == world.holding for o in objs))
        conds.append(any(x.is_on for x in s.of_type(goal.toggle_target)))
    elif t == "pick_and_place_simple":
        conds.append(any(parent_type(o) == goal.parent_target for o in objs))
    elif t == "pick_two_obj_and_place":
        n = sum(1 for o in objs if parent_type(o) == goal.parent_target)
        conds += [n >= 1, n >= 2]
    elif t == "pick_and_place_with_movable_recep":
        in_m = [o for o in objs if parent_type(o) == goal.mrecep_target]
        conds.append(bool(in_m))
        conds.append(any(parent_type(s.entities[o.parent]) == goal.parent_target for o in in_m))
    elif t in ("pick_clean_then_place_in_recep", "pick_heat_then_place_in_recep", "pick_cool_then_place_in_recep"):
        attr = {"pick_clean_then_place_in_recep": "clean", "pick_heat_then_place_in_recep": "hot", "pick_cool_then_place_in_recep": "cold"}[t]
        done = [o for o in objs if getattr(o, attr)]
        conds.append(bool(done))
        conds.append(any(parent_type(o) == goal.parent_target for o in done))
    else:
        raise ValueError(f"unknown ALFRED task type '{t}'")
    return conds


# ------------------------------------------------------------------------------------------------- env


def embodiedbench_space(scene: Scene) -> ActionSpace:
    """EBAlfEnv's per-scene ids after the global 162: `find` for receptacle instances beyond the first (names sorted
    as strings, so Cabinet_10 precedes Cabinet_2), then open/close pairs for the openable ones among them, then
    `find` for the extra instances of pickable non-receptacle types."""
    extra = sorted(e.name for e in scene.entities.values() if e.index > 1)
    receps = [n for n in extra if scene.entities[n].type in RECEPTACLE_TYPES]
    acts = list(eb_alfred().actions)
    acts += [f"find a {n}" for n in receps]
    for n in receps:
        if scene.entities[n].openable:
            acts += [f"open the {n}", f"close the {n}"]
    acts += [f"find a {n}" for n in extra if scene.entities[n].type in PICKABLE and scene.entities[n].type not in RECEPTACLE_TYPES]
    return ActionSpace("eb_alfred", acts)


class AlfredEnv(LimitedEpisode):
    """One episode of the symbolic EB-ALFRED (the step loop, limits and info dict: envs/stepping.py)."""

    def __init__(self, scene: Scene, goal: Goal, instruction: str, max_steps: int = MAX_ENV_STEPS, max_invalid: int = MAX_INVALID_ACTIONS,
                 render: bool = True, protocol: str = "embrl_v0", put_counts: Optional[Dict[str, int]] = None, scene_id: str = ""):
        self._template = scene
        self.put_counts = put_counts  # shared with the subset's other episodes, never reset (None: a fresh one per reset)
        self.scene_id = scene_id
        self.goal = goal
        self.instruction = instruction
        self.max_steps = max_steps
        self.max_invalid = max_invalid
        self.render_images = render
        self.protocol = protocol
        self.action_space: ActionSpace = embodiedbench_space(scene) if protocol == "embodiedbench" else eb_alfred(scene.instance_counts())
        self.reset()

    def reset(self) -> Dict[str, Any]:
        self.world = SymbolicWorld(copy.deepcopy(self._template), self.protocol, self.put_counts, self.scene_id)
        self._start()
        return self.observation()

    def _conditions(self) -> Tuple[int, int]:
        if self.protocol == "embodiedbench":
            return alfred_goal_conditions(self.world, self.goal)
        conds = goal_conditions(self.world, self.goal)
        return sum(conds), len(conds)

    def _progress(self) -> float:
        s, total = self._conditions()
        return s / total if total else 0.0

    @property
    def success(self) -> bool:
        s, total = self._conditions()
        return s == total

    def observation(self) -> Dict[str, Any]:
        obs = {"instruction": self.instruction}
        if self.render_images:
            obs["image"] = render_world(self.world)
        return obs

    def _apply(self, name: str) -> Tuple[bool, str]:
        try:
            return True, self.world.act(name)
        except InvalidAction as e:
            return False, f"Last action is invalid. {e}"
