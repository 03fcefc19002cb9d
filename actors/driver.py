"""The single controller of an RFT run: it owns the loop, the actors own the models.

One step (DESIGN.md "One RFT step"): prompts -> engines (whichever is free) -> reward/filter worker -> buffer,
until a training round is full; then old (and reference) log-probs, the GRPO update, versioned weight sync,
metrics and checkpoints.
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import time
from collections import Counter
from typing import Any, Dict, List, Optional, Tuple

import ray

from actors.cluster import init_ray
from actors.learner_group import LearnerGroup, ReferenceModel
from actors.placement import PlacementError, actor_options, create_groups, plan_layout, wait_ready
from actors.reward_buffer import BufferActor, RewardWorker
from actors.rollout_actor import RolloutEngine
from embrl import checkpoint as ckpt
from embrl.buffer import GroupBuffer
from embrl.config import EmbrlConfig, to_dict
from embrl.data.feeder import PromptFeeder
from embrl.learner.weight_sync import check_synced, fingerprint, ipc_owner
from embrl.metrics import MetricsLogger, mean
from embrl.multiturn import trained_values
from embrl.rollout.types import Group, PromptRequest


class FilterStarvation(RuntimeError):
    def __init__(self, message: str, step: Optional[int] = None):
        super().__init__(message)
        self.step = step  # the step that found nothing to train on


def prepare_inputs(cfg: EmbrlConfig) -> str:
    """Before any actor starts: the policy directory (tiny model built if allowed) and the RFT dataset."""
    from embrl.data.rft_dataset import build_rft_dataset
    from embrl.models.tiny import ensure_model

    model_path = ensure_model(cfg)
    if cfg.reward.mode == "offline" and not os.path.isdir(os.path.join(cfg.data.dataset_dir, "hf")):
        if not cfg.data.build_if_missing:
            raise FileNotFoundError(f"'data.dataset_dir' {cfg.data.dataset_dir} holds no dataset; run `embrl data alfred` or set data.build_if_missing=true")
        build_rft_dataset(cfg.data.src, cfg.data.dataset_dir, cfg, tokenizer_path=model_path, progress=False)
    return model_path


class RFTDriver:
    def __init__(self, cfg: EmbrlConfig):
        from embrl.data.rft_dataset import load_rft_dataset

        self.cfg = cfg
        self.model_path = prepare_inputs(cfg)
        self.online = None  # reward.mode=online: the env workers (actors/online_rollout.py), started with the actors
        if cfg.reward.mode == "online":
            from actors.online_rollout import online_rows

            rows, self._online_tasks = online_rows(cfg)  # one row per task: its groups are whole episodes
        else:
            rows = load_rft_dataset(cfg.data.dataset_dir).to_list()
        if cfg.data.max_samples:
            rows = rows[: cfg.data.max_samples]
        r = cfg.rft
        self.feeder = PromptFeeder(rows, r.rollout_batch_size, r.num_episodes, cfg.rollout.n_samples_per_prompt, cfg.data.seed, cfg.rollout.seed, cfg.data.shuffle)
        est = self.feeder.steps_per_episode_estimate(r.train_batch_size) * r.num_episodes
        self.total_steps = min(r.max_steps, est) if r.max_steps else est
        self.out_dir = cfg.logging.output_dir
        self.ckpt_root = cfg.checkpoint.save_dir or os.path.join(self.out_dir, "checkpoints")
        self.step = 0
        self.version = 0
        self.counters = Counter()  # prompts_sent, groups_scored, groups_kept, groups_trained, samples_generated, samples_trained
        self.history: List[Dict[str, Any]] = []
        self.trained_groups: List[Dict[str, Any]] = []  # what reached the learner: uid, filter metric, policy version
        self.stop_requested = False
        self._owns_ray = False
        self._engine_tok = None  # the mock engines' tokenizer, serialized (make_backend)
        self._pgs: Dict[str, Any] = {}
        self.timeline: List[Dict[str, Any]] = []  # generate/train intervals (wall clock): what overlapped what
        self._pool = None  # async mode: one thread that fills the next round while this one trains
        self._pending = None
        self._prefetched: Optional[Dict[str, Any]] = None
        self._synced_state = None  # object-store path: the weights of `version` (a replacement engine gets exactly these)
        self._synced_fp = ""
        self._unsynced: set = set()  # replaced engines that wait for the next sync
        self._group_ready = False
        # rollout.stream: engine calls and reward results that outlive a fill, micro-batches drawn and not yet sent,
        # reward results collected between fills (the next fill reports them), and the pass rate so far
        self._s_inflight: Dict[Any, tuple] = {}
        self._s_rewards: List[Any] = []
        self._s_queue: List[List[PromptRequest]] = []
        self._s_carry: List[Dict[str, Any]] = []
        self._s_pending_samples = 0
        self._s_scored = self._s_kept = 0

    # ------------------------------------------------------------------ actors
    def start(self) -> None:
        cfg = self.cfg
        self._owns_ray = init_ray(cfg)
        self.layout = plan_layout(cfg)
        self._pgs = create_groups(self.layout, cfg.resources.placement_timeout_s)
        self.buffer = BufferActor.options(num_cpus=0).remote()
        self.reward = RewardWorker.options(num_cpus=0).remote(cfg, self.buffer)
        self.engine_opts = actor_options(self.layout, self._pgs, "engine")
        if cfg.rollout.backend == "mock":  # serialized once here: a mock engine then starts without importing transformers
            from embrl.rollout.mock import tokenizer_json

            self._engine_tok = ray.put(tokenizer_json(self.model_path))
        self.engines = [RolloutEngine.options(**self.engine_opts[i]).remote(cfg, self.model_path, i, self._engine_tok)
                        for i in range(cfg.rollout.num_engines)]
        self.learner = LearnerGroup(cfg, self.model_path, self.total_steps, actor_options(self.layout, self._pgs, "actor"))
        self.reference = None
        refs = {"reward worker": self.reward.ready.remote()}
        refs.update({f"rollout engine {i}": e.ready.remote() for i, e in enumerate(self.engines)})
        refs.update({f"learner rank {i}": r for i, r in enumerate(self.learner.ready_refs())})
        if cfg.rft.init_kl_coef > 0:  # beta = 0: no reference is built or run
            opts = actor_options(self.layout, self._pgs, "reference")[0]
            self.reference = ReferenceModel.options(**opts).remote(cfg, self.model_path)
            refs["reference model"] = self.reference.ready.remote()
        if cfg.reward.mode == "online":  # the env workers start beside the other actors
            from actors.online_rollout import OnlineRollout

            self.online = OnlineRollout(self, self._online_tasks)
            refs.update(self.online.ready_refs())
        wait_ready(refs, cfg.rollout.start_timeout_s)
        where = [f"rollout engine {i} on {ip}" for i, ip in enumerate(ray.get([e.node_ip.remote() for e in self.engines]))]
        where += [f"learner rank {i} on {self.learner.node_of(i)}" for i in range(self.learner.world_size)]
        print("placement: " + ", ".join(where), flush=True)

    def shutdown(self) -> None:
        from ray.util.placement_group import remove_placement_group

        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

        if self.online is not None:
            self.online.shutdown()
        actors = list(getattr(self, "engines", []) or []) + list(getattr(getattr(self, "learner", None), "ranks", []))
        actors += [getattr(self, name, None) for name in ("reference", "reward", "buffer")]
        for a in actors:
            if a is not None:
                try:
                    ray.kill(a)
                except Exception:  # already dead: nothing to stop
                    pass
        for pg in self._pgs.values():
            try:
                remove_placement_group(pg)
            except Exception:
                pass
        if self._owns_ray and ray.is_initialized():
            ray.shutdown()

    # ------------------------------------------------------------------ generation
    def _replace_engine(self, i: int) -> Optional[Tuple[int, str]]:
        """An engine died: start a new one in its slot with the weights of the version the others hold. Returns what
        it then holds, or None when it sits out until the next sync (async mode on a broadcast/IPC path, where the
        learner may already be past that version)."""
        self.learner.check_alive()  # the node that took the engine may have taken a learner rank: that ends the run
        self.counters["engines_replaced"] += 1
        for attempt in (1, 2):
            e = RolloutEngine.options(**self.engine_opts[i]).remote(self.cfg, self.model_path, i, self._engine_tok)
            try:
                wait_ready({f"replacement rollout engine {i}": e.ready.remote()}, self.cfg.rollout.start_timeout_s)
                break
            except PlacementError as err:
                # Ray may schedule it on the dying node before marking that node dead (then cancels it); once the
                # node is known dead the engine's bundle moves to a live node, if one has room
                self.learner.check_alive()
                if attempt == 2:
                    dead = sorted({n["NodeManagerAddress"] for n in ray.nodes() if not n.get("Alive")})
                    raise PlacementError(f"{err}; nodes Ray marked dead: {', '.join(dead) or 'none'}") from err
        print(f"rollout engine {i} replaced on {ray.get(e.node_ip.remote())}", flush=True)
        self.engines[i] = e
        self._group_ready = False  # the dead engine's workers are in the broadcast group: every member joins a new one
        if self.version == 0:
            return (0, "")  # it loaded the initial weights itself
        if self._synced_state is None:
            if self.cfg.rft.async_rollout:
                self._unsynced.add(i)
                return None
            state = self.learner.collective("trainable_state")  # sync mode: the learner is at self.version
            self._synced_state, self._synced_fp = ray.put(state), fingerprint(state.items())
        held = ray.get(e.update_weights.remote(self._synced_state, self.version))
        check_synced([held], self.version, self._synced_fp, "replacement")
        return held

    def generate_round(self, prompts: List[PromptRequest]) -> List[Dict[str, Any]]:
        """Micro-batches of prompts go to whichever engine is free; finished groups go to the reward worker. With
        filter.partial_group=k each group's first k samples go first and the rest only for groups the reward worker
        says can still pass; the round ends when every group is decided."""
        mb = self.cfg.rollout.micro_rollout_batch_size
        k, n_full = self.cfg.filter.partial_group, self.cfg.rollout.n_samples_per_prompt
        full = {p.key: p for p in prompts} if k else {}
        if k:
            prompts = [dataclasses.replace(p, n=k) for p in prompts]
        queue = [prompts[i: i + mb] for i in range(0, len(prompts), mb)]
        n = len(self.engines)
        # static: chunk j belongs to engine j % n (the baseline); balanced: the next chunk goes to the first free engine
        own = {i: [c for j, c in enumerate(queue) if j % n == i] for i in range(n)} if self.cfg.rollout.dispatch == "static" else None
        sent = len(queue)
        inflight: Dict[Any, tuple] = {}
        reward_refs: List[Any] = []
        pending: List[Any] = []  # partial groups: reward results that may ask for the rest of some groups
        done_results: Dict[Any, Dict[str, Any]] = {}
        free = [i for i in range(n) if i not in self._unsynced]
        while queue or inflight or pending:
            while queue and free:
                i = free.pop(0)
                if own is not None:
                    if not own[i]:
                        continue
                    chunk = own[i].pop(0)
                    queue.remove(chunk)
                else:
                    chunk = queue.pop(0)
                inflight[self.engines[i].generate.remote(chunk)] = (i, chunk)
            if not inflight and not pending:
                raise RuntimeError(f"no rollout engine can take the remaining {len(queue)} micro-batches: engines "
                                   f"{sorted(self._unsynced)} were replaced and wait for the next weight sync")
            done, _ = ray.wait(list(inflight) + pending, num_returns=1)
            if done[0] not in inflight:  # a reward result of partly drawn groups: the ones worth finishing
                pending.remove(done[0])
                res = done_results[done[0]] = ray.get(done[0])
                rest = [dataclasses.replace(full[tuple(key)], n=n_full - k, start=k) for key in res["continued"]]
                chunks = [rest[j: j + mb] for j in range(0, len(rest), mb)]
                queue[:0] = chunks  # first: they finish groups already half paid for
                if own is not None:
                    busy = {j for j, _ in inflight.values()}
                    for c in chunks:
                        j = sent % n
                        own[j].insert(0, c)
                        sent += 1
                        if j not in busy and j not in free and j not in self._unsynced:
                            free.append(j)  # it had run out of micro-batches of its own and left the free list
                continue
            i, chunk = inflight.pop(done[0])
            try:
                groups: List[Group] = ray.get(done[0])
            except ray.exceptions.RayActorError:
                self._replace_engine(i)
                queue.insert(0, chunk)  # re-sent once, so no group is lost or counted twice
                if own is not None:
                    own[i].insert(0, chunk)
                if i not in self._unsynced:
                    free.append(i)
                continue
            free.append(i)
            self.counters["groups_generated"] += sum(1 for g in groups if g.samples[0].index == 0)
            self.counters["samples_generated"] += sum(len(g.samples) for g in groups)
            ref = self.reward.process.remote(groups)
            reward_refs.append(ref)
            if k:
                pending.append(ref)
        rest = [r for r in reward_refs if r not in done_results]
        done_results.update(zip(rest, ray.get(rest)))
        return [done_results[r] for r in reward_refs]

    def _draw(self, version: int, rounds: int) -> Optional[List[PromptRequest]]:
        """The next prompt batch, or None when the round cap or the end of the data ends the fill."""
        if rounds >= self.cfg.rft.max_generation_rounds or self.feeder.exhausted:
            return None
        prompts = self.feeder.next_batch(version)
        if not prompts:
            return None
        self.counters["prompts_sent"] += len(prompts)
        return prompts

    def fill_round(self, version: int, train_version: int) -> Dict[str, Any]:
        """Dynamic sampling: generation rounds until the buffer holds a training round (or the cap). `version` is
        the policy the engines hold; `train_version` the learner's when the round trains (one more in async mode):
        only groups the staleness bound will still admit then count towards the round."""
        if self.cfg.rollout.stream:
            return self._fill_stream(version, train_version)
        need = self.cfg.rft.train_batch_size
        min_version = train_version - self.cfg.rft.max_staleness
        results, rounds = [], 0
        t0 = time.time()
        while ray.get(self.buffer.fresh_samples.remote(min_version)) < need:
            prompts = self._draw(version, rounds)
            if prompts is None:
                break
            round_results = (self.online.generate_round if self.online is not None else self.generate_round)(prompts)
            if self.cfg.filter.skip_rounds > 0:
                self.feeder.mark_filtered([u for r in round_results for u in r["rejected_uids"]], self.cfg.filter.skip_rounds)
            results += round_results
            rounds += 1
        t1 = time.time()
        self.timeline.append({"phase": "generate", "version": version, "start": t0, "end": t1})
        return {"results": results, "rounds": rounds, "generate_seconds": t1 - t0, "exhausted": self.feeder.exhausted,
                "prompts_skipped": self.feeder.skipped}

    # ------------------------------------------------------------------ streaming (rollout.stream=true)
    def _stream_dispatch(self, engine: int, chunk: List[PromptRequest]) -> None:
        self._s_inflight[self.engines[engine].generate.remote(chunk)] = (engine, chunk)
        self._s_pending_samples += sum(r.n for r in chunk)

    def _stream_event(self, ref: Any, min_version: int) -> Optional[Dict[str, Any]]:
        """One finished call: an engine's groups go to the reward worker; a reward result comes back (returned)."""
        if ref in self._s_inflight:
            i, chunk = self._s_inflight.pop(ref)
            try:
                groups: List[Group] = ray.get(ref)
            except ray.exceptions.RayActorError:
                self._s_pending_samples -= sum(r.n for r in chunk)
                self._replace_engine(i)
                self._s_queue.insert(0, chunk)  # re-sent once, so no group is lost or counted twice
                return None
            self.counters["groups_generated"] += len(groups)
            self.counters["samples_generated"] += sum(len(g.samples) for g in groups)
            self._s_rewards.append(self.reward.process.remote(groups))
            return None
        self._s_rewards.remove(ref)
        r = ray.get(ref)
        self._s_pending_samples -= r["samples"]
        self._s_scored += r["samples"]
        self._s_kept += r["kept_samples"]
        if self.cfg.filter.skip_rounds > 0:
            self.feeder.mark_filtered(r["rejected_uids"], self.cfg.filter.skip_rounds)
        return r

    def _fill_stream(self, version: int, train_version: int) -> Dict[str, Any]:
        """Dynamic sampling without a round barrier: the fill ends as soon as the buffer holds a training round of
        groups the staleness bound admits, and the engines' last micro-batches go on (their groups, tagged with the
        version that generated them, enter the buffer for the next round). Free engines keep taking micro-batches,
        of this round or the next, while the expected kept samples (fresh, plus what is in flight at the pass rate so
        far) stay under two rounds; drawing from the feeder stops at the rounds cap, as in the barrier fill. Each
        engine holds up to rollout.stream_depth calls (the next one waits in its queue, so it starts without a round
        trip through the driver)."""
        need = self.cfg.rft.train_batch_size
        min_version = train_version - self.cfg.rft.max_staleness
        t0 = time.time()
        while self._s_rewards:  # scored groups already in the buffer must not be counted twice below
            self._s_carry.append(self._stream_event(self._s_rewards[0], min_version))
        results, self._s_carry = self._s_carry, []
        fresh = ray.get(self.buffer.fresh_samples.remote(min_version))
        rounds = 0
        n = len(self.engines)
        depth = self.cfg.rollout.stream_depth
        while fresh < need:
            rate = self._s_kept / self._s_scored if self._s_scored else 1.0
            busy = Counter(i for i, _ in self._s_inflight.values())
            # round-robin over depth levels: every free engine gets one call before any gets a second
            for i in [i for level in range(depth) for i in range(n) if busy[i] <= level]:
                if i in self._unsynced or fresh + rate * self._s_pending_samples >= 2 * need:
                    continue
                if not self._s_queue:
                    prompts = self._draw(version, rounds)
                    if prompts is None:
                        break
                    rounds += 1
                    mb = self.cfg.rollout.micro_rollout_batch_size
                    self._s_queue += [prompts[j: j + mb] for j in range(0, len(prompts), mb)]
                self._stream_dispatch(i, self._s_queue.pop(0))
            waiting = list(self._s_inflight) + self._s_rewards
            if not waiting:
                break  # nothing more can arrive: the rounds cap or the data's end
            done, _ = ray.wait(waiting, num_returns=1)
            r = self._stream_event(done[0], min_version)
            if r is not None:
                results.append(r)
                fresh += sum(c for v, c in r["kept_by_version"] if v >= min_version)
        t1 = time.time()
        self.timeline.append({"phase": "generate", "version": version, "start": t0, "end": t1})
        return {"results": results, "rounds": rounds, "generate_seconds": t1 - t0, "exhausted": self.feeder.exhausted and not self._s_queue,
                "prompts_skipped": self.feeder.skipped}

    def drain_stream(self) -> List[Dict[str, Any]]:
        """Every micro-batch drawn is generated and scored, and its groups are in the buffer (before a checkpoint, and
        at the end of a run): the reward results wait for the next fill, which counts them."""
        if not self.cfg.rollout.stream:
            return []
        n = len(self.engines)
        while self._s_queue or self._s_inflight or self._s_rewards:
            busy = {i for i, _ in self._s_inflight.values()}
            for i in range(n):
                if self._s_queue and i not in busy and i not in self._unsynced:
                    self._stream_dispatch(i, self._s_queue.pop(0))
            waiting = list(self._s_inflight) + self._s_rewards
            if not waiting:
                raise RuntimeError(f"no rollout engine can take the remaining {len(self._s_queue)} micro-batches")
            done, _ = ray.wait(waiting, num_returns=1)
            r = self._stream_event(done[0], -1)
            if r is not None:
                self._s_carry.append(r)
        return self._s_carry

    def _take_fill(self) -> Dict[str, Any]:
        """The round generated while the previous one trained (async mode), else one generated now."""
        if self._prefetched is not None:
            gen, self._prefetched = self._prefetched, None
            return gen
        return self.fill_round(self.version, self.version)

    def _start_prefetch(self) -> None:
        from concurrent.futures import ThreadPoolExecutor

        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="embrl-prefetch")
        # engines hold `version` until this fill ends: the sync that follows training waits for it, so every group
        # of the next round is exactly one version behind the learner that trains on it (and runs are reproducible)
        self._pending = self._pool.submit(self.fill_round, self.version, self.version + 1)

    def _finish_prefetch(self) -> float:
        if self._pending is None:
            return 0.0
        t = time.time()
        self._prefetched = self._pending.result()
        self._pending = None
        return time.time() - t

    # ------------------------------------------------------------------ one step
    def train_step(self) -> Optional[Dict[str, Any]]:
        cfg = self.cfg
        t_step = time.time()
        gen = self._take_fill()
        stale = ray.get(self.buffer.drop_stale.remote(self.version - cfg.rft.max_staleness))
        self.counters["groups_stale_dropped"] += stale["groups"]
        self.counters["samples_stale_dropped"] += stale["samples"]
        groups: List[Group] = ray.get(self.buffer.pop_round.remote(cfg.rft.train_batch_size))
        results = gen["results"]
        scored = sum(r["groups"] for r in results)
        self._count(results)
        if not groups:
            if gen["exhausted"] and not results:
                return None  # the data ran out
            raise FilterStarvation(
                f"the accuracy filter kept 0 of {scored} prompt groups in {gen['rounds']} generation rounds "
                f"('rft.max_generation_rounds'={cfg.rft.max_generation_rounds}); training is starved. Widen "
                f"'filter.lower'/'filter.upper' (now {cfg.filter.lower}/{cfg.filter.upper}), change 'filter.metric', "
                f"start from a better policy (SFT), or set filter.enabled=false", step=self.step + 1)
        if cfg.rft.async_rollout and self.step + 1 < self.total_steps:  # also when stopping: the checkpoint keeps it
            self._start_prefetch()
        samples = [s for g in groups for s in g.samples]
        if self._sleep_engines():  # generation is over until the update: the colocated learner takes the memory
            ray.get([e.sleep.remote() for e in self.engines])
        t = time.time()
        mb = cfg.rollout.micro_rollout_batch_size
        ref_ref = self.reference.logprobs.remote(samples, mb) if self.reference is not None else None
        old = self.learner.logprobs(samples, cfg.rft.micro_train_batch_size)
        ref = ray.get(ref_ref) if ref_ref is not None else None
        logprob_s = time.time() - t
        t = time.time()
        train_stats = self.learner.train_round(samples, old, ref, cfg.rft.micro_train_batch_size)
        train_s = time.time() - t
        self.timeline.append({"phase": "train", "version": self.version, "start": t, "end": t + train_s})
        wait_s = self._finish_prefetch()
        t = time.time()
        self.version += 1
        self.sync_weights()
        sync_s = time.time() - t
        self.trained_groups += [{"step": self.step + 1, "uid": g.uid, "key": list(g.key), "metric": g.metric, "version": g.policy_version,
                                 "samples": len(g.samples)} for g in groups]
        self.counters["groups_trained"] += len(groups)
        self.counters["samples_trained"] += len(samples)
        self.step += 1
        timing = {"generate": gen["generate_seconds"], "logprobs": logprob_s, "train": train_s, "sync": sync_s, "wait_generation": wait_s,
                  "step": time.time() - t_step}
        m = self._metrics(gen, results, groups, samples, old, train_stats, timing)
        m["buffer/stale_dropped"] = stale["groups"]
        if self.online is not None:
            m.update(self.online.metrics(samples))
        m.update(getattr(self, "_sync_check", {}))
        return m

    def _count(self, results: List[Dict[str, Any]]) -> None:
        self.counters["groups_scored"] += sum(r["groups"] for r in results)
        self.counters["groups_kept"] += sum(r["kept"] for r in results)
        self.counters["samples_scored"] += sum(r["samples"] for r in results)
        self.counters["samples_kept"] += sum(r["kept_samples"] for r in results)
        self.counters["groups_early_dropped"] += sum(r.get("early_dropped", 0) for r in results)

    def _sync_path(self) -> str:
        """`rollout.sync_backend` for every engine: broadcast ("nccl": NCCL on GPUs, gloo on CPU), "ipc" (CUDA IPC
        or shared memory) or "object_store"; one code path whatever the device."""
        return self.cfg.rollout.sync_backend

    def _init_broadcast_group(self) -> None:
        """Learner rank 0 + every engine worker (TP ranks included) in one group, rank 0 the learner, which binds the
        rendezvous on its own node (the address and port come from there, not from the driver's host)."""
        tp = self.cfg.rollout.tensor_parallel_size
        world = 1 + len(self.engines) * tp
        addr, port = ray.get(self.learner.ranks[0].node_address.remote())  # rank 0 binds it: its node, its free port
        refs = [e.init_weight_group.remote(addr, port, 1 + i * tp, world) for i, e in enumerate(self.engines)]
        refs.append(self.learner.ranks[0].init_weight_group.remote(addr, port, world))
        ray.get(refs)
        self._group_ready = True

    def _replace_dead_engines(self) -> None:
        """Engines that died since they last answered are replaced before a collective transfer: a group member that
        is gone would leave learner rank 0 waiting for it."""
        for i, e in enumerate(list(self.engines)):
            try:
                ray.get(e.ready.remote(), timeout=self.cfg.rollout.start_timeout_s)
            except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
                self._replace_engine(i)

    def _broadcast(self) -> Tuple[str, List[Tuple[int, str]]]:
        """The broadcast path; an engine that dies during it is replaced and the whole transfer redone once, in a new
        group (the version is not yet in use, so nothing is trained or sampled twice)."""
        for attempt in (1, 2):
            self._replace_dead_engines()
            try:
                if not self._group_ready:
                    self._init_broadcast_group()
                meta = ray.get(self.learner.ranks[0].weight_meta.remote())
                recv = [e.receive_broadcast.remote(meta, self.version) for e in self.engines]
                want = self.learner.collective("broadcast_weights")
                return want, ray.get(recv)
            except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError):
                self._group_ready = False
                if attempt == 2:
                    raise
        raise AssertionError("unreachable")

    def _ipc(self) -> Tuple[str, List[Tuple[int, str]]]:
        """The IPC path: every rank exports (collective under ZeRO-3), engine i opens its own GPU's rank's handles; the
        copies are released whatever happens, and an engine that dies is replaced and the transfer redone once."""
        for attempt in (1, 2):
            self._replace_dead_engines()
            try:
                exports = ray.get([r.export_ipc.remote() for r in self.learner.ranks])
                held = ray.get([e.receive_ipc.remote(exports[ipc_owner(i, len(exports))]["handles"], self.version)
                                for i, e in enumerate(self.engines)])
                return exports[0]["fingerprint"], held
            except (ray.exceptions.RayActorError, ray.exceptions.RayTaskError):
                if attempt == 2:
                    raise
            finally:
                ray.get([r.release_ipc.remote() for r in self.learner.ranks])
        raise AssertionError("unreachable")

    def _sleep_engines(self) -> bool:
        """Colocated engines with sleep mode give their memory to the learner between generation and the update (not
        in async mode, where they generate while the learner trains)."""
        cfg = self.cfg
        return cfg.rollout.enable_sleep and cfg.resources.colocate_all and not cfg.rft.async_rollout

    def sync_weights(self) -> List[Tuple[int, str]]:
        """Learner (ZeRO-3 shards gathered) -> every engine, by the configured path. Each engine answers with the
        version it holds and the fingerprint of the tensors that reached it; anything but the learner's stops the
        run instead of training on a silent non-update."""
        path = self._sync_path()
        if self._sleep_engines():
            ray.get([e.wake_up.remote(["weights"]) for e in self.engines])  # weights back first: the update lands there
        if path != "object_store":
            self._synced_state = None  # it was a replacement's copy of the previous version
        if path == "nccl":
            want, held = self._broadcast()
        elif path == "ipc":
            want, held = self._ipc()
        else:
            state = self.learner.collective("trainable_state")
            want = self._synced_fp = fingerprint(state.items())
            self._synced_state = ray.put(state)
            refs = [e.update_weights.remote(self._synced_state, self.version) for e in self.engines]
            held = []
            for i, ref in enumerate(refs):
                try:
                    held.append(ray.get(ref))
                except ray.exceptions.RayActorError:  # died since the last round: its replacement gets the new weights
                    held.append(self._replace_engine(i))
        if self._sleep_engines():
            ray.get([e.wake_up.remote(["kv_cache"]) for e in self.engines])
        check_synced(held, self.version, want, path)
        self._unsynced.clear()
        if path == "object_store":
            self._sync_check = self._weights_agree()
        return held

    def _weights_agree(self) -> Dict[str, float]:
        """After an object-store sync (CPU, or the GPU fallback): do all learner ranks hold the same weights, and
        every engine the learner's? Checksums only; vLLM's fused parameter layout has other tensors, so its
        engines are left out of the second."""
        full = self.learner.call_all("checksum", False)
        out = {"sync/learner_ranks_agree": float(len(set(full)) == 1)}
        if self.cfg.rollout.backend != "vllm":
            trainable = self.learner.collective("checksum", True)
            engines = ray.get([e.weights_checksum.remote() for e in self.engines])
            out["sync/engines_match_learner"] = float(all(c in (trainable, full[0]) for c in engines))
        return out

    def _metrics(self, gen, results, groups, samples, old, train_stats, timing) -> Dict[str, Any]:
        stats: Dict[str, List[float]] = {}
        reasons = Counter()
        for r in results:
            for k, v in r["stats"].items():
                stats.setdefault(k, []).extend(v)
            reasons.update(r["reasons"])
        scored = sum(r["groups"] for r in results)
        kept = sum(r["kept"] for r in results)
        trained = [s for g in groups for s in g.samples]
        eng_lp = [lp for s in trained for lp in trained_values(s, s.engine_logprobs)]  # planner tokens only (multi-turn)
        own_lp = [lp for s, o in zip(trained, old) for lp in trained_values(s, o)]
        tokens = sum(len(s.response_ids) for s in trained)
        step_s = timing["step"]  # wall clock: in async mode generation overlaps the rest
        m = {
            "train/reward": mean([s.reward for s in trained]),
            "train/accuracy_rewards": mean([s.accuracy_reward for s in trained]),
            "train/format_rewards": mean([s.format_reward for s in trained]),
            "train/response_length": mean([len(s.response_ids) for s in trained]),
            "train/total_length": mean([len(s.prompt_ids) + len(s.response_ids) for s in trained]),
            "train/policy_loss": train_stats.get("policy_loss", 0.0),
            "train/kl": train_stats.get("kl", 0.0),
            "train/actor_lr": train_stats.get("actor_lr", 0.0),
            "train/clip_fraction": train_stats.get("clip_fraction", 0.0),
            "train/approx_kl": train_stats.get("approx_kl", 0.0),
            "train/ratio_mean": train_stats.get("ratio_mean", 1.0),
            "train/ratio_max": train_stats.get("ratio_max", 1.0),
            "train/entropy": train_stats.get("entropy", 0.0),
            "train/grad_norm": train_stats.get("grad_norm", 0.0),
            "train/is_weight_mean": train_stats.get("is_weight_mean", 1.0),
            "train/is_capped_fraction": train_stats.get("is_capped_fraction", 0.0),
            "filter/groups_scored": scored,
            "filter/groups_kept": kept,
            "filter/generation_rounds": gen["rounds"],
            "filter/prompts_skipped": gen["prompts_skipped"],
            "rollout/policy_version": self.version,
            "rollout/logprob_mismatch": (mean(eng_lp) - mean(own_lp)) if eng_lp and all(lp <= 0 for lp in eng_lp) and len(eng_lp) == len(own_lp) else 0.0,
            "time/generate": timing["generate"],
            "time/score": sum(r["score_seconds"] for r in results),
            "time/logprobs": timing["logprobs"],
            "time/train": timing["train"],
            "time/sync": timing["sync"],
            "time/wait_generation": timing["wait_generation"],
            "time/step": step_s,
            "perf/samples_per_s": len(trained) / step_s if step_s else 0.0,
            "perf/tokens_per_s": tokens / step_s if step_s else 0.0,
            "buffer/groups_trained": len(groups),
            "rollout/images_per_sample": mean([len(s.images) for s in trained]),
        }
        m.update({f"buffer/{k}": v for k, v in GroupBuffer.staleness(groups, self.version - 1).items()})
        m.update({f"reasons/{k}": v for k, v in reasons.items()})
        if scored:  # a step served from the buffer alone generated nothing: no mean over generated samples
            m.update({"train/accuracy_rewards_original": mean(stats.get("accuracy_original", [])),
                      "train/reward_original": mean(stats.get("reward", [])),
                      "train/format_rewards_original": mean(stats.get("format_reward", [])),
                      "filter/pass_rate": kept / scored,
                      "filter/generated_per_trained": (sum(len(r["stats"]["reward"]) for r in results) / len(trained)) if trained else 0.0})
        return m

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> str:
        self.drain_stream()  # every micro-batch drawn is in the buffer: the feeder's position and the buffer agree
        tmp = ckpt.tmp_dir(self.ckpt_root, self.step)
        self.learner.call_all("save", tmp, self.model_path)
        state = {
            "step": self.step, "version": self.version, "feeder": self.feeder.state_dict(), "counters": dict(self.counters),
            "buffer": ray.get(self.buffer.state_dict.remote()), "python_rng": list(random.getstate()[1]), "config": to_dict(self.cfg),
            "prefetched": self._prefetched,  # async mode: the next round's generation statistics (its groups are in the buffer)
            "stream_carry": self._s_carry,  # rollout.stream: scored after the last fill; the next one reports them
        }
        with open(os.path.join(tmp, "driver_state.json"), "w") as f:
            json.dump(state, f)
        final = ckpt.finalize(tmp, self.ckpt_root, self.step, {"step": self.step, "version": self.version})
        ckpt.prune(self.ckpt_root, self.cfg.checkpoint.max_keep)
        return final

    def restore(self, path: str) -> None:
        with open(os.path.join(path, "driver_state.json")) as f:
            st = json.load(f)
        self.step, self.version = st["step"], st["version"]
        self.feeder.load_state_dict(st["feeder"])
        self.counters = Counter(st["counters"])
        self._prefetched = st.get("prefetched")
        self._s_carry = st.get("stream_carry", [])
        ray.get(self.buffer.load_state_dict.remote(st["buffer"]))
        self.learner.call_all("load_state", path)
        self.sync_weights()

    # ------------------------------------------------------------------ the loop
    def run(self) -> Dict[str, Any]:
        from tqdm import tqdm

        cfg = self.cfg
        os.makedirs(self.out_dir, exist_ok=True)
        resume = ckpt.resolve_resume(cfg.checkpoint.resume, self.ckpt_root)
        if resume:
            self.restore(resume)
        logger = MetricsLogger(self.out_dir, cfg.logging.tensorboard, cfg.logging.jsonl, purge_step=self.step + 1 if resume else None)
        bar = tqdm(total=self.total_steps, initial=self.step, desc="rft", disable=not cfg.logging.progress_bar, unit="step")
        last_saved = self.step if resume else -1
        try:
            while self.step < self.total_steps and not self.stop_requested:
                m = self.train_step()
                if m is None:
                    break
                self.history.append({"step": self.step, **m})
                if self.step % cfg.logging.log_every == 0:
                    logger.log(self.step, m)
                bar.update(1)
                bar.set_postfix(reward=f"{m['train/reward']:.3f}", acc=f"{m.get('train/accuracy_rewards_original', float('nan')):.3f}",
                                pass_rate=f"{m.get('filter/pass_rate', float('nan')):.2f}")
                if self.step % cfg.checkpoint.save_steps == 0:
                    self.save_checkpoint()
                    last_saved = self.step
        finally:
            bar.close()
            logger.close()
        final = None
        if (cfg.checkpoint.save_final or self.stop_requested) and self.step != last_saved and self.step > 0:
            final = self.save_checkpoint()
        if cfg.rollout.stream:  # what the engines generated past the last round: counted, left in the buffer
            self._count(self.drain_stream())
            self._s_carry = []
        return {"steps": self.step, "policy_version": self.version, "counters": dict(self.counters),
                "checkpoint": final or ckpt.latest_checkpoint(self.ckpt_root), "output_dir": self.out_dir,
                "stopped": bool(self.stop_requested)}


def run_training(cfg: EmbrlConfig) -> Dict[str, Any]:
    driver = RFTDriver(cfg)

    def _stop(signum, frame):  # SIGTERM / `ray job stop`: finish the step, write a checkpoint, shut down
        driver.stop_requested = True

    old = signal.getsignal(signal.SIGTERM)
    try:
        driver.start()
        signal.signal(signal.SIGTERM, _stop)  # after ray.init, which installs its own handler
        summary = driver.run()
        summary["history"] = driver.history
        return summary
    finally:
        signal.signal(signal.SIGTERM, old)
        driver.shutdown()


def print_summary(summary: Dict[str, Any]) -> None:
    hist = summary.get("history", [])
    if not hist:
        print("no step ran")
        return
    cols = [("step", "step", "{:>4}"), ("reward", "train/reward", "{:>7.3f}"), ("acc", "train/accuracy_rewards", "{:>6.3f}"),
            ("acc_orig", "train/accuracy_rewards_original", "{:>8.3f}"), ("format", "train/format_rewards", "{:>6.3f}"),
            ("pass", "filter/pass_rate", "{:>5.2f}"), ("loss", "train/policy_loss", "{:>8.4f}"), ("gen_s", "time/generate", "{:>6.2f}"),
            ("lp_s", "time/logprobs", "{:>5.2f}"), ("train_s", "time/train", "{:>7.2f}"), ("sync_s", "time/sync", "{:>6.2f}")]
    print(" ".join(f"{c[0]:>{len(c[2].format(0) if 'd' in c[2] else c[2].format(0.0))}}" for c in cols))
    for h in hist:
        print(" ".join(c[2].format(h.get(c[1], float("nan"))) for c in cols))
    totals = {k: sum(h[k] for h in hist) for k in ("time/generate", "time/logprobs", "time/train", "time/sync", "time/step")}
    print("time per phase (s): " + ", ".join(f"{k.split('/')[1]} {v:.2f}" for k, v in totals.items()))
    print(f"checkpoint: {summary.get('checkpoint')}  logs: {summary.get('output_dir')}")


def run_dry_run(cfg: EmbrlConfig) -> Dict[str, Any]:
    t0 = time.time()
    summary = run_training(cfg)
    print_summary(summary)
    print(f"dry run finished in {time.time() - t0:.1f} s")
    return summary
