"""Weight updates from the learner to the engines, one code path per transport with the device underneath swapped.

broadcast (`rollout.sync_backend=nccl`): learner rank 0 and every engine worker form a group of their own (rank 0 the
learner); rank 0 sends trainable parameters one at a time (ZeRO-3 shards gathered per parameter, so peak extra memory
is one parameter) and each receiver loads each tensor as it arrives. On GPUs the group is NCCL (vLLM's stateless
PyNccl communicator); on CPU the same functions run over a stateless gloo group.

ipc (`rollout.sync_backend=ipc`, colocated): every learner rank copies the full (gathered) parameters into memory it
keeps until the engines have loaded them, and hands its colocated engine handles to that memory: CUDA IPC handles on
GPUs, a named shared-memory block on CPU.

Every receiver returns a fingerprint of what it received (`Fingerprint`), which the driver compares with the
learner's: a transport that delivered empty or stale tensors stops the run.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
from typing import Any, Callable, Dict, Iterator, List, Sequence, Tuple

import torch

Meta = Tuple[str, str, Tuple[int, ...]]  # name, dtype name, full shape


class Fingerprint:
    """Cheap, exact digest of named tensors: name, dtype, shape and up to `samples` evenly spaced elements of each.
    Equal bytes give equal digests on any device; a tensor that did not change (or arrived empty) does not match."""

    def __init__(self, samples: int = 4096):
        self.h = hashlib.sha256()
        self.samples = samples
        self.count = 0

    def update(self, name: str, t: torch.Tensor) -> None:
        flat = t.detach().reshape(-1)
        n = flat.numel()
        if n > self.samples:
            # integer positions: a float32 linspace rounds numel - 1 up to numel above 2^25 elements (an embedding)
            idx = torch.arange(self.samples, device=flat.device, dtype=torch.int64) * (n - 1) // (self.samples - 1)
            flat = flat[idx]
        self.h.update(f"{name}|{str(t.dtype)}|{tuple(t.shape)}|".encode())
        self.h.update(flat.to(torch.float64).cpu().numpy().tobytes())
        self.count += 1

    def hexdigest(self) -> str:
        return f"{self.count}:{self.h.hexdigest()[:16]}"


def fingerprint(named: Iterator[Tuple[str, torch.Tensor]]) -> str:
    """In the order given: the learner's parameter order, which every transport keeps."""
    fp = Fingerprint()
    for n, t in named:
        fp.update(n, t)
    return fp.hexdigest()


# ---------------------------------------------------------------------------------------------- parameters
def full_shape(p: torch.Tensor) -> Tuple[int, ...]:
    """A ZeRO-3 parameter's own shape is its (empty) partition's; `ds_shape` is the real one."""
    return tuple(getattr(p, "ds_shape", p.shape))


def param_meta(named: List[Tuple[str, torch.Tensor]]) -> List[Meta]:
    return [(n, str(p.dtype).replace("torch.", ""), full_shape(p)) for n, p in named]


def gathered_params(model: torch.nn.Module, zero_stage: int) -> Iterator[Tuple[str, torch.Tensor]]:
    """Trainable parameters one at a time, each gathered from its ZeRO-3 shards while it is used (collective: every
    rank must walk the whole iterator)."""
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


# ---------------------------------------------------------------------------------------------- broadcast
class BroadcastGroup:
    """Learner rank 0 (rank 0 here) and every engine worker, apart from the learner's own process group."""

    def __init__(self, host: str, port: int, rank: int, world_size: int, device: str, timeout_s: float = 120.0):
        self.device = device
        if device == "cuda":
            from vllm.distributed.device_communicators.pynccl import PyNcclCommunicator
            from vllm.distributed.utils import StatelessProcessGroup

            pg = StatelessProcessGroup.create(host=host, port=port, rank=rank, world_size=world_size)
            self.comm = PyNcclCommunicator(pg, device=torch.cuda.current_device())
        else:
            import torch.distributed as dist

            from embrl.learner.process_group import bound_store

            timeout = datetime.timedelta(seconds=timeout_s)
            # rank 0 binds the store on the address it announced (learner rank 0's node), never on every interface
            store = bound_store(host, port, world_size, rank == 0, timeout)
            self.comm = dist.ProcessGroupGloo(dist.PrefixStore("embrl-weights", store), rank, world_size, timeout)
            self._store = store  # the group's rendezvous lives as long as the group

    def broadcast(self, t: torch.Tensor) -> None:
        if self.device == "cuda":
            self.comm.broadcast(t, src=0, stream=torch.cuda.current_stream())
        else:
            self.comm.broadcast(t, 0).wait()

    def synchronize(self) -> None:
        if self.device == "cuda":
            torch.cuda.synchronize()


def send_params(group: BroadcastGroup, params: Iterator[Tuple[str, torch.Tensor]]) -> str:
    """Rank 0's side: every parameter in order; returns the fingerprint of what was sent."""
    fp = Fingerprint()
    for name, p in params:
        t = p.data.contiguous()
        group.broadcast(t)
        fp.update(name, t)
    group.synchronize()
    return fp.hexdigest()


def receive_params(group: BroadcastGroup, meta: Sequence[Meta], device: str,
                   load: Callable[[str, torch.Tensor], None]) -> str:
    """An engine worker's side: one buffer per announced parameter, loaded as it arrives; returns the fingerprint
    of what arrived (in the order sent, like the sender's)."""
    fp = Fingerprint()
    for name, dtype, shape in meta:
        if any(d == 0 for d in shape):
            raise ValueError(f"weight sync announced parameter {name} with shape {tuple(shape)}: an empty (partitioned) tensor")
        buf = torch.empty(tuple(shape), dtype=getattr(torch, dtype) if isinstance(dtype, str) else dtype, device=device)
        group.broadcast(buf)
        fp.update(name, buf)
        load(name, buf)
        del buf
    group.synchronize()
    return fp.hexdigest()


# ---------------------------------------------------------------------------------------------- ipc
_CREATED: set = set()  # shared-memory blocks this process made (and will unlink itself)


class IpcExport:
    """One learner rank's full trainable parameters, copied into memory that outlives ZeRO-3's gather, with handles
    an engine on the same device opens. Kept until `release()` (after the engines confirmed)."""

    def __init__(self, params: Iterator[Tuple[str, torch.Tensor]], device: str):
        self.device = device
        self.fingerprint = Fingerprint()
        self._keep: List[torch.Tensor] = []
        self._shm = None
        named = []
        for name, p in params:
            t = p.detach().contiguous().clone()
            self.fingerprint.update(name, t)
            named.append((name, t))
        if device == "cuda":
            from torch.multiprocessing.reductions import reduce_tensor

            self._keep = [t for _, t in named]
            self.handles: Dict[str, Any] = {"kind": "cuda", "tensors": {n: reduce_tensor(t) for n, t in named}}
        else:
            from multiprocessing import shared_memory

            entries, offset = [], 0
            for name, t in named:
                nbytes = t.numel() * t.element_size()
                entries.append((name, str(t.dtype).replace("torch.", ""), tuple(t.shape), offset, nbytes))
                offset += (nbytes + 63) // 64 * 64
            self._shm = shared_memory.SharedMemory(create=True, size=max(offset, 1))
            _CREATED.add(self._shm.name)
            for (name, t), (_, _, _, off, nbytes) in zip(named, entries):
                if nbytes:
                    self._shm.buf[off: off + nbytes] = t.view(-1).view(torch.uint8).numpy().tobytes()
            self.handles = {"kind": "shm", "name": self._shm.name, "entries": entries}

    def release(self) -> None:
        self._keep = []
        if self._shm is not None:
            self._shm.close()
            self._shm.unlink()
            _CREATED.discard(self._shm.name)
            self._shm = None


def open_ipc(handles: Dict[str, Any], load: Callable[[List[Tuple[str, torch.Tensor]]], None]) -> str:
    """An engine's side of `IpcExport`: rebuilds the tensors, loads them, returns the fingerprint of what it read."""
    fp = Fingerprint()
    if handles["kind"] == "cuda":
        device = torch.cuda.current_device()
        named = []
        for name, (rebuild, args) in handles["tensors"].items():
            args = list(args)
            args[6] = device  # the same physical GPU, under this process's device numbering
            named.append((name, rebuild(*args)))
        for n, t in named:
            fp.update(n, t)
        load(named)
        torch.cuda.synchronize()
        return fp.hexdigest()
    from multiprocessing import resource_tracker, shared_memory

    shm = shared_memory.SharedMemory(name=handles["name"])
    if handles["name"] not in _CREATED:  # the learner owns (and unlinks) the block; this process only reads it
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    try:
        named = []
        for name, dtype, shape, off, nbytes in handles["entries"]:
            raw = bytes(shm.buf[off: off + nbytes])
            t = torch.frombuffer(bytearray(raw), dtype=getattr(torch, dtype)).reshape(tuple(shape)) if nbytes else \
                torch.empty(tuple(shape), dtype=getattr(torch, dtype))
            fp.update(name, t)
            named.append((name, t))
        load(named)
    finally:
        shm.close()
    return fp.hexdigest()


def ipc_owner(engine_index: int, learner_world: int) -> int:
    """Which learner rank's handles an engine opens: the rank on its own GPU (colocated layouts put engine i and
    learner rank i on bundle i)."""
    return engine_index % max(learner_world, 1)


def check_synced(held: Sequence[Tuple[int, str]], version: int, want: str, path: str) -> None:
    """Every engine must hold `version` with the learner's fingerprint; anything else (a stale or partial update, a
    transport that delivered empty tensors) stops the run instead of sampling from weights the learner never had."""
    bad = [(i, v, fp) for i, (v, fp) in enumerate(held) if v != version or fp != want]
    if bad:
        raise RuntimeError(f"weight sync ({path}): engines {[b[0] for b in bad]} hold (version, fingerprint) "
                           f"{[(b[1], b[2]) for b in bad]}, the learner sent ({version}, {want})")
