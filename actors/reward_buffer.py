"""The reward/filter worker and the group buffer it fills (both Ray actors)."""

from __future__ import annotations

import time
from collections import Counter
from typing import Any, Dict, List, Optional

import ray

from embrl.buffer import GroupBuffer
from embrl.multiturn import trained_values
from embrl.reward_filter import GroupScorer
from embrl.rollout.types import Group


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
                min_pass: Optional[float] = None) -> Dict[str, Any]:
        """Scores, filters, advantages; accepted groups go straight into the buffer. Returns statistics only."""
        t0 = time.time()
        batch = self.scorer.process(groups, histories, min_pass)
        if batch.accepted:
            ray.get(self.buffer.add.remote(batch.accepted))
        out = {
            "stats": batch.sample_stats(),
            "reasons": dict(batch.reasons),
            "groups": len(batch.accepted) + len(batch.rejected),  # decided here (a partly drawn group counts once, when decided)
            "kept": len(batch.accepted),
            "samples": sum(len(g.samples) for g in groups),  # scored here: every generated sample once
            # the tokens the engines sampled for them (a trajectory's planner turns, not the environment's feedback)
            "generated_tokens": sum(len(trained_values(s, s.response_ids)) for g in groups for s in g.samples),
            "continued": [list(k) for k in batch.continued],
            "early_dropped": batch.early_dropped,
            "kept_by_version": sorted(Counter(g.policy_version for g in batch.accepted for _ in g.samples).items()),
            "kept_samples": sum(len(g.samples) for g in batch.accepted),
            "kept_uids": [g.uid for g in batch.accepted],
            "rejected_uids": [g.uid for g in batch.rejected],
            "versions": sorted({g.policy_version for g in groups}),
            "score_seconds": time.time() - t0,
        }
        if self.scorer.filter.partial_rule == "history":  # what the driver's prompt history records
            out["decided"] = [[list(g.key), g.uid, [s.accuracy_reward for s in g.samples], g.kept] for g in batch.accepted + batch.rejected]
        return out
