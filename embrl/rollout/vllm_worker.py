"""Methods added to every vLLM worker (`worker_extension_cls`): joining the learner's weight-update group,
receiving broadcasts or IPC handles with the same functions the hf engine uses (embrl/learner/weight_sync.py; NCCL
and CUDA IPC on GPUs, gloo and shared memory on CPU), and a digest of the loaded weights for tests."""

from __future__ import annotations

from typing import Any, Dict, List


def _model(worker):
    runner = worker.model_runner
    return runner.get_model() if hasattr(runner, "get_model") else runner.model


def _device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


class WeightSyncExtension:
    def init_weight_update_group(self, master_address: str, master_port: int, rank_offset: int, world_size: int) -> None:
        from vllm.distributed.parallel_state import get_world_group

        from embrl.learner.weight_sync import BroadcastGroup

        rank = get_world_group().rank + rank_offset
        self._weight_group = BroadcastGroup(master_address, master_port, rank, world_size, _device())

    def _load(self, named: List[tuple]) -> None:
        model = _model(self)
        weights = list(named)
        if getattr(model.config, "tie_word_embeddings", False):
            weights += [("lm_head.weight", t) for n, t in named if n.endswith("embed_tokens.weight")]  # see vllm_backend.with_tied_head
        loaded = model.load_weights(weights=weights)
        if loaded is not None and weights and not loaded:
            raise KeyError(f"vLLM loaded none of the weights it was sent (names such as {weights[0][0]} unknown to it)")

    def receive_weights(self, names_dtypes_shapes: List[tuple]) -> str:
        from embrl.learner.weight_sync import receive_params

        return receive_params(self._weight_group, names_dtypes_shapes, _device(), lambda n, t: self._load([(n, t)]))

    def receive_ipc_handles(self, handles: Dict[str, Any]) -> str:
        from embrl.learner.weight_sync import open_ipc

        return open_ipc(handles, self._load)

    def weights_checksum(self) -> str:
        from embrl.rollout.types import tensor_checksum

        return tensor_checksum(dict(_model(self).named_parameters()))
