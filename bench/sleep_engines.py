"""Engines that cost no CPU, for the scaling benchmark: one async Ray actor serves any number of engine lanes, each
call answering like bench/zero_mock.py and then sleeping (asyncio) for the mock's latency model, stragglers included.
64 engines are then 64 concurrent sleeps, not 64 processes fighting over 2 cores, so what is measured is dispatch:
how long a round takes against the work the engines had to do. Every call is logged (lane, delay, group keys) so
the benchmark can compute the ideal makespan of exactly the groups that trained.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from typing import Any, Dict, List

import ray

from actors.rounds import BarrierRound
from bench.zero_mock import ZeroCostMock
from embrl.rollout.mock import MockBackend
from embrl.samples import SamplingParams


@ray.remote(num_cpus=0, max_concurrency=4096)
class SleepEnginePool:
    def __init__(self, mock_cfg: Any, max_new_tokens: int, answers: str = "fixed"):
        self.cfg, self.params = mock_cfg, SamplingParams(max_new_tokens=max_new_tokens)
        # fixed: bench/zero_mock.py's two answers; policy: the mock policy (plans drawn at its per-prompt accuracy,
        # which grows with the version: the curriculum), without a tokenizer
        self.kind = answers
        self.lanes: Dict[int, Any] = {}
        self.locks: Dict[int, asyncio.Lock] = {}
        self.version = 0
        self.log: List[Dict[str, Any]] = []

    async def generate(self, lane: int, requests):
        b = self.lanes.get(lane)
        if b is None:
            if self.kind == "fixed":
                b = ZeroCostMock(self.cfg)
            else:  # the policy's own wait would block this actor's event loop: it sleeps here instead
                b = MockBackend(dataclasses.replace(self.cfg, latency_base_s=0.0, latency_per_token_s=0.0, straggler_prob=0.0))
                b.clock = ZeroCostMock(self.cfg)
            self.lanes[lane] = b
        lock = self.locks.setdefault(lane, asyncio.Lock())
        async with lock:  # a lane runs one call at a time, the next waiting in its queue, as a real engine actor does
            b.version = self.version  # the version a call starts with is the one its groups carry, as on a real engine
            if self.kind == "fixed":
                groups, tokens = b.answer(requests, self.params, lane)
                delay = b.latency(lane, tokens)
            else:
                groups = b.generate(requests, self.params, lane)
                b.clock.calls += 1
                delay = b.clock.latency(lane, sum(len(s.response_ids) for g in groups for s in g.samples))
            t = time.time()
            if delay > 0:
                await asyncio.sleep(delay)
            self.log.append({"lane": lane, "delay": delay, "start": t, "end": time.time(), "keys": [list(g.key) for g in groups]})
        return groups

    async def reset(self) -> None:
        self.lanes, self.version, self.log, self.locks = {}, 0, [], {}

    async def set_version(self, version: int) -> None:
        self.version = version

    async def lane_version(self, lane: int) -> int:
        return self.version

    async def calls(self) -> List[Dict[str, Any]]:
        return list(self.log)


class _Method:
    def __init__(self, fn):
        self.remote = fn


class Lane:
    """What the driver holds for one engine: `generate.remote(chunk)` and `version.remote()`, routed to the pool."""

    def __init__(self, pool, lane: int):
        self.generate = _Method(lambda chunk: pool.generate.remote(lane, chunk))
        self.version = _Method(lambda: pool.lane_version.remote(lane))


class StaticSplitRound(BarrierRound):
    """The scaling benchmark's baseline: micro-batch j belongs to engine j % n (a fixed split, as without a pool that
    dispatches to whichever engine is free). Whole groups only."""

    def __init__(self, cfg, reward, prompts, history=None):
        super().__init__(cfg, reward, prompts, history)
        if self.k:
            raise ValueError("the static split takes whole groups only (experimental.partial_group=0)")
        self.own = None  # engine -> its micro-batches, made once the pool says how many engines there are

    def _remaining(self) -> int:
        return sum(map(len, self.own.values())) if self.own is not None else len(self.queue)

    def dispatch(self, pool) -> None:
        if self.own is None:
            n = len(pool.engines)
            self.own, self.queue = {i: self.queue[i::n] for i in range(n)}, []
        for i in pool.free():
            if self.own[i]:
                pool.generate(i, self.own[i].pop(0), self)
                self.calls += 1

    def on_lost(self, call) -> None:
        self.calls -= 1
        self.own[call.engine].insert(0, call.work)


def lean_actors(cfg, answers: str = "fixed"):
    """The buffer, the reward worker and the engine pool, reusable across lean drivers (reset() between runs)."""
    from actors.reward_buffer import BufferActor, RewardWorker

    buffer = BufferActor.options(num_cpus=0).remote()
    reward = RewardWorker.options(num_cpus=0).remote(cfg, buffer)
    pool = SleepEnginePool.remote(cfg.rollout.mock, cfg.rollout.generate_max_len, answers)
    ray.get([reward.ready.remote(), pool.reset.remote()])
    return buffer, reward, pool


def lean_driver(cfg, engines: int, actors=None):
    """An RFTDriver with the buffer, the reward worker and `engines` sleeping lanes in its engine pool, and no
    learner: enough for fill_round / generate_round / collect_round. `d.lanes` is the SleepEnginePool actor.
    `actors` from lean_actors (reset here), or new ones."""
    from collections import Counter

    from actors.driver import RFTDriver
    from actors.engine_pool import EnginePool
    from actors.experimental.stream import Stream

    d = RFTDriver(cfg)
    d.buffer, d.reward, d.lanes = actors or lean_actors(cfg)
    ray.get([d.lanes.reset.remote(), d.buffer.load_state_dict.remote({"groups": [], "total_in": 0, "total_out": 0})])
    d.counters = Counter()
    d.pool = EnginePool(cfg, d.model_path, [], d.counters, engines=[Lane(d.lanes, i) for i in range(engines)])
    if cfg.experimental.stream:
        d.stream = Stream(cfg, d.reward)
    return d


def shutdown_lean(actors) -> None:
    for a in actors:
        ray.kill(a)


def lean_train(d, steps: int) -> List[Dict[str, Any]]:
    """The driver's synchronous loop without a learner: collect_round (fill, drop stale groups, take a round), then
    "train" by moving the engines to the next version (the mock policy learns by version alone). Returns, per step,
    the original accuracy of what the step generated (None when it generated nothing) and the round's groups."""
    from actors.driver import FilterStarvation
    from embrl.metrics import mean

    out = []
    for _ in range(steps):
        try:
            got = d.collect_round()
        except FilterStarvation:  # the arm's filter kept nothing: its run ends here
            got = None
        if got is None:
            break
        gen, groups, _ = got
        d.counters["samples_trained"] += sum(len(g.samples) for g in groups)
        d.trained_groups += [{"step": d.step + 1, "key": list(g.key), "version": g.policy_version, "samples": len(g.samples),
                              "metric": g.metric} for g in groups]
        acc = [a for r in gen.results for a in r.stats["accuracy_original"]]
        out.append({"step": d.step + 1, "accuracy_original": mean(acc) if acc else None, "groups": len(groups)})
        d.step += 1
        d.version += 1
        ray.get(d.lanes.set_version.remote(d.version))
    return out
