"""How the IPC weight path cuts the trainable parameters into buckets (plain names and sizes, no torch): whole layers,
about `rollout.ipc_bucket_mib` each. The memory model sizes the sync buffer from the same rule."""

from __future__ import annotations

from typing import Dict, Iterable, List, Sequence, Set, Tuple


def layer_key(name: str) -> str:
    """The module a parameter belongs to, up to its first numbered component (`model.layers.3.mlp.up_proj.weight` ->
    `model.layers.3`; `lm_head.weight` -> `lm_head`). vLLM fuses q/k/v and gate/up of one decoder layer and its
    layerwise reload processes a layer once all of it arrived within one reload, so a bucket never splits a layer."""
    parts = name.split(".")
    for i, c in enumerate(parts[:-1]):
        if c.isdigit():
            return ".".join(parts[: i + 1])
    return ".".join(parts[:-1]) or name


def changed_layers(changing: Iterable[str]) -> Set[str]:
    """The layers (`layer_key`) a sync must send whole: those holding a tensor that trains. vLLM loads a module in
    place only when all of it arrives in one reload; part of one (q/k/v weights without their biases, gate without
    up) leaves the rest of it uninitialized (measured: docs/results/ipc_buckets_20261225/README.md). So the frozen
    tensors of a layer that trains travel with it, unchanged."""
    return {layer_key(n) for n in changing}


def layer_groups(sizes: Sequence[Tuple[str, int]]) -> Dict[str, List[int]]:
    """Parameter indices by layer, in the order each layer first appears."""
    groups: Dict[str, List[int]] = {}
    for i, (name, _) in enumerate(sizes):
        groups.setdefault(layer_key(name), []).append(i)
    return groups


def plan_buckets(sizes: Sequence[Tuple[str, int]], bucket_bytes: int) -> List[List[int]]:
    """Indices into `sizes` ((name, bytes) per parameter), bucket by bucket: whole layers, a new bucket whenever the
    next layer would take the current one over `bucket_bytes` (a layer larger than that is a bucket of its own), each
    bucket in the parameters' order. Deterministic: every rank plans the same buckets from the same shapes."""
    if bucket_bytes <= 0:
        raise ValueError(f"IPC bucket size must be positive, got {bucket_bytes} bytes ('rollout.ipc_bucket_mib')")
    buckets: List[List[int]] = []
    size = 0
    for idx in layer_groups(sizes).values():
        nbytes = sum(sizes[i][1] for i in idx)
        if not buckets or (size and size + nbytes > bucket_bytes):
            buckets.append([])
            size = 0
        buckets[-1].extend(idx)
        size += nbytes
    return [sorted(b) for b in buckets] or [[]]  # nothing to send is one empty bucket: the engines still take the version
