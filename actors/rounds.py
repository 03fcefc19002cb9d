"""The generation round the engine pool runs (actors/engine_pool.py): a batch of prompts in micro-batches, each
group to the reward worker as it finishes; the round ends when every group is decided. With
experimental.partial_group=k a group's first k samples go first and its rest only if the reward worker says the
group can still pass. (The stream, without a barrier, is actors/experimental/stream.py.)
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List

import ray

from embrl.round_result import RoundResult
from embrl.samples import PromptRequest


def chunks(items: List[Any], size: int) -> List[List[Any]]:
    return [items[i: i + size] for i in range(0, len(items), size)]


class BarrierRound:
    def __init__(self, cfg: Any, reward: Any, prompts: List[PromptRequest], history: Any = None):
        self.cfg, self.reward, self.history = cfg, reward, history
        self.mb = cfg.rollout.micro_rollout_batch_size
        self.k, self.n_full = cfg.experimental.partial_group, cfg.rollout.n_samples_per_prompt
        self.full = {p.key: p for p in prompts} if self.k else {}
        if self.k:
            prompts = [dataclasses.replace(p, n=self.k) for p in prompts]
        self.min_pass = cfg.experimental.partial_min_pass
        if self.min_pass is None and history is not None:  # auto: fixed for the round (the history changes at its end)
            self.min_pass = history.min_pass(self.n_full, self.k)
        self.queue = chunks(prompts, self.mb)  # the next call's prompts go to the engine idle longest
        self.share = cfg.rollout.backend == "vllm"  # see _take
        self.calls = 0  # this round's calls in flight
        self.reward_refs: List[Any] = []
        self.pending: List[Any] = []  # partial groups: reward results that may ask for the rest of some groups
        self.results: Dict[Any, RoundResult] = {}

    def _remaining(self) -> int:
        return len(self.queue)

    def dispatch(self, pool: Any) -> None:
        free = pool.free()
        for n, i in enumerate(free):
            if not self.queue:
                break
            pool.generate(i, self._take(len(free) - n), self)
            self.calls += 1

    def _take(self, engines: int) -> List[PromptRequest]:
        """The next call's prompts. vLLM schedules the sequences of one call itself (continuous batching), so a free
        vLLM engine gets an equal share of what is left among the engines free now (the whole round at its start,
        split evenly); the hf and mock engines take one micro-batch (`rollout.micro_rollout_batch_size`) per call,
        which they run padded to its longest. A lost call's prompts go back to the front either way."""
        if not self.share:
            return self.queue.pop(0)
        want = -(-sum(len(c) for c in self.queue) // max(engines, 1))
        out: List[PromptRequest] = []
        while self.queue and len(out) < want:
            head, need = self.queue[0], want - len(out)
            out += head[:need]
            if len(head) > need:
                self.queue[0] = head[need:]
            else:
                self.queue.pop(0)
        return out

    def waiting(self) -> List[Any]:
        return self.pending

    def done(self) -> bool:
        return not self._remaining() and not self.calls and not self.pending

    def idle(self) -> None:
        raise RuntimeError(f"no rollout engine can take the remaining {self._remaining()} micro-batches: engines were "
                           f"replaced and wait for the next weight sync")

    def on_lost(self, call: Any) -> None:
        self.calls -= 1
        self.queue.insert(0, call.work)  # re-sent once, so no group is lost or counted twice

    def on_result(self, call: Any, groups: List[Any]) -> None:
        self.calls -= 1
        # experimental.partial_rule=history: the prompts' histories for the first parts (only they are decided early)
        hist = self.history.for_uids([g.uid for g in groups if g.samples[0].index == 0]) if self.history is not None else None
        ref = self.reward.process.remote(groups, hist, self.min_pass)
        self.reward_refs.append(ref)
        if self.k:
            self.pending.append(ref)

    def on_other(self, ref: Any) -> None:
        """A reward result of partly drawn groups: the ones worth finishing go first (they are half paid for)."""
        self.pending.remove(ref)
        res = self.results[ref] = ray.get(ref)
        rest = [dataclasses.replace(self.full[tuple(key)], n=self.n_full - self.k, start=self.k) for key in res.continued]
        self.queue[:0] = chunks(rest, self.mb)

    def finish(self) -> List[RoundResult]:
        rest = [r for r in self.reward_refs if r not in self.results]
        self.results.update(zip(rest, ray.get(rest)))
        if self.history is not None:
            # recorded once the round is decided, in the feeder's order (a batch may hold a prompt twice, across an
            # episode's end, and decayed weights depend on the order), not in the order engines finished
            decided = sorted((tuple(key), uid, acc, kept) for r in self.reward_refs for key, uid, acc, kept in self.results[r].decided)
            for _, uid, acc, kept in decided:
                self.history.record(uid, acc, kept)
        return [self.results[r] for r in self.reward_refs]
