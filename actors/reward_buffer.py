"""The reward/filter worker and the group buffer it fills (both Ray actors)."""

from __future__ import annotations

import time
from typing import Any, Dict, List, Optional

import ray

from embrl.buffer import GroupBuffer
from embrl.reward_filter import GroupScorer
from embrl.round_result import RoundResult, summarize
from embrl.samples import Group


@ray.remote
class BufferActor:
    def __init__(self):
        self.buffer = GroupBuffer()

    def add(self, groups: List[Group]) -> int:
        self.buffer.add(groups)
        return self.buffer.num_samples

    def num_samples(self) -> int:
        return self.buffer.num_samples

    def fresh_samples(self, min_version: int) -> int:
        return self.buffer.fresh_samples(min_version)

    def drop_stale(self, min_version: int) -> Dict[str, int]:
        stale = self.buffer.drop_stale(min_version)
        return {"groups": len(stale), "samples": sum(len(g.samples) for g in stale)}

    def pop_round(self, num_samples: int) -> List[Group]:
        return self.buffer.pop_round(num_samples)

    def state_dict(self) -> Dict[str, Any]:
        return self.buffer.state_dict()

    def load_state_dict(self, state: Dict[str, Any]) -> None:
        self.buffer.load_state_dict(state)


@ray.remote
class RewardWorker:
    def __init__(self, cfg: Any, buffer):
        self.scorer = GroupScorer(cfg)
        self.buffer = buffer

    def ready(self) -> bool:
        return True

    def process(self, groups: List[Group], histories: Optional[Dict[str, Dict[float, float]]] = None,
                min_pass: Optional[float] = None) -> RoundResult:
        """Scores, filters, advantages; accepted groups go straight into the buffer. Returns statistics only."""
        t0 = time.time()
        batch = self.scorer.process(groups, histories, min_pass)
        if batch.accepted:
            ray.get(self.buffer.add.remote(batch.accepted))
        return summarize(batch, groups, time.time() - t0, self.scorer.exp.partial_rule == "history")
