"""Where a tensor-parallel vLLM engine's workers run. An engine with `rollout.tensor_parallel_size` = t > 1 is one
Ray actor that holds no GPU itself: vLLM starts t Ray workers (its Ray executor, which it picks when the actor runs
inside a placement group it can see), one per single-GPU bundle, and the engine tells it which bundles are its own.
Engine i owns bundles i*t .. i*t+t-1 of its placement group (the engines' group, or the colocated one shared with
the learner, where each worker takes COLOCATED_SHARE of its GPU). With t = 1 the actor holds its GPU (or share) and
vLLM runs in-process with its uniprocess executor. Plain data only: actors/placement.py builds the Ray options from
it and the vLLM backend its launch arguments."""

from __future__ import annotations

from typing import Any, Dict, List

COLOCATED_SHARE = 0.2  # each colocated role takes this fraction of a GPU (OpenRLHF's convention)


def engine_bundles(tensor_parallel_size: int, engine_index: int) -> List[int]:
    t = int(tensor_parallel_size)
    return list(range(engine_index * t, (engine_index + 1) * t))


def tp_launch(tensor_parallel_size: int, engine_index: int, colocated: bool) -> Dict[str, Dict[str, Any]]:
    """What a TP > 1 engine sets before building `vllm.LLM`: its keyword arguments and the environment vLLM's Ray
    executor reads (vllm/v1/executor/ray_executor.py: VLLM_RAY_BUNDLE_INDICES, VLLM_RAY_PER_WORKER_GPUS). Empty for
    t = 1."""
    if int(tensor_parallel_size) <= 1:
        return {"kwargs": {}, "env": {}}
    bundles = engine_bundles(tensor_parallel_size, engine_index)
    return {"kwargs": {"distributed_executor_backend": "ray"},
            "env": {"VLLM_RAY_BUNDLE_INDICES": ",".join(str(b) for b in bundles),
                    "VLLM_RAY_PER_WORKER_GPUS": str(COLOCATED_SHARE if colocated else 1.0)}}
