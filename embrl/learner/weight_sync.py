"""Weight updates from the learner to the engines, one code path per transport with the device underneath swapped.

broadcast (`rollout.sync_backend=nccl`): learner rank 0 and every engine worker form a group of their own (rank 0 the
learner); rank 0 sends trainable parameters one at a time (ZeRO-3 shards gathered per parameter, so peak extra memory
is one parameter) and each receiver loads each tensor as it arrives. On GPUs the group is NCCL (vLLM's stateless
PyNccl communicator); on CPU the same functions run over a stateless gloo group.

ipc (`rollout.sync_backend=ipc`, colocated): the parameters go in buckets of about `rollout.ipc_bucket_mib` (whole
layers, `plan_buckets`): for each, every learner rank copies the bucket's (gathered) parameters into one flat buffer
it keeps until its colocated engine has loaded them, and hands the engine a handle to it: a CUDA IPC handle on GPUs,
a named shared-memory block on CPU. Peak extra memory is one bucket, not a copy of every trainable weight.

Every receiver returns a fingerprint of what it received (`Fingerprint`), which the driver compares with the
learner's: a transport that delivered empty or stale tensors stops the run.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Set, Tuple

import torch

from embrl.learner.buckets import changed_layers, layer_key
from embrl.learner.buckets import plan_buckets as plan_layer_buckets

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


def select_params(model: torch.nn.Module, which: str = "sync", only: Optional[Set[str]] = None,
                  by_name: bool = False) -> List[Tuple[str, torch.Tensor]]:
    """`which`: "sync", every parameter of a layer that trains (`changed_layers`: what a weight sync sends); "frozen";
    "all". Those named in `only`, when given; in the model's order, or sorted `by_name`. Nothing is gathered."""
    named = list(model.named_parameters())
    layers = changed_layers(n for n, p in named if p.requires_grad) if which == "sync" else set()
    out = []
    for name, p in sorted(named, key=lambda x: x[0]) if by_name else named:
        if (which == "sync" and layer_key(name) not in layers) or (which == "frozen" and p.requires_grad):
            continue
        if only is None or name in only:
            out.append((name, p))
    return out


def gathered_params(model: torch.nn.Module, zero_stage: int, only: Optional[Set[str]] = None,
                    which: str = "sync", by_name: bool = False) -> Iterator[Tuple[str, torch.Tensor]]:
    """`select_params` one at a time, each gathered from its ZeRO-3 shards while it is used (collective: every rank
    must walk the whole iterator with the same arguments). Peak extra memory is one parameter, never the whole model."""
    for name, p in select_params(model, which, only, by_name):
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
_ALIGN = 64  # every tensor starts on a 64-byte boundary of its bucket, so each dtype's view of it is aligned
MIB = 1024 ** 2


def meta_bytes(m: Meta) -> int:
    n = 1
    for d in m[2]:
        n *= int(d)
    return n * torch.empty((), dtype=getattr(torch, m[1])).element_size()


def plan_buckets(meta: Sequence[Meta], bucket_bytes: int) -> List[List[int]]:
    """`embrl.learner.buckets.plan_buckets` of the parameters' names and sizes."""
    return plan_layer_buckets([(m[0], meta_bytes(m)) for m in meta], bucket_bytes)


def combine_fingerprints(fps: Sequence[str]) -> str:
    """One digest for a sync sent in buckets (each bucket's fingerprint, in order); one bucket is its own."""
    if len(fps) == 1:
        return fps[0]
    return f"{len(fps)}x:" + hashlib.sha256("|".join(fps).encode()).hexdigest()[:16]


def add_bucket(seen: List[str], fp: str, bucket: int, buckets: int) -> Optional[str]:
    """An engine's record of one IPC sync (`seen`, restarted by bucket 0): after the last bucket, the combined
    fingerprint of all; before it, None."""
    if bucket == 0:
        seen.clear()
    seen.append(fp)
    return combine_fingerprints(seen) if bucket == buckets - 1 else None


def bucket_layout(meta: Sequence[Meta]) -> Tuple[List[tuple], int]:
    """(entries of name, dtype, shape, offset, nbytes; total bytes) of one flat bucket."""
    entries, offset = [], 0
    for name, dtype, shape in meta:
        nbytes = meta_bytes((name, dtype, shape))
        entries.append((name, dtype, tuple(int(d) for d in shape), offset, nbytes))
        offset += (nbytes + _ALIGN - 1) // _ALIGN * _ALIGN
    return entries, offset


class IpcExport:
    """One bucket of a learner rank's trainable parameters, copied (as they are gathered) into one flat buffer that
    outlives ZeRO-3's gather, with the handle an engine on the same device opens. `layout` is what the bucket holds,
    in the order `params` yields it. Kept until `release()` (after the engine confirmed)."""

    def __init__(self, params: Iterator[Tuple[str, torch.Tensor]], device: str, layout: Sequence[Meta]):
        self.device = device
        self.fingerprint = Fingerprint()
        self._buf: Optional[torch.Tensor] = None
        self._shm = None
        entries, total = bucket_layout(layout)
        if device == "cuda":
            self._buf = torch.empty(max(total, 1), dtype=torch.uint8, device=torch.cuda.current_device())
        else:
            from multiprocessing import shared_memory

            self._shm = shared_memory.SharedMemory(create=True, size=max(total, 1))
            _CREATED.add(self._shm.name)
        try:
            self._fill(params, entries)
        except BaseException:  # a failed gather or merge, a mismatch: nothing stays behind in /dev/shm or on the GPU
            self.release()
            raise

    def _fill(self, params: Iterator[Tuple[str, torch.Tensor]], entries: List[tuple]) -> None:
        got = 0
        for (name, p), (want, dtype, shape, off, nbytes) in zip(params, entries):
            t = p.detach()
            if name != want or full_shape(t) != shape or str(t.dtype).replace("torch.", "") != dtype:
                raise RuntimeError(f"IPC bucket: parameter {got} is {name} {tuple(t.shape)} {t.dtype}, the plan has {want} "
                                   f"{shape} {dtype} (the ranks' parameters changed since the buckets were planned)")
            self.fingerprint.update(name, t)
            if nbytes and self._buf is not None:
                self._buf[off: off + nbytes].view(t.dtype).view(shape).copy_(t)
            elif nbytes:
                self._shm.buf[off: off + nbytes] = t.contiguous().view(-1).view(torch.uint8).numpy().tobytes()
            got += 1
        if got != len(entries):
            raise RuntimeError(f"IPC bucket: {got} parameters arrived, the plan has {len(entries)}")
        if self._buf is not None:
            from torch.multiprocessing.reductions import reduce_tensor

            self.handles: Dict[str, Any] = {"kind": "cuda", "buffer": cuda_handle(reduce_tensor(self._buf)), "entries": entries}
        else:
            self.handles = {"kind": "shm", "name": self._shm.name, "entries": entries}

    def release(self) -> None:
        self._buf = None
        if self._shm is not None:
            self._shm.close()
            self._shm.unlink()
            _CREATED.discard(self._shm.name)
            self._shm = None


# The CUDA IPC handle of one tensor as plain data. vLLM runs its engine in a separate engine-core process and sends
# every collective_rpc payload through its msgpack encoder (vllm/v1/serial_utils.py), which refuses what
# `reduce_tensor` returns (a function, two classes, a dtype) unless VLLM_ALLOW_INSECURE_SERIALIZATION=1, a switch
# that lets pickle run on whatever reaches the engine. Names, ints, bools and bytes cross it as they are.
_CUDA_FIELDS = ("tensor_cls", "size", "stride", "offset", "storage_cls", "dtype", "device", "handle", "storage_size",
                "storage_offset", "requires_grad", "ref_counter_handle", "ref_counter_offset", "event_handle",
                "event_sync_required")
_TENSOR_CLASSES = {"Tensor": lambda: torch.Tensor, "Parameter": lambda: torch.nn.Parameter}
_STORAGE_CLASSES = {"TypedStorage": lambda: torch.TypedStorage, "UntypedStorage": lambda: torch.UntypedStorage}


def cuda_handle(reduced: Tuple[Callable, tuple]) -> Dict[str, Any]:
    """`torch.multiprocessing.reductions.reduce_tensor(t)` of a CUDA tensor -> a dict of str/int/bool/bytes/lists."""
    from torch.multiprocessing.reductions import rebuild_cuda_tensor

    rebuild, args = reduced
    if rebuild is not rebuild_cuda_tensor or len(args) != len(_CUDA_FIELDS):
        raise TypeError(f"not a CUDA tensor's reduction: {getattr(rebuild, '__name__', rebuild)} with {len(args)} arguments "
                        f"(this torch's reduce_tensor differs from the {len(_CUDA_FIELDS)}-field layout embrl encodes)")
    h = dict(zip(_CUDA_FIELDS, args))
    for key, table in (("tensor_cls", _TENSOR_CLASSES), ("storage_cls", _STORAGE_CLASSES)):
        name = h[key].__name__
        if name not in table:
            raise TypeError(f"CUDA IPC: unexpected {key} {h[key]!r}")
        h[key] = name
    h["dtype"] = str(h["dtype"]).replace("torch.", "")
    h["size"], h["stride"] = [int(x) for x in h["size"]], [int(x) for x in h["stride"]]
    for key in ("offset", "device", "storage_size", "storage_offset", "ref_counter_offset"):
        h[key] = int(h[key])
    for key in ("handle", "ref_counter_handle", "event_handle"):
        h[key] = None if h[key] is None else bytes(h[key])
    h["requires_grad"], h["event_sync_required"] = bool(h["requires_grad"]), bool(h["event_sync_required"])
    return h


def cuda_rebuild_args(h: Mapping[str, Any], device: int) -> tuple:
    """`cuda_handle`'s inverse: the arguments of `rebuild_cuda_tensor`, opened on `device` (this process's index of
    the GPU the handle lives on)."""
    args = dict(h)
    args["tensor_cls"] = _TENSOR_CLASSES[args["tensor_cls"]]()
    args["storage_cls"] = _STORAGE_CLASSES[args["storage_cls"]]()
    args["dtype"] = getattr(torch, args["dtype"])
    args["size"], args["stride"] = torch.Size(args["size"]), tuple(args["stride"])
    args["device"] = device
    return tuple(args[k] for k in _CUDA_FIELDS)


# The object-store path's payload as plain data: vLLM's msgpack encoder carries a torch.Tensor, but the engine core
# decodes `collective_rpc` arguments without a type, so a tensor reaches the worker as a [dtype, shape, buffer-index]
# list (measured with vllm 0.32's MsgpackEncoder/MsgpackDecoder). Raw bytes cross as bytes, on every vLLM version.
def plain_state(named: Sequence[Tuple[str, torch.Tensor]]) -> List[list]:
    out = []
    for name, t in named:
        t = t.detach().to("cpu").contiguous()
        out.append([name, str(t.dtype).replace("torch.", ""), [int(x) for x in t.shape],
                    t.view(-1).view(torch.uint8).numpy().tobytes()])
    return out


def open_plain_state(entries: Sequence[Sequence[Any]]) -> List[Tuple[str, torch.Tensor]]:
    """`plain_state`'s inverse; a malformed entry is an error naming it."""
    named = []
    for i, e in enumerate(entries):
        if len(e) != 4 or not isinstance(e[0], str) or not isinstance(e[3], (bytes, bytearray, memoryview)):
            raise TypeError(f"weight sync: entry {i} is not [name, dtype, shape, bytes]: {type(e).__name__} of {len(e)}")
        name, dtype, shape, raw = e
        dt = getattr(torch, str(dtype), None)
        if not isinstance(dt, torch.dtype):
            raise TypeError(f"weight sync: entry {i} ('{name}') has unknown dtype {dtype!r}")
        want = int(torch.Size(shape).numel()) * torch.empty((), dtype=dt).element_size()
        if len(raw) != want:
            raise ValueError(f"weight sync: entry {i} ('{name}') has {len(raw)} bytes, shape {list(shape)} of {dtype} needs {want}")
        if want == 0:
            named.append((name, torch.empty(tuple(shape), dtype=dt)))
        else:
            named.append((name, torch.frombuffer(bytearray(raw), dtype=torch.uint8).view(dt).reshape(tuple(shape))))
    return named


def open_ipc(handles: Dict[str, Any], load: Callable[[List[Tuple[str, torch.Tensor]]], None]) -> str:
    """An engine's side of one `IpcExport` bucket: views of its tensors in the learner's buffer, loaded; returns the
    fingerprint of what it read."""
    fp = Fingerprint()
    if handles["kind"] == "cuda":
        from torch.multiprocessing.reductions import rebuild_cuda_tensor

        # the same physical GPU, under this process's device numbering
        flat = rebuild_cuda_tensor(*cuda_rebuild_args(handles["buffer"], torch.cuda.current_device()))
        named = _views(flat, handles["entries"])
        for n, t in named:
            fp.update(n, t)
        load(named)
        torch.cuda.synchronize()  # the loads have read the buffer (a caller that copies later synchronizes again)
        return fp.hexdigest()
    from multiprocessing import resource_tracker, shared_memory

    shm = shared_memory.SharedMemory(name=handles["name"])
    if handles["name"] not in _CREATED:  # the learner owns (and unlinks) the block; this process only reads it
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    try:
        # a private copy: a view of the block would keep it exported past close()
        named = _views(torch.frombuffer(bytearray(shm.buf), dtype=torch.uint8), handles["entries"])
        for n, t in named:
            fp.update(n, t)
        load(named)
    finally:
        shm.close()
    return fp.hexdigest()


def _views(flat: torch.Tensor, entries: Sequence[Sequence[Any]]) -> List[Tuple[str, torch.Tensor]]:
    named = []
    for name, dtype, shape, off, nbytes in entries:
        dt = getattr(torch, dtype)
        t = flat[off: off + nbytes].view(dt).view(tuple(shape)) if nbytes else torch.empty(tuple(shape), dtype=dt, device=flat.device)
        named.append((name, t))
    return named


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
