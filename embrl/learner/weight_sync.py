"""The learner's side of the GPU weight-update paths (the engines' side is `rollout/vllm_worker.py`).

NCCL: learner rank 0 joins a stateless process group with every engine worker (rank 0 is the learner) and
broadcasts trainable parameters one at a time, ZeRO-3 shards gathered per parameter, so peak extra memory is one
parameter. CUDA IPC (colocated): handles of the learner's CUDA tensors, rebuilt on the engine's device.
"""

from __future__ import annotations

import contextlib
from typing import Any, Dict, Iterator, List, Tuple

import torch


class NcclBroadcaster:
    def __init__(self, master_address: str, master_port: int, world_size: int):
        from vllm.distributed.device_communicators.pynccl import PyNcclCommunicator
        from vllm.distributed.utils import StatelessProcessGroup

        pg = StatelessProcessGroup.create(host=master_address, port=master_port, rank=0, world_size=world_size)
        self.comm = PyNcclCommunicator(pg, device=torch.cuda.current_device())

    def broadcast(self, params: Iterator[Tuple[str, torch.Tensor]]) -> None:
        for _, p in params:
            self.comm.broadcast(p.data.contiguous(), src=0, stream=torch.cuda.current_stream())
        torch.cuda.synchronize()


def param_meta(named: List[Tuple[str, torch.Tensor]]) -> List[Tuple[str, str, Tuple[int, ...]]]:
    return [(n, str(p.dtype).replace("torch.", ""), tuple(p.shape)) for n, p in named]


def gathered_params(model: torch.nn.Module, zero_stage: int) -> Iterator[Tuple[str, torch.Tensor]]:
    """Trainable parameters one at a time, each gathered from its ZeRO-3 shards while it is used."""
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if zero_stage == 3:
            import deepspeed

            ctx = deepspeed.zero.GatheredParameters([p], modifier_rank=None)
        else:
            ctx = contextlib.nullcontext()
        with ctx:
            yield name, p


def ipc_handles(model: torch.nn.Module) -> Dict[str, Any]:
    from torch.multiprocessing.reductions import reduce_tensor

    return {n: reduce_tensor(p.detach()) for n, p in model.named_parameters() if p.requires_grad}
