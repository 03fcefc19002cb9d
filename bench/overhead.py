"""Framework overhead with engines that cost nothing (bench/zero_mock.py, installed in every Ray worker by the
caller): what a sample costs in the driver, the actors, the object store and scoring, and what share of a step is
spent outside model compute when an engine takes a realistic time per micro-batch.
"""

from __future__ import annotations

import pickle
import statistics
import tempfile
import time
from typing import Callable


def _prompts(d, n: int):
    d.feeder.pos = 0
    prompts = []
    while len(prompts) < n:
        batch = d.feeder.next_batch(0)
        if not batch:
            d.feeder.pos = 0
            continue
        prompts += batch
    return prompts[:n]


def bench_overhead(driver_fn: Callable, row: Callable, smoke: bool = False) -> None:
    import ray

    n_prompts, rounds = (16, 2) if smoke else (64, 5)
    d = driver_fn(tempfile.mkdtemp(), "rollout.num_engines=2", f"rft.rollout_batch_size={n_prompts}", "rollout.micro_rollout_batch_size=4",
                  "rollout.mock.latency_base_s=0.0", "rollout.mock.latency_per_token_s=0.0")
    try:
        kind = ray.get(d.engines[0].__ray_call__.remote(lambda self: type(self.backend).__name__))
        if kind != "ZeroCostMock":  # the setup hook did not reach the workers: the figures would include the mock's work
            raise RuntimeError(f"the overhead bench needs bench.zero_mock installed in the Ray workers; the engine runs {kind}")
        prompts = _prompts(d, n_prompts)
        samples = n_prompts * d.cfg.rollout.n_samples_per_prompt
        d.generate_round(prompts[:8])  # warm: actor processes, imports, first calls
        per, score = [], []
        for _ in range(rounds):
            t = time.perf_counter()
            res = d.generate_round(prompts)
            per.append((time.perf_counter() - t) / samples)
            score.append(sum(r.score_seconds for r in res) / samples)
        row("overhead", "round per sample, zero-cost engines", statistics.median(per) * 1e6, "us/sample",
            f"median of {rounds} rounds of {samples} samples, 2 engines, 4 prompts per call")
        row("overhead", "  of it: scoring + filter (reward worker busy)", statistics.median(score) * 1e6, "us/sample", "overlaps the engines' calls")
        chunk = prompts[:4]
        calls = []
        for _ in range(rounds * 2):
            t = time.perf_counter()
            groups = ray.get(d.engines[0].generate.remote(chunk))
            calls.append(time.perf_counter() - t)
        n = sum(len(g.samples) for g in groups)
        row("overhead", "  of it: one engine call (actor + transfer)", statistics.median(calls) / n * 1e6, "us/sample", f"{n} samples per call")
        t = time.perf_counter()
        for _ in range(20):
            blob = pickle.dumps(groups, protocol=5)
            pickle.loads(blob)
        hop = (time.perf_counter() - t) / 20
        row("overhead", "  of it: serialize + deserialize, one hop", hop / n * 1e6, "us/sample",
            f"{len(blob) // n} B/sample; engine->driver->reward->buffer->driver->learner: 5 hops")
    finally:
        d.shutdown()

    # a realistic engine: a micro-batch of 2 prompts x 8 samples takes seconds on a GPU; the learner is the real one
    lat, n_prompts = (0.1, 4) if smoke else (2.0, 16)
    group, engines, mb = (4, 2, 2) if smoke else (8, 2, 2)
    batch = n_prompts * group
    d = driver_fn(tempfile.mkdtemp(), f"rollout.num_engines={engines}", f"rft.rollout_batch_size={n_prompts}", f"rollout.micro_rollout_batch_size={mb}",
                  f"rollout.n_samples_per_prompt={group}", f"rft.train_batch_size={batch}", "rft.micro_train_batch_size=16",
                  f"rollout.mock.latency_base_s={lat}", "rollout.mock.latency_per_token_s=0.0", "filter.enabled=false", "rft.max_steps=3",
                  "checkpoint.save_final=false")
    try:
        d.train_step()  # warm: the learner's first step allocates its optimizer state
        m = d.train_step()
    finally:
        d.shutdown()
    ideal = -(-n_prompts // mb) / engines * lat  # micro-batches x latency / engines
    gen, step = m["time/generate"], m["time/step"]
    compute = ideal + m["time/logprobs"] + m["time/train"]
    row("overhead", f"round outside engine compute ({lat}s/call)", (gen - ideal) / gen, "fraction",
        f"{gen:.2f}s vs ideal {ideal:.2f}s; {n_prompts} prompts x {group}, {mb} per call, {engines} engines")
    row("overhead", f"step outside model compute ({lat}s/call)", (step - compute) / step, "fraction",
        f"step {step:.2f}s: ideal generation {ideal:.2f} + log-probs {m['time/logprobs']:.2f} + train {m['time/train']:.2f}; "
        f"sync {m['time/sync']:.2f}")
