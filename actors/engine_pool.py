"""The rollout engines and the one loop that keeps them busy.

Every kind of generation (a round with a barrier, the stream that outlives its fills, online episodes played by env
workers) is a *job* that the pool runs in the same `ray.wait` loop: the job hands micro-batches to the engines the
pool reports free, and hears back each finished call. When an engine's call fails because the engine died, the
pool starts a replacement in its slot (with the weights the others hold, from the weight-sync component) before the
job re-sends the call's work, so no group is lost or counted twice.

A job implements:
    dispatch(pool)       hand work to free engines (pool.generate / pool.track)
    waiting() -> refs    other results it waits for (the reward worker's)
    on_result(call, v)   a call finished with value v
    on_lost(call)        a call failed: its actor died (an engine's is replaced already)
    on_other(ref)        one of waiting()'s refs is ready
    done() -> bool       nothing more to wait for
    idle()               nothing in flight and not done: raise, or return to end the run early
"""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional

import ray

from actors.placement import PlacementError, wait_ready
from actors.rollout_actor import RolloutEngine
from embrl.samples import Group, PromptRequest


@dataclass
class Call:
    engine: int  # the slot whose engine serves it
    handle: Any  # that engine when the call was made (a replacement must not be replaced again for the same death)
    work: Any  # what to send again if it fails
    owner: Any  # the job that hears back
    direct: bool  # a call on the engine itself (its failure is the engine's death), else on an actor using it


class EnginePool:
    def __init__(self, cfg: Any, model_path: str, options: List[Dict[str, Any]], counters: Counter, tokenizer: Any = None,
                 engines: Optional[List[Any]] = None):
        """`engines`: handles to use instead of starting `rollout.num_engines` RolloutEngine actors (benchmarks)."""
        self.cfg, self.model_path, self.options, self.counters, self.tokenizer = cfg, model_path, options, counters, tokenizer
        self.engines = list(engines) if engines is not None else [self._new(i) for i in range(cfg.rollout.num_engines)]
        self.inflight: Dict[Any, Call] = {}
        self.unsynced: set = set()  # replacements that wait for the next weight sync before they may generate
        self._freed = list(range(len(self.engines)))  # a free engine's place in the queue: when it last finished
        self._tick = itertools.count(len(self.engines))
        self.provision: Optional[Callable[[int], Any]] = None  # the weight-sync component: a replacement's weights
        self.check_learner: Callable[[], None] = lambda: None  # a dead node may have taken a learner rank too

    def _new(self, i: int):
        return RolloutEngine.options(**self.options[i]).remote(self.cfg, self.model_path, i, self.tokenizer)

    def ready_refs(self) -> Dict[str, Any]:
        return {f"rollout engine {i}": e.ready.remote() for i, e in enumerate(self.engines)}

    def call_all(self, method: str, *args) -> List[Any]:
        return ray.get([getattr(e, method).remote(*args) for e in self.engines])

    # ------------------------------------------------------------------ who is free
    def busy(self) -> Counter:
        return Counter(c.engine for c in self.inflight.values())

    def usable(self) -> List[int]:
        return [i for i in range(len(self.engines)) if i not in self.unsynced]

    def free(self, depth: int = 1) -> List[int]:
        """Engines that can take another call, each listed once per call it can still take up to `depth`: every free
        engine gets one call before any gets a second, the longest idle first."""
        busy = self.busy()
        order = sorted(self.usable(), key=lambda i: self._freed[i])
        return [i for level in range(depth) for i in order if busy[i] <= level]

    def least_busy(self) -> Optional[int]:
        busy, usable = self.busy(), self.usable()
        return min(usable, key=lambda i: (busy[i], i)) if usable else None

    # ------------------------------------------------------------------ calls
    def generate(self, i: int, chunk: List[PromptRequest], owner: Any) -> None:
        e = self.engines[i]
        self.inflight[e.generate.remote(chunk)] = Call(i, e, chunk, owner, True)

    def track(self, ref: Any, i: int, work: Any, owner: Any) -> None:
        """A call on another actor (an env worker) that uses engine i: it counts towards that engine's load."""
        self.inflight[ref] = Call(i, self.engines[i], work, owner, False)

    def run(self, job: Any) -> None:
        while not job.done():
            job.dispatch(self)
            waiting = list(self.inflight) + list(job.waiting())
            if not waiting:
                return job.idle()
            ref = ray.wait(waiting, num_returns=1)[0][0]
            call = self.inflight.pop(ref, None)
            if call is None:
                job.on_other(ref)
                continue
            self._freed[call.engine] = next(self._tick)
            try:
                value = ray.get(ref)
            except ray.exceptions.RayActorError:
                if call.direct and self.engines[call.engine] is call.handle:
                    self.replace(call.engine)
                call.owner.on_lost(call)
                continue
            if call.direct:
                self._count(value)
            call.owner.on_result(call, value)

    def _count(self, groups: List[Group]) -> None:
        self.counters["groups_generated"] += sum(1 for g in groups if g.samples[0].index == 0)  # a group's rest is no new group
        self.counters["samples_generated"] += sum(len(g.samples) for g in groups)

    # ------------------------------------------------------------------ engines that die
    def replace(self, i: int) -> Any:
        """Starts a new engine in slot i and gives it the weights the others hold (or marks it to wait for the next
        sync); returns what it then holds, (version, fingerprint), or None."""
        self.check_learner()
        self.counters["engines_replaced"] += 1
        for attempt in (1, 2):
            e = self._new(i)
            try:
                wait_ready({f"replacement rollout engine {i}": e.ready.remote()}, self.cfg.rollout.start_timeout_s)
                break
            except PlacementError as err:
                # Ray may schedule it on the dying node before marking that node dead (then cancels it); once the
                # node is known dead the engine's bundle moves to a live node, if one has room
                self.check_learner()
                if attempt == 2:
                    dead = sorted({n["NodeManagerAddress"] for n in ray.nodes() if not n.get("Alive")})
                    raise PlacementError(f"{err}; nodes Ray marked dead: {', '.join(dead) or 'none'}") from err
        print(f"rollout engine {i} replaced on {ray.get(e.node_ip.remote())}", flush=True)
        self.engines[i] = e
        return self.provision(i) if self.provision is not None else (0, "")

    def replace_dead(self) -> None:
        """Engines that died since they last answered, replaced before a collective transfer: a group member that
        is gone would leave learner rank 0 waiting for it."""
        for i, e in enumerate(list(self.engines)):
            try:
                ray.get(e.ready.remote(), timeout=self.cfg.rollout.start_timeout_s)
            except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
                self.replace(i)

    def shutdown(self) -> None:
        for e in self.engines:
            try:
                ray.kill(e)
            except Exception:  # already dead: nothing to stop
                pass
