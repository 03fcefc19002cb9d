"""A rollout engine: one Ray actor around an embrl backend (mock, hf or vllm)."""

from __future__ import annotations

import os
from typing import Any, Dict, List

import ray

from embrl.rollout.types import Group, PromptRequest, SamplingParams


def make_backend(cfg: Any, model_path: str, engine_id: int):
    backend = cfg.rollout.backend
    device = "cuda" if cfg.resources.use_gpu else "cpu"
    if backend == "mock":
        from transformers import AutoTokenizer

        from embrl.rollout.mock import MockBackend

        return MockBackend(cfg.rollout.mock, AutoTokenizer.from_pretrained(model_path))
    if backend == "hf":
        from embrl.rollout.hf import HFBackend

        return HFBackend(model_path, cfg.model, device)
    if backend == "vllm":
        from embrl.rollout.vllm_backend import VLLMBackend

        return VLLMBackend(model_path, cfg, engine_id)
    raise ValueError(f"unknown rollout backend '{backend}'")


@ray.remote
class RolloutEngine:
    def __init__(self, cfg: Any, model_path: str, engine_id: int):
        import torch

        torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
        self.engine_id = engine_id
        self.backend = make_backend(cfg, model_path, engine_id)
        r = cfg.rollout
        self.params = SamplingParams(r.temperature, r.top_p, r.top_k, r.generate_max_len)

    def ready(self) -> int:
        return self.engine_id

    def node_ip(self) -> str:
        return ray.util.get_node_ip_address()

    def generate(self, requests: List[PromptRequest]) -> List[Group]:
        return self.backend.generate(requests, self.params, self.engine_id)

    def update_weights(self, state: Dict[str, Any], version: int) -> int:
        self.backend.load_weights(state, version)
        return self.backend.version

    def init_weight_group(self, master_address: str, master_port: int, rank_offset: int, world_size: int) -> None:
        self.backend.init_weight_group(master_address, master_port, rank_offset, world_size)

    def receive_broadcast(self, meta: List[tuple], version: int) -> int:
        self.backend.receive_broadcast(meta, version)
        return self.backend.version

    def receive_ipc(self, handles: Dict[str, Any], version: int) -> int:
        self.backend.receive_ipc(handles, version)
        return self.backend.version

    def version(self) -> int:
        return self.backend.version

    def weights_checksum(self) -> str:
        return self.backend.weights_checksum()

    def sleep(self) -> None:
        if hasattr(self.backend, "sleep"):
            self.backend.sleep()

    def wake_up(self) -> None:
        if hasattr(self.backend, "wake_up"):
            self.backend.wake_up()
