"""A rollout engine: one Ray actor around an embrl backend (mock, hf or vllm)."""

from __future__ import annotations

import os
import time
from collections import deque
from typing import Any, Deque, Dict, List, Optional, Tuple

import ray

from embrl.samples import Group, PromptRequest, SamplingParams


def make_backend(cfg: Any, model_path: str, engine_id: int, tokenizer: Optional[str] = None):
    """`tokenizer`: the mock's tokenizer serialized by the driver (embrl.rollout.mock.tokenizer_json), so that a mock
    engine never imports transformers; without it the engine serializes the model's own."""
    backend = cfg.rollout.backend
    device = "cuda" if cfg.resources.use_gpu else "cpu"
    if backend == "mock":
        from embrl.rollout.mock import MockBackend, bare_tokenizer, tokenizer_json

        return MockBackend(cfg.rollout.mock, bare_tokenizer(tokenizer if tokenizer is not None else tokenizer_json(model_path)))
    if backend == "hf":
        from embrl.rollout.hf import HFBackend

        return HFBackend(model_path, cfg.model, device)
    if backend == "vllm":
        from embrl.rollout.vllm_backend import VLLMBackend

        return VLLMBackend(model_path, cfg, engine_id)
    raise ValueError(f"unknown rollout backend '{backend}'")


@ray.remote
class RolloutEngine:
    def __init__(self, cfg: Any, model_path: str, engine_id: int, tokenizer: Optional[str] = None):
        import torch

        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        self.engine_id = engine_id
        self.events: Deque[str] = deque(maxlen=4096)
        self.times: Deque[Tuple[str, float]] = deque(maxlen=4096)  # the same events with their wall-clock times
        self.backend = make_backend(cfg, model_path, engine_id, tokenizer)
        r = cfg.rollout
        self.params = SamplingParams(r.temperature, r.top_p, r.top_k, r.generate_max_len)
        self.times.append(("loaded", time.time()))  # model and KV cache sized: what a colocated learner must wait for

    def ready(self) -> int:
        return self.engine_id

    def _log(self, event: str) -> None:
        self.events.append(event)  # the call order (sleep/wake/update/generate), which tests read back
        self.times.append((event, time.time()))

    def node_ip(self) -> str:
        return ray.util.get_node_ip_address()

    def generate(self, requests: List[PromptRequest]) -> List[Group]:
        self._log("generate")
        return self.backend.generate(requests, self.params, self.engine_id)

    # each weight path returns what the engine now holds: (version, fingerprint of the tensors that arrived)
    def update_weights(self, state: Dict[str, Any], version: int) -> Tuple[int, str]:
        self._log("update")
        fp = self.backend.load_weights(state, version)
        return self.backend.version, fp

    def init_weight_group(self, master_address: str, master_port: int, rank_offset: int, world_size: int) -> None:
        self.backend.init_weight_group(master_address, master_port, rank_offset, world_size)

    def receive_broadcast(self, meta: List[tuple], version: int) -> Tuple[int, str]:
        self._log("update")
        fp = self.backend.receive_broadcast(meta, version)
        return self.backend.version, fp

    def receive_ipc(self, handles: Dict[str, Any], version: int, bucket: int = 0, buckets: int = 1) -> Tuple[int, str]:
        """Bucket `bucket` of `buckets`; the engine holds `version` once the last is in (before, it answers its old one
        and that bucket's fingerprint; after the last, the combined fingerprint of all)."""
        if bucket == buckets - 1:
            self._log("update")
        fp = self.backend.receive_ipc(handles, version, bucket, buckets)
        return self.backend.version, fp

    def version(self) -> int:
        return self.backend.version

    def weights_checksum(self) -> str:
        return self.backend.weights_checksum()

    def sleep(self) -> None:
        self._log("sleep")
        self.backend.sleep()

    def wake_up(self, tags: List[str]) -> None:
        self._log("wake:" + "+".join(tags))
        self.backend.wake_up(tags)

    def call_log(self) -> List[str]:
        return list(self.events)

    def timed_log(self) -> List[Tuple[str, float]]:
        return list(self.times)
