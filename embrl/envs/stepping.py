"""What EmbodiedBench's environments share around their world's dynamics: reading an action given by id or name,
the 30-step / 10-invalid-action limits, progress and success after every step, and the info dict the protocol
records. A domain supplies `_apply(name) -> (ok, feedback)`, `conditions() -> [bool]` and `observation()`."""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple, Union

from embrl.actions import ActionSpace


def resolve_action(action: Union[int, str], space: ActionSpace) -> Tuple[Optional[str], int]:
    """(name, id): name None for an id outside the space, id -1 for a name outside it (or a non-action)."""
    if isinstance(action, bool) or not isinstance(action, (int, str)):
        return str(action), -1
    if isinstance(action, int):
        return (space.name_of(action) if 0 <= action < len(space) else None), action
    return action, (space.id_of(action) if action in space else -1)


class LimitedEpisode:
    action_space: ActionSpace
    max_steps: int
    max_invalid: int

    def _apply(self, name: str) -> Tuple[bool, str]:
        raise NotImplementedError

    def conditions(self) -> List[bool]:
        raise NotImplementedError

    def observation(self) -> Dict[str, Any]:
        raise NotImplementedError

    def _start(self) -> None:
        self.env_step = 0
        self.num_invalid = 0
        self.done = False
        self.progress = self._progress()

    def _progress(self) -> float:
        conds = self.conditions()
        return sum(conds) / len(conds) if conds else 0.0

    @property
    def success(self) -> bool:
        return all(self.conditions())

    def step(self, action: Union[int, str]) -> Tuple[Dict[str, Any], float, bool, Dict[str, Any]]:
        if self.done:
            raise RuntimeError("step() called on a finished episode; call reset()")
        name, action_id = resolve_action(action, self.action_space)
        self.env_step += 1
        if name is None:
            ok, feedback = False, f"Last action is invalid. Action id {action_id} is not in the action space (0 ~ {len(self.action_space) - 1})."
        elif action_id < 0:
            ok, feedback = False, f"Last action is invalid. '{name}' is not in the action space."
        else:
            ok, feedback = self._apply(name)
        if not ok:
            self.num_invalid += 1
        before = self.progress
        self.progress = self._progress()
        success = self.success
        self.done = success or self.env_step >= self.max_steps or self.num_invalid >= self.max_invalid
        info = {
            "task_success": float(success),
            "task_progress": self.progress,
            "env_step": self.env_step,
            "env_feedback": feedback,
            "last_action_success": float(ok),
            "action_id": action_id,
            "action_description": name if name is not None else "",
            "num_invalid_actions": self.num_invalid,
        }
        return self.observation(), self.progress - before, self.done, info
