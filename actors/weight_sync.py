"""Learner -> engines after every update, by `rollout.sync_backend`; every transport and its checks live here.

- "nccl": learner rank 0 and every engine worker in one broadcast group (NCCL on GPUs, gloo on CPU);
- "ipc": every learner rank exports its (gathered) parameters behind handles its colocated engine opens (CUDA IPC on
  GPUs, shared memory on CPU);
- "object_store": the learner's trainable state through Ray's object store (CPU, and the GPU fallback).

Each engine answers with the version it now holds and the fingerprint of the tensors that reached it; anything but
the learner's stops the run instead of sampling from weights the learner never had. The same component gives a
replacement engine the weights of the version the others hold. The tensor-level code (both sides) is in
embrl/learner/weight_sync.py; the engine side of each transport in embrl/rollout/receiver.py and vllm_worker.py.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Dict, List, Optional, Tuple

import ray

from embrl.errors import RunError
from embrl.learner.weight_sync import check_synced, combine_fingerprints, fingerprint, ipc_owner

Held = Tuple[int, str]  # (version, fingerprint) an engine reports


def engines_sleep(c: Any) -> bool:
    """Colocated engines with sleep mode give their memory to the learner between generation and the update (not
    in async mode, where they generate while the learner trains), and while it loads at the start."""
    return bool(c.rollout.enable_sleep and c.resources.colocate_all and not c.rft.async_rollout)


class WeightSyncTimeout(RunError):
    pass


def bounded_transfer(named_refs: Dict[str, Any], timeout_s: float, path: str,
                     on_error: Callable[[str], None] = lambda name: None) -> Dict[str, Any]:
    """Every side of one collective transfer (learner ranks and engines), each answer by name. The first side that
    fails fails the transfer at once, with its own error: the others may be waiting in a broadcast for a peer that
    left, which NCCL never times out. No side may take longer than `timeout_s` ('rollout.sync_timeout_s').
    `on_error(name)` runs before a failure is raised (the learner group turns a dead rank into LearnerLost)."""
    deadline = time.time() + timeout_s
    pending = dict(named_refs)
    names = {ref: name for name, ref in pending.items()}
    out: Dict[str, Any] = {}
    while pending:
        ready, _ = ray.wait(list(pending.values()), num_returns=1, timeout=max(0.0, deadline - time.time()))
        if not ready:
            raise WeightSyncTimeout(f"weight sync ({path}) did not finish within {timeout_s:g} s ('rollout.sync_timeout_s'): "
                                    f"still waiting for {', '.join(sorted(pending))}")
        name = names[ready[0]]
        try:
            out[name] = ray.get(ready[0])
        except Exception:
            on_error(name)
            raise
        del pending[name]
    return out


class WeightSync:
    def __init__(self, cfg: Any, pool: Any, learner: Any):
        self.cfg, self.pool, self.learner = cfg, pool, learner
        self.path = cfg.rollout.sync_backend
        self.version = 0  # what every engine holds
        self._state = None  # object-store path: the weights of `version` (a replacement engine gets exactly these)
        self._fp = ""
        self._group_ready = False
        self.check: Dict[str, float] = {}  # after an object-store sync: do ranks and engines agree (metrics)
        self.emptied: List[float] = []  # when the learner ranks last emptied their caches before a wake-up
        self.ipc_plan: Dict[str, Any] = {}  # the last IPC sync's buckets (count, largest, total bytes)
        pool.provision = self.provision

    @property
    def sleeps(self) -> bool:
        return engines_sleep(self.cfg)

    def sleep(self) -> None:
        if self.sleeps:
            self.pool.call_all("sleep")

    def empty_learner_cache(self) -> None:
        """Before sleeping engines wake: the learner ranks' cached blocks go back to the GPU (when: `emptied`)."""
        self.emptied.append(max(self.learner.call_all("empty_cache")))

    # ------------------------------------------------------------------ every engine, after an update
    def sync(self, version: int) -> List[Held]:
        self.version = version  # the learner's now: an engine replaced during the transfer gets exactly these weights
        if self.sleeps:
            self.empty_learner_cache()
            self.pool.call_all("wake_up", ["weights"])  # weights back first: the update lands there
        if self.path != "object_store":
            self._state = None  # it was a replacement's copy of the previous version
        if self.path == "nccl":
            want, held = self._retried(self._broadcast, version)
        elif self.path == "ipc":
            want, held = self._retried(self._ipc, version)
        else:
            want, held = self._object_store(version)
        if self.sleeps:
            self.empty_learner_cache()  # the last IPC bucket (or broadcast buffer) back to the GPU before the KV cache
            self.pool.call_all("wake_up", ["kv_cache"])
        check_synced(held, version, want, self.path)
        self.pool.unsynced.clear()
        if self.path == "object_store":
            self.check = self._weights_agree()
        return held

    def _retried(self, transfer, version: int) -> Tuple[str, List[Held]]:
        """A collective transfer: an engine that dies during it is replaced and the whole transfer redone once (the
        version is not yet in use, so nothing is trained or sampled twice)."""
        for attempt in (1, 2):
            self.pool.replace_dead()
            try:
                return transfer(version)
            except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError):
                self._group_ready = False
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def _broadcast(self, version: int) -> Tuple[str, List[Held]]:
        if not self._group_ready:
            self._init_group()
        rank0 = self.learner.ranks[0]
        meta = ray.get(rank0.weight_meta.remote())
        refs = {f"rollout engine {i}": e.receive_broadcast.remote(meta, version) for i, e in enumerate(self.pool.engines)}
        refs.update({f"learner rank {r}": a.broadcast_weights.remote() for r, a in enumerate(self.learner.ranks)})
        got = bounded_transfer(refs, self.cfg.rollout.sync_timeout_s, self.path, self._learner_error)
        return got["learner rank 0"], [got[f"rollout engine {i}"] for i in range(len(self.pool.engines))]

    def _learner_error(self, name: str) -> None:
        if name.startswith("learner rank"):
            self.learner.check_alive()  # a rank on a dead node: LearnerLost, naming it

    def _init_group(self) -> None:
        """Learner rank 0 + every engine worker (TP ranks included) in one group, rank 0 the learner, which binds the
        rendezvous on its own node (the address and port come from there, not from the driver's host)."""
        tp = self.cfg.rollout.tensor_parallel_size
        engines = self.pool.engines
        world = 1 + len(engines) * tp
        addr, port = ray.get(self.learner.ranks[0].node_address.remote())
        refs = [e.init_weight_group.remote(addr, port, 1 + i * tp, world) for i, e in enumerate(engines)]
        refs.append(self.learner.ranks[0].init_weight_group.remote(addr, port, world))
        ray.get(refs)
        self._group_ready = True

    def _ipc(self, version: int) -> Tuple[str, List[Held]]:
        """Bucket by bucket ('rollout.ipc_bucket_mib', whole layers): every rank exports the bucket (a collective
        gather under ZeRO-3), engine i opens the handle of the rank on its own GPU and loads it, and the rank frees
        it for the next one; the copies are released whatever happens. The fingerprints of the buckets combine into
        the version's."""
        ranks, engines = self.learner.ranks, self.pool.engines
        timeout = self.cfg.rollout.sync_timeout_s
        deadline = time.time() + timeout
        left = lambda: max(0.0, deadline - time.time())  # noqa: E731  one bound for the whole sync
        try:
            plans = bounded_transfer({f"learner rank {r}": a.ipc_plan.remote(self.cfg.rollout.ipc_bucket_mib)
                                      for r, a in enumerate(ranks)}, left(), self.path, self._learner_error)
            counts = {p["buckets"] for p in plans.values()}
            if len(counts) != 1:
                raise RuntimeError(f"weight sync (ipc): the learner ranks planned different bucket counts {sorted(counts)}")
            self.ipc_plan = plans["learner rank 0"]
            sent: List[str] = []
            n = counts.pop()
            for k in range(n):
                exports = bounded_transfer({f"learner rank {r}": a.export_ipc.remote(k) for r, a in enumerate(ranks)},
                                           left(), self.path, self._learner_error)
                sent.append(exports["learner rank 0"]["fingerprint"])
                refs = {f"rollout engine {i}": e.receive_ipc.remote(exports[f"learner rank {ipc_owner(i, len(ranks))}"]["handles"],
                                                                   version, k, n) for i, e in enumerate(engines)}
                answers = bounded_transfer(refs, left(), self.path)
            # after the last bucket each engine answers the combined fingerprint of what it loaded
            held = [answers[f"rollout engine {i}"] for i in range(len(engines))]
        except BaseException:
            self._release_ipc(quiet=True)  # the first error is the one to report
            raise
        self._release_ipc(quiet=False)
        return combine_fingerprints(sent), held

    def _release_ipc(self, quiet: bool) -> None:
        """Every rank frees its bucket, within a bound: a rank still inside a collective export (its peer failed)
        answers only when that gather ends, so after a failure nobody waits for it."""
        refs = [r.release_ipc.remote() for r in self.learner.ranks]
        done, _ = ray.wait(refs, num_returns=len(refs), timeout=10.0 if quiet else self.cfg.rollout.sync_timeout_s)
        if quiet:
            return
        if len(done) < len(refs):
            raise WeightSyncTimeout(f"weight sync (ipc): {len(refs) - len(done)} learner rank(s) did not free their IPC buffer "
                                    f"within {self.cfg.rollout.sync_timeout_s:g} s ('rollout.sync_timeout_s')")
        ray.get(done)

    def _object_store(self, version: int) -> Tuple[str, List[Held]]:
        self._put_state()
        refs = [e.update_weights.remote(self._state, version) for e in self.pool.engines]
        held: List[Held] = []
        for i, ref in enumerate(refs):
            try:
                held.append(ray.get(ref))
            except ray.exceptions.RayActorError:  # died since the last round: its replacement gets the new weights
                held.append(self.pool.replace(i))
        return self._fp, held

    def _put_state(self) -> None:
        state = self.learner.collective("trainable_state", True)  # rank 0's copy only
        self._state, self._fp = ray.put(state), fingerprint(state.items())

    # ------------------------------------------------------------------ one engine, replaced
    def provision(self, i: int) -> Optional[Held]:
        """A replacement engine in slot i gets the weights of the version the others hold. Returns what it then
        holds, or None when it sits out until the next sync (async mode on a broadcast/IPC path, where the learner
        may already be past that version)."""
        self._group_ready = False  # the dead engine's workers were in the broadcast group: every member joins a new one
        if self.version == 0:
            return (0, "")  # it loaded the initial weights itself
        if self._state is None:
            if self.cfg.rft.async_rollout:
                self.pool.unsynced.add(i)
                return None
            self._put_state()  # sync mode: the learner is at self.version
        held = ray.get(self.pool.engines[i].update_weights.remote(self._state, self.version))
        check_synced([held], self.version, self._fp, "replacement")
        return held

    def _weights_agree(self) -> Dict[str, float]:
        """After an object-store sync (CPU, or the GPU fallback): do all learner ranks hold the same weights, and
        every engine the learner's? Checksums only; vLLM's fused parameter layout has other tensors, so its
        engines are left out of the second."""
        full = self.learner.call_all("checksum", False)
        out = {"sync/learner_ranks_agree": float(len(set(full)) == 1)}
        if self.cfg.rollout.backend != "vllm":
            trainable = self.learner.collective("checksum", True)
            engines = self.pool.call_all("weights_checksum")
            out["sync/engines_match_learner"] = float(all(c in (trainable, full[0]) for c in engines))
        return out
