"""experimental.stream=true: generation without a round barrier. A fill ends as soon as the buffer holds a training
round the staleness bound admits, and the engines' last calls go on into the next fill (their groups carry the
version that generated them). Experimental: measured only on engines that cost nothing (docs/benchmarks.md, "No
round barrier: scaling": 64 engines 1.00 of the ideal makespan against 1.51 with the barrier), never with a learner
or a real model.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Optional

import ray

from actors.rounds import chunks
from embrl.round_result import RoundResult
from embrl.samples import PromptRequest

DEPTH = 2  # calls queued per engine: the next one starts without a round trip through the driver


class Stream:
    """The stream's state across fills: micro-batches drawn and not yet sent, reward results not yet collected, those
    collected between fills (the next fill reports them), and the pass rate so far."""

    def __init__(self, cfg: Any, reward: Any):
        self.cfg, self.reward = cfg, reward
        self.queue: List[List[PromptRequest]] = []
        self.rewards: List[Any] = []
        self.carry: List[RoundResult] = []
        self.calls = 0
        self.pending_samples = 0  # in flight: sent and not yet scored
        self.scored = self.kept = 0
        self._fill: Optional[Dict[str, Any]] = None  # the fill in progress; None: draining

    # ------------------------------------------------------------------ the pool's job
    def dispatch(self, pool: Any) -> None:
        f = self._fill
        if f is None:
            for i in pool.free():
                if self.queue:
                    self._send(pool, i, self.queue.pop(0))
            return
        rate = self.kept / self.scored if self.scored else 1.0
        for i in pool.free(DEPTH):
            # keep taking micro-batches, of this round or the next, while the expected kept samples (fresh, plus what
            # is in flight at the pass rate so far) stay under two rounds
            if f["fresh"] + rate * self.pending_samples >= 2 * f["need"]:
                continue
            if not self.queue:
                prompts = f["draw"](f["rounds"])
                if prompts is None:
                    break
                f["rounds"] += 1
                self.queue += chunks(prompts, self.cfg.rollout.micro_rollout_batch_size)
            self._send(pool, i, self.queue.pop(0))

    def _send(self, pool: Any, i: int, chunk: List[PromptRequest]) -> None:
        pool.generate(i, chunk, self)
        self.calls += 1
        self.pending_samples += sum(r.n for r in chunk)

    def waiting(self) -> List[Any]:
        return self.rewards

    def done(self) -> bool:
        if self._fill is not None:
            return self._fill["fresh"] >= self._fill["need"]
        return not self.queue and not self.calls and not self.rewards

    def idle(self) -> None:
        if self._fill is None:
            raise RuntimeError(f"no rollout engine can take the remaining {len(self.queue)} micro-batches")
        # a fill: nothing more can arrive (the rounds cap or the data's end)

    def on_lost(self, call: Any) -> None:
        self.calls -= 1
        self.pending_samples -= sum(r.n for r in call.work)
        self.queue.insert(0, call.work)  # re-sent once, so no group is lost or counted twice

    def on_result(self, call: Any, groups: List[Any]) -> None:
        self.calls -= 1
        self.rewards.append(self.reward.process.remote(groups))

    def on_other(self, ref: Any) -> None:
        self.rewards.remove(ref)
        r = self._collect(ref)
        if self._fill is None:
            self.carry.append(r)
            return
        self._fill["results"].append(r)
        self._fill["fresh"] += r.fresh_kept(self._fill["min_version"])

    def _collect(self, ref: Any) -> RoundResult:
        r: RoundResult = ray.get(ref)
        self.pending_samples -= r.samples
        self.scored += r.samples
        self.kept += r.kept_samples
        return r

    # ------------------------------------------------------------------ what the driver calls
    def fill(self, pool: Any, draw: Callable[[int], Optional[List[PromptRequest]]], fresh: Callable[[], int], need: int,
             min_version: int) -> Dict[str, Any]:
        """Generation until the buffer holds `need` samples of version >= min_version. `draw(rounds)` gives the next
        prompt batch or None (the rounds cap, the data's end). Returns the results and the number of batches drawn."""
        while self.rewards:  # scored groups already in the buffer must not be counted twice below
            self.carry.append(self._collect(self.rewards.pop(0)))
        results, self.carry = self.carry, []
        self._fill = {"draw": draw, "need": need, "min_version": min_version, "rounds": 0, "results": results, "fresh": fresh()}
        try:
            pool.run(self)
            return {"results": results, "rounds": self._fill["rounds"]}
        finally:
            self._fill = None

    def drain(self, pool: Any) -> List[RoundResult]:
        """Every micro-batch drawn is generated and scored, and its groups are in the buffer (before a checkpoint, and
        at the end of a run): the results wait for the next fill, which reports them."""
        pool.run(self)
        return self.carry
