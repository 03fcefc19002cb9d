"""A symbolic EB-Habitat episode: the world of habitat_world.py, its goal conditions, the limits of EBHabEnv and the
view of habitat_render.py.

Same interface as the EB-ALFRED env: `reset() -> obs`, `step(action_id | action_name) -> obs, reward, done, info`
with task_success, task_progress, env_step, env_feedback, last_action_success, action_id, action_description;
`success`, `progress`, `env_step`, `num_invalid`, `action_space`, `observation()`.
"""

from __future__ import annotations

import copy
from typing import Any, Dict, List, Optional, Tuple

from embrl.actions import ActionSpace, eb_habitat
from embrl.envs.habitat_render import render_habitat
from embrl.envs.habitat_world import (
    Condition,
    HabitatScene,
    HabitatWorld,
    InvalidAction,
    core_predicates,
    expert_subgoals,
    holds,
)
from embrl.envs.stepping import LimitedEpisode


class HabitatEnv(LimitedEpisode):
    """One episode of the symbolic EB-Habitat (30 steps / 10 invalid actions, as EBHabEnv)."""

    def __init__(self, scene: HabitatScene, goal: List[Condition], instruction: str, max_steps: int = 30,
                 max_invalid: int = 10, render: bool = True, protocol: str = "embrl_v0",
                 expert_actions: Optional[List[str]] = None, relevant: Optional[set] = None):
        """protocol embodiedbench: progress is the share of the expert's subgoals ever reached (expert_actions and the
        relevant entities give them; 1.0 on success, EBHabEnv.py 278-279); embrl_v0: the share of goal predicates
        holding now."""
        if not goal:
            raise ValueError("an EB-Habitat episode needs at least one goal condition")
        if protocol == "embodiedbench" and expert_actions is None:
            raise ValueError("EmbodiedBench's EB-Habitat progress needs the expert's actions (its subgoals)")
        self._template = scene
        self.protocol = protocol
        relevant = set(relevant or ()) | {a for c in goal for a in c.args}
        self.relevant = relevant
        self.subgoals = expert_subgoals(scene, expert_actions, relevant) if protocol == "embodiedbench" else []
        self.goal = list(goal)
        self.instruction = instruction
        self.max_steps = max_steps
        self.max_invalid = max_invalid
        self.render_images = render
        self.action_space: ActionSpace = eb_habitat()
        self.reset()

    def reset(self) -> Dict[str, Any]:
        self.world = HabitatWorld(copy.deepcopy(self._template), self.protocol)
        self.reached = [False] * len(self.subgoals)
        self._start()
        return self.observation()

    def conditions(self) -> List[bool]:
        return [holds(self.world, c) for c in self.goal]

    def _progress(self) -> float:
        if self.protocol != "embodiedbench":
            return super()._progress()
        if all(self.conditions()):
            return 1.0
        now = core_predicates(self.world, self.relevant)
        self.reached = [r or g <= now for r, g in zip(self.reached, self.subgoals)]  # once reached, kept
        return sum(self.reached) / max(len(self.subgoals), 1)

    def _apply(self, name: str) -> Tuple[bool, str]:
        try:
            return True, self.world.act(name)
        except InvalidAction as e:
            return False, f"Last action is invalid. {e}"

    def observation(self) -> Dict[str, Any]:
        obs = {"instruction": self.instruction}
        if self.render_images:
            obs["image"] = render_habitat(self.world)
        return obs
