"""The reward/filter worker's logic as plain functions: score every sample, group by prompt, filter groups by
accuracy (eq. 12), and give the kept ones their group-relative advantages (eq. 11)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from embrl.advantage import group_advantages
from embrl.experimental.partial_groups import can_still_pass
from embrl.filter import filter_group
from embrl.reward import RewardRules, call_reward_func, load_action_map, load_reward_file, score_response
from embrl.samples import Group


@dataclass
class ScoredBatch:
    accepted: List[Group]
    rejected: List[Group]
    reasons: Counter = field(default_factory=Counter)
    continued: List[tuple] = field(default_factory=list)  # keys of partly drawn groups worth finishing (experimental.partial_group)
    early_dropped: int = 0  # rejected groups of which only the first experimental.partial_group samples were drawn

    def sample_stats(self) -> Dict[str, List[float]]:
        all_s = [s for g in self.accepted + self.rejected for s in g.samples]
        kept = [s for g in self.accepted for s in g.samples]
        return {
            "reward": [s.reward for s in all_s],
            "format_reward": [s.format_reward for s in all_s],
            "accuracy_original": [s.accuracy_reward for s in all_s],
            "accuracy_kept": [s.accuracy_reward for s in kept],
            "reward_kept": [s.reward for s in kept],
            "response_length": [len(s.response_ids) for s in all_s],
            "total_length": [len(s.prompt_ids) + len(s.response_ids) for s in all_s],
        }


class GroupScorer:
    def __init__(self, cfg: Any):
        self.rules = RewardRules.from_config(cfg.reward)
        if cfg.reward.action_map is None and cfg.data.action_space == "eb_alfred":
            from embrl.actions import eb_alfred

            self.action_map = eb_alfred().as_map()  # EB-ALFRED's global ids (per-scene instances past 161 do not match)
        else:
            self.action_map = load_action_map(cfg.reward.action_map)
        self.user_fn = load_reward_file(cfg.reward.reward_file) if cfg.reward.reward_file else None
        self.filter = cfg.filter
        self.exp = cfg.experimental  # partial groups
        self.estimator = cfg.rft.advantage_estimator
        self.mode = cfg.reward.mode
        self.online_weights = (cfg.reward.progress_weight, cfg.reward.turn_format_weight)

        self.n = cfg.rollout.n_samples_per_prompt
        self.partial: Dict[tuple, Group] = {}  # key -> the scored first samples of a group whose rest is being drawn

    def _score_online(self, g: Group, reasons: Counter) -> None:
        """An episode's outcome is its reward; accuracy_reward holds the success, so the filter drops groups whose
        episodes all succeeded or all failed, as it drops all-right or all-wrong groups offline."""
        from embrl.online import online_reward

        for s in g.samples:
            if not s.episode:
                raise ValueError(f"'reward.mode'=online: sample {s.uid}#{s.index} carries no episode outcome (an offline sample?)")
            s.reward, s.accuracy_reward, s.format_reward = online_reward(s.episode, *self.online_weights)
            s.reason = "success" if s.accuracy_reward else "failure"
            reasons[s.reason] += 1

    def _score(self, g: Group, out: ScoredBatch) -> None:
        if self.mode == "online":
            self._score_online(g, out.reasons)
            return
        for s in g.samples:
            sc = score_response(s.response_text, s.label, self.action_map, self.rules)
            s.format_reward, s.accuracy_reward, s.reward, s.reason = sc.format_reward, sc.accuracy_reward, sc.reward, sc.reason
            out.reasons[sc.reason] += 1
        if self.user_fn is not None:
            res = call_reward_func(self.user_fn, [s.response_text for s in g.samples], [g.uid] * len(g.samples), [s.label for s in g.samples])
            for s, r in zip(g.samples, res["rewards"]):
                s.reward = r

    def process(self, groups: List[Group], histories: Optional[Dict[str, Dict[float, float]]] = None,
                min_pass: Optional[float] = None) -> ScoredBatch:
        """Whole groups are decided by the filter; with experimental.partial_group a group arrives in two parts: its first
        k samples (kept aside when the group can still pass, else rejected) and the rest, after which the whole
        group gets exactly the decision an undivided one would. `histories` (uid -> the prompt's earlier metric
        values and their weights, embrl.experimental.prompt_history) and `min_pass` (the threshold, when experimental.partial_min_pass
        is null: the caller's PromptHistory.min_pass) feed experimental.partial_rule=history."""
        out = ScoredBatch([], [])
        histories = histories or {}
        if min_pass is None:
            min_pass = self.exp.partial_min_pass
        for g in groups:
            g.policy_version  # raises if the group mixes versions
            self._score(g, out)
            first = g.samples[0].index
            if first > 0:  # the rest of a group whose first samples wait here
                head = self.partial.pop(g.key, None)
                if head is None or len(head.samples) != first:
                    raise ValueError(f"prompt group {g.uid} {g.key}: samples from index {first} arrived without its first {first}")
                g = Group(g.key, g.uid, head.samples + g.samples)
                g.policy_version  # both parts by one policy
            elif self.exp.partial_group and len(g.samples) < self.n:
                if self.exp.partial_rule == "history" and min_pass is None:
                    raise ValueError("experimental.partial_min_pass=null (auto): the caller passes the threshold (PromptHistory.min_pass)")
                if can_still_pass([s.accuracy_reward for s in g.samples], self.n, self.filter.metric, self.filter.lower,
                                  self.filter.upper, self.exp.partial_rule, histories.get(g.uid), min_pass):
                    self.partial[g.key] = g
                    out.continued.append(g.key)
                    continue
                d = filter_group([s.accuracy_reward for s in g.samples], self.filter.metric, self.filter.lower, self.filter.upper)
                g.metric, g.kept = d.metric, False
                out.rejected.append(g)
                out.early_dropped += 1
                continue
            d = filter_group([s.accuracy_reward for s in g.samples], self.filter.metric, self.filter.lower, self.filter.upper, self.filter.enabled)
            g.metric, g.kept = d.metric, d.kept
            if d.kept:
                for s, a in zip(g.samples, group_advantages([s.reward for s in g.samples], self.estimator)):
                    s.advantage = a
                out.accepted.append(g)
            else:
                out.rejected.append(g)
        return out
