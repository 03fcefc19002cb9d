"""What the reward/filter worker reports for each batch of groups it decided, and what one fill of the buffer
(dynamic sampling: generation rounds until a training round is kept) adds up to. Plain data: checkpoints store them
as JSON (`driver_state.json`: the async prefetch and the stream's carried results), so both round-trip through dicts."""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

from embrl.multiturn import trained_values


@dataclass
class RoundResult:
    """One call of the reward worker: statistics only (the kept groups went straight into the buffer)."""

    stats: Dict[str, List[float]] = field(default_factory=dict)  # per generated sample: reward, accuracy_original, ...
    reasons: Dict[str, int] = field(default_factory=dict)  # score reasons (parse errors, ...) by count
    groups: int = 0  # groups decided here (a partly drawn group counts once, when decided)
    kept: int = 0
    samples: int = 0  # samples scored here: every generated sample once
    kept_samples: int = 0
    generated_tokens: int = 0  # sampled by the engines (a trajectory's planner turns, not the environment's feedback)
    early_dropped: int = 0  # experimental.partial_group: groups rejected on their first samples
    continued: List[List[Any]] = field(default_factory=list)  # keys of partly drawn groups worth finishing
    kept_by_version: List[Tuple[int, int]] = field(default_factory=list)  # (policy version, kept samples)
    kept_uids: List[str] = field(default_factory=list)
    rejected_uids: List[str] = field(default_factory=list)
    versions: List[int] = field(default_factory=list)  # the policy versions that generated these groups
    score_seconds: float = 0.0
    decided: Optional[List[List[Any]]] = None  # experimental.partial_rule=history: [key, uid, accuracies, kept] per decided group

    def fresh_kept(self, min_version: int) -> int:
        """Kept samples the staleness bound still admits at `min_version`."""
        return sum(c for v, c in self.kept_by_version if v >= min_version)

    def to_dict(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "RoundResult":
        known = {f.name for f in dataclasses.fields(cls)}
        out = cls(**{k: v for k, v in d.items() if k in known})
        out.kept_by_version = [tuple(x) for x in out.kept_by_version]  # JSON gives lists
        return out


def summarize(batch: Any, groups: List[Any], seconds: float, with_decisions: bool) -> RoundResult:
    """A `ScoredBatch` (embrl.reward_filter) of `groups` as the worker reports it. `generated_tokens` counts only what
    the policy sampled: a multi-turn sample's environment feedback is in its response ids but was never sampled."""
    decided = batch.accepted + batch.rejected
    return RoundResult(
        stats=batch.sample_stats(), reasons=dict(batch.reasons), groups=len(decided), kept=len(batch.accepted),
        samples=sum(len(g.samples) for g in groups), kept_samples=sum(len(g.samples) for g in batch.accepted),
        generated_tokens=sum(len(trained_values(s, s.response_ids)) for g in groups for s in g.samples),
        early_dropped=batch.early_dropped, continued=[list(k) for k in batch.continued],
        kept_by_version=sorted(Counter(g.policy_version for g in batch.accepted for _ in g.samples).items()),
        kept_uids=[g.uid for g in batch.accepted], rejected_uids=[g.uid for g in batch.rejected],
        versions=sorted({g.policy_version for g in groups}), score_seconds=seconds,
        decided=[[list(g.key), g.uid, [s.accuracy_reward for s in g.samples], g.kept] for g in decided] if with_decisions else None)


@dataclass
class Fill:
    """One fill of the buffer: the reward results of every generation round it ran."""

    results: List[RoundResult] = field(default_factory=list)
    rounds: int = 0  # prompt batches drawn from the feeder
    generate_seconds: float = 0.0
    exhausted: bool = False  # the data ran out

    def to_dict(self) -> Dict[str, Any]:
        return {**dataclasses.asdict(self), "results": [r.to_dict() for r in self.results]}

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "Fill":
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{**{k: v for k, v in d.items() if k in known}, "results": [RoundResult.from_dict(r) for r in d["results"]]})


def add_counts(counters: Counter, results: List[RoundResult]) -> None:
    """The run's totals of what the reward worker decided (driver_state.json's counters)."""
    counters["groups_scored"] += sum(r.groups for r in results)
    counters["groups_kept"] += sum(r.kept for r in results)
    counters["samples_scored"] += sum(r.samples for r in results)
    counters["samples_kept"] += sum(r.kept_samples for r in results)
    counters["groups_early_dropped"] += sum(r.early_dropped for r in results)
    counters["tokens_generated"] += sum(r.generated_tokens for r in results)
