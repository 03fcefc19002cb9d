"""Methods added to every vLLM worker (`worker_extension_cls`): joining the learner's weight-update group,
receiving NCCL broadcasts or CUDA IPC handles, and a digest of the loaded weights for tests."""

from __future__ import annotations

from typing import Any, Dict, List


def _model(worker):
    runner = worker.model_runner
    return runner.get_model() if hasattr(runner, "get_model") else runner.model


class WeightSyncExtension:
    def init_weight_update_group(self, master_address: str, master_port: int, rank_offset: int, world_size: int) -> None:
        import torch
        from vllm.distributed.device_communicators.pynccl import PyNcclCommunicator
        from vllm.distributed.parallel_state import get_world_group
        from vllm.distributed.utils import StatelessProcessGroup

        rank = get_world_group().rank + rank_offset
        pg = StatelessProcessGroup.create(host=master_address, port=master_port, rank=rank, world_size=world_size)
        self._weight_comm = PyNcclCommunicator(pg, device=torch.cuda.current_device())

    def receive_weights(self, names_dtypes_shapes: List[tuple]) -> None:
        import torch

        for name, dtype, shape in names_dtypes_shapes:
            buf = torch.empty(shape, dtype=getattr(torch, dtype) if isinstance(dtype, str) else dtype, device="cuda")
            self._weight_comm.broadcast(buf, src=0, stream=torch.cuda.current_stream())
            weights = [(name, buf)]
            if name.endswith("embed_tokens.weight") and getattr(_model(self).config, "tie_word_embeddings", False):
                weights.append(("lm_head.weight", buf))  # see vllm_backend.with_tied_head
            _model(self).load_weights(weights=weights)
            del buf
        torch.cuda.synchronize()

    def receive_ipc_handles(self, handles: Dict[str, Any]) -> None:
        import torch

        device = torch.cuda.current_device()
        weights = []
        for name, (rebuild, args) in handles.items():
            args = list(args)
            args[6] = device  # the receiving device index
            weights.append((name, rebuild(*args)))
            if name.endswith("embed_tokens.weight") and getattr(_model(self).config, "tie_word_embeddings", False):
                weights.append(("lm_head.weight", weights[-1][1]))
        _model(self).load_weights(weights=weights)
        torch.cuda.synchronize()

    def weights_checksum(self) -> str:
        from embrl.rollout.types import tensor_checksum

        return tensor_checksum(dict(_model(self).named_parameters()))
