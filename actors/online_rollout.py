"""reward.mode=online on the driver's side: task rows for the feeder, the environment workers, and a generation
round that hands each task group to a free env worker paired with the least busy engine. A group whose worker or
engine dies mid-episode is played again from the start (nothing of it has reached the reward worker), so no episode
is lost or trained twice."""

from __future__ import annotations

import time
from collections import Counter
from typing import Any, Dict, List, Tuple

import ray

from actors.env_worker import EnvWorker
from actors.placement import wait_ready
from embrl.eb_prompts import training_prompt_files
from embrl.online import episode_stats, load_habitat_episodes, load_task_records
from embrl.round_result import RoundResult
from embrl.samples import PromptRequest, Sample

STAT_KEYS = ("generate_seconds", "env_seconds", "turns", "generated_tokens", "episodes")


def online_rows(cfg: Any) -> Tuple[List[Dict[str, Any]], Dict[str, Any]]:
    """Feeder rows and what the env workers need: the built episodes by uid, the prompt template and its examples."""
    o = cfg.online
    if o.domain == "eb_habitat":
        rows, episodes, examples = load_habitat_episodes(o.habitat_src, o.habitat_subset, o.max_tasks, o.habitat_seed)
        return rows, {"episodes": episodes, "template": "eb_habitat", "examples": examples}
    src = o.src or cfg.data.src
    rows, episodes, skipped = load_task_records(src, o.max_tasks, o.protocol)
    if skipped:
        print(f"online: {len(skipped)} of {len(rows) + len(skipped)} trajectories of {src} left out (their episode does not "
              f"build), e.g. {skipped[0]}", flush=True)
    # data.prompt_dir: EmbodiedBench's prompt, as the SFT rows, the offline RFT prompts and `embrl eval` show it
    files = training_prompt_files(cfg.data)
    return rows, {"episodes": episodes, "template": "eb_alfred", "examples": [],
                  "eb_prompt": (files, cfg.data.n_shot) if files is not None else None, "prompt_actions": cfg.data.prompt_actions,
            "list_order": cfg.data.action_list_order}


class OnlineRollout:
    def __init__(self, driver: Any, tasks: Dict[str, Any]):
        self.d = driver
        cfg = driver.cfg
        self._tasks = ray.put(tasks)  # built episodes, once in the object store for every worker
        self.workers = [self._start_worker(j) for j in range(cfg.online.num_env_workers)]
        self.acc: Counter = Counter()  # since the last metrics(): time and sizes of the groups played
        self.generated: List[Dict[str, Any]] = []  # outcomes of every episode generated since then

    def ready_refs(self) -> Dict[str, Any]:
        return {f"env worker {j}": w.ready.remote() for j, w in enumerate(self.workers)}

    def _start_worker(self, j: int):
        cfg = self.d.cfg
        return EnvWorker.options(num_cpus=cfg.online.env_num_cpus).remote(cfg, self.d.model_path, j, self._tasks)

    def generate_round(self, prompts: List[PromptRequest]) -> List[RoundResult]:
        """Each task group goes to a free env worker, paired with the least busy engine, in the engine pool's loop."""
        t0 = time.time()
        job = _EpisodeRound(self, list(prompts))
        self.d.pool.run(job)
        self.acc["wall_seconds"] += time.time() - t0
        return ray.get(job.reward_refs)

    def metrics(self, trained: List[Sample]) -> Dict[str, float]:
        """Throughput of the rounds since the last call (episodes/s and generated tokens/s over their wall time; the
        share of the env workers' time spent in the environment rather than waiting for engines) and outcomes."""
        a, gen = self.acc, self.generated
        wall = a["wall_seconds"]
        busy = a["generate_seconds"] + a["env_seconds"]
        m = {"online/episodes": a["episodes"], "online/episodes_per_s": a["episodes"] / wall if wall else 0.0,
             "online/generated_tokens_per_s": a["generated_tokens"] / wall if wall else 0.0,
             "online/env_time_share": a["env_seconds"] / busy if busy else 0.0,
             "online/turns_per_episode": a["turns"] / a["episodes"] if a["episodes"] else 0.0,
             # raw sums, so a run's totals are exact (bench/run_all.py's online section adds them up)
             "online/generated_tokens": a["generated_tokens"], "online/round_seconds": wall,
             "online/env_seconds": a["env_seconds"], "online/engine_wait_seconds": a["generate_seconds"]}
        if gen:
            m["online/success_rate_original"] = sum(e["success"] for e in gen) / len(gen)
            m["online/progress_original"] = sum(e["progress"] for e in gen) / len(gen)
        m.update(episode_stats(trained))
        self.acc, self.generated = Counter(), []
        return m

    def shutdown(self) -> None:
        for w in self.workers:
            try:
                ray.kill(w)
            except Exception:  # already dead
                pass


class _EpisodeRound:
    """The engine pool's job for one online round: calls are env workers' episodes, each using one engine. A group
    whose worker or engine dies mid-episode is played again from the start."""

    def __init__(self, online: OnlineRollout, queue: List[PromptRequest]):
        self.o, self.d, self.queue = online, online.d, queue
        self.free = list(range(len(online.workers)))
        self.calls = 0
        self.reward_refs: List[Any] = []

    def dispatch(self, pool: Any) -> None:
        while self.queue and self.free:
            i = pool.least_busy()
            if i is None:
                return  # idle() names the engines
            j, req = self.free.pop(0), self.queue.pop(0)
            pool.track(self.o.workers[j].rollout.remote(req, pool.engines[i]), i, (j, req), self)
            self.calls += 1

    def waiting(self) -> List[Any]:
        return []

    def done(self) -> bool:
        return not self.queue and not self.calls

    def idle(self) -> None:
        raise RuntimeError(f"no rollout engine can play the remaining {len(self.queue)} groups: engines "
                           f"{sorted(self.d.pool.unsynced)} were replaced and wait for the next weight sync")

    def on_lost(self, call: Any) -> None:
        """The env worker died mid-episode: a new one plays the group again."""
        self.calls -= 1
        j, req = call.work
        d = self.d
        d.counters["env_workers_replaced"] += 1
        self.o.workers[j] = self.o._start_worker(j)
        wait_ready({f"replacement env worker {j}": self.o.workers[j].ready.remote()}, d.cfg.rollout.start_timeout_s)
        self.queue.insert(0, req)
        self.free.append(j)

    def on_result(self, call: Any, out: Dict[str, Any]) -> None:
        self.calls -= 1
        j, req = call.work
        d = self.d
        self.free.append(j)
        if out.get("engine_lost"):
            if d.pool.engines[call.engine] is call.handle:  # the first report replaces it; the others saw the same death
                d.pool.replace(call.engine)
            d.counters["groups_replayed"] += 1
            self.queue.insert(0, req)
            return
        stats, group = out["stats"], out["group"]
        self.o.acc.update({k: stats[k] for k in STAT_KEYS})
        if group is None:  # its turns never reach the reward worker, which counts everyone else's tokens
            d.counters["groups_dropped_overlong"] += 1
            d.counters["tokens_generated"] += stats["generated_tokens"]
            return
        self.o.generated += [s.episode for s in group.samples]
        d.counters["groups_generated"] += 1
        d.counters["samples_generated"] += len(group.samples)
        self.reward_refs.append(d.reward.process.remote([group]))

    def on_other(self, ref: Any) -> None:
        raise AssertionError("an online round waits on no other results")

