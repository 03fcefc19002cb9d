"""The group buffer between the reward/filter worker and the learner: accepted prompt groups wait here until a
training round is full; rounds are handed out whole-group, in a deterministic order, with staleness reported."""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List

from embrl.rollout.types import Group, Sample


class GroupBuffer:
    def __init__(self):
        self._groups: List[Group] = []
        self.total_in = 0
        self.total_out = 0

    def add(self, groups: List[Group]) -> None:
        for g in groups:
            g.policy_version  # a group mixing versions never enters
        self._groups.extend(groups)
        self._groups.sort(key=lambda g: g.key)
        self.total_in += len(groups)

    @property
    def num_groups(self) -> int:
        return len(self._groups)

    @property
    def num_samples(self) -> int:
        return sum(len(g.samples) for g in self._groups)

    def pop_round(self, num_samples: int) -> List[Group]:
        """Whole groups, oldest key first, until `num_samples` samples (or what there is)."""
        out, n = [], 0
        while self._groups and n < num_samples:
            g = self._groups.pop(0)
            out.append(g)
            n += len(g.samples)
        self.total_out += len(out)
        return out

    @staticmethod
    def staleness(groups: List[Group], current_version: int) -> Dict[str, float]:
        lags = [current_version - g.policy_version for g in groups] or [0]
        return {"staleness_mean": sum(lags) / len(lags), "staleness_max": float(max(lags))}

    def state_dict(self) -> Dict[str, Any]:
        return {"groups": [dataclasses.asdict(g) for g in self._groups], "total_in": self.total_in, "total_out": self.total_out}

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self._groups = []
        for g in state["groups"]:
            samples = [Sample(**{**s, "key": tuple(s["key"])}) for s in g["samples"]]
            self._groups.append(Group(tuple(g["key"]), g["uid"], samples, g["metric"], g["kept"]))
        self.total_in, self.total_out = state["total_in"], state["total_out"]
