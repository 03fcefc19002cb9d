"""A symbolic EB-Habitat episode: the world of habitat_world.py, its goal conditions, the limits of EBHabEnv and the
view of habitat_render.py.

Same interface as the EB-ALFRED env: `reset() -> obs`, `step(action_id | action_name) -> obs, reward, done, info`
with task_success, task_progress, env_step, env_feedback, last_action_success, action_id, action_description;
`success`, `progress`, `env_step`, `num_invalid`, `action_space`, `observation()`.
"""

from __future__ import annotations

import copy
from typing import Any, Dict, List, Tuple

from embrl.actions import ActionSpace, eb_habitat
from embrl.envs.habitat_render import render_habitat
from embrl.envs.habitat_world import Condition, HabitatScene, HabitatWorld, InvalidAction, holds
from embrl.envs.stepping import LimitedEpisode


class HabitatEnv(LimitedEpisode):
    """One episode of the symbolic EB-Habitat (30 steps / 10 invalid actions, as EBHabEnv)."""

    def __init__(self, scene: HabitatScene, goal: List[Condition], instruction: str, max_steps: int = 30,
                 max_invalid: int = 10, render: bool = True):
        if not goal:
            raise ValueError("an EB-Habitat episode needs at least one goal condition")
        self._template = scene
        self.goal = list(goal)
        self.instruction = instruction
        self.max_steps = max_steps
        self.max_invalid = max_invalid
        self.render_images = render
        self.action_space: ActionSpace = eb_habitat()
        self.reset()

    def reset(self) -> Dict[str, Any]:
        self.world = HabitatWorld(copy.deepcopy(self._template))
        self._start()
        return self.observation()

    def conditions(self) -> List[bool]:
        return [holds(self.world, c) for c in self.goal]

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
