"""Estimated peak GPU memory per role for a config (issue 45 item 4): weights, gradients, optimizer state,
activations, vLLM's reservation and the weight-sync buffers of a learner rank, an engine and the reference, and of a
GPU that colocates them. Plain arithmetic on the model's shape (its config.json and safetensors headers when
`model.path` holds them, else the built-in Qwen2.5-VL-7B shape the paper presets name), checked against measured
tensor bytes on the tiny models in tests/unit/test_memory_model.py."""

from __future__ import annotations

import json
import os
import struct
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

from embrl.learner.buckets import layer_key

GIB = 1024 ** 3
DTYPE_BYTES = {"bfloat16": 2, "float16": 2, "float32": 4, "auto": 2}
ADAM_STATES = 8  # exp_avg and exp_avg_sq, fp32
ENGINE_ASLEEP = 1 * GIB  # a sleeping vLLM engine keeps its CUDA context and allocator pools (level 1 offloads the rest)


@dataclass(frozen=True)
class ModelShape:
    name: str
    params: int  # every parameter
    vision_params: int  # the vision tower's (with its merger)
    hidden: int
    layers: int
    ffn: int
    kv_dim: int  # key/value width (kv heads x head dim)
    vocab: int
    largest: int  # the largest tensor's elements (a broadcast sends one at a time)
    largest_layer: int = 0  # the largest layer's elements (`layer_key`: an IPC bucket never splits one)


# Qwen2.5-VL-7B-Instruct (its config.json dimensions; 8.29 B parameters as published, the vision tower ~0.68 B): the
# shape the paper presets name when their model is not on this disk
QWEN25_VL_7B = ModelShape("Qwen2.5-VL-7B-Instruct (built-in shape)", 8_292_166_656, 676_550_144, 3584, 28, 18944, 512, 152064,
                          152064 * 3584, 152064 * 3584)  # the embedding (a decoder layer is 0.23 B)


def _safetensors_counts(path: str) -> Tuple[int, int, int, int]:
    """(parameters, vision-tower parameters, largest tensor, largest layer) from the safetensors headers (no tensor
    is read)."""
    total = vision = largest = 0
    layers: Dict[str, int] = {}
    files = [f for f in os.listdir(path) if f.endswith(".safetensors")]
    for f in files:
        with open(os.path.join(path, f), "rb") as fh:
            n = struct.unpack("<Q", fh.read(8))[0]
            header = json.loads(fh.read(n))
        for name, meta in header.items():
            if name == "__metadata__":
                continue
            k = 1
            for d in meta["shape"]:
                k *= int(d)
            total += k
            largest = max(largest, k)
            layers[layer_key(name)] = layers.get(layer_key(name), 0) + k
            if name.split(".")[0] == "visual" or ".visual." in name:
                vision += k
    return total, vision, largest, max(layers.values(), default=0)


def model_shape(path: Optional[str]) -> ModelShape:
    if path and os.path.isfile(os.path.join(path, "config.json")):
        with open(os.path.join(path, "config.json")) as f:
            conf = json.load(f)
        t = conf.get("text_config") or conf
        heads = int(t["num_attention_heads"])
        head_dim = int(t.get("head_dim") or t["hidden_size"] // heads)
        total, vision, largest, layer = _safetensors_counts(path)
        return ModelShape(os.path.basename(os.path.normpath(path)), total, vision, int(t["hidden_size"]), int(t["num_hidden_layers"]),
                          int(t["intermediate_size"]), int(t.get("num_key_value_heads", heads)) * head_dim, int(t["vocab_size"]), largest, layer)
    return QWEN25_VL_7B


def activation_parts(m: ModelShape, dtype_bytes: int, checkpointing: bool, tokens: int, logit_tokens: int) -> Dict[str, int]:
    """What backward needs, by part: per token and decoder layer the inputs of its norms, projections, attention and
    MLP (6 hidden-wide tensors, q/k/v's 4 kv-wide, 3 ffn-wide for gate, up and their product), or with checkpointing
    each layer's input plus one layer's set rebuilt at a time; for the positions the loss reads (the learner keeps
    only those logits) the fp32 log-probabilities backward keeps, and their gradient when backward starts."""
    layer = dtype_bytes * (6 * m.hidden + 4 * m.kv_dim + 3 * m.ffn)
    return {"layers": tokens * m.layers * (dtype_bytes * m.hidden if checkpointing else layer),
            "rebuilt_layer": tokens * layer if checkpointing else 0,
            "logits": logit_tokens * 4 * m.vocab, "logits_grad": logit_tokens * 4 * m.vocab}


def activation_bytes(m: ModelShape, dtype_bytes: int, checkpointing: bool, tokens: int, logit_tokens: int) -> int:
    return sum(activation_parts(m, dtype_bytes, checkpointing, tokens, logit_tokens).values())


def learner_rank(cfg: Any, m: ModelShape, ranks: int, tokens: int, logit_tokens: int, micro: int, zero_stage: int, dtype_bytes: int,
                 checkpointing: bool) -> Dict[str, float]:
    """One learner rank's peak, by part (bytes)."""
    ln = cfg.learner
    trainable = m.params - (m.vision_params if cfg.model.freeze_visual_encoder else 0)
    deepspeed = ln.backend == "deepspeed"
    z = zero_stage if deepspeed else 0
    shard = lambda n, stage: n / ranks if z >= stage else n  # noqa: E731
    master = 4 if dtype_bytes == 2 else 0  # mixed precision keeps an fp32 copy of what trains
    parts = {
        "weights": shard(m.params * dtype_bytes, 3) + (2 * m.largest * dtype_bytes if z == 3 else 0),  # +gathered layers
        "gradients": shard(trainable * dtype_bytes, 2) + (shard(trainable * 4, 2) if deepspeed and dtype_bytes == 2 else 0),
        "optimizer": 0.0 if ln.adam_offload else shard(trainable * (ADAM_STATES + master), 1),
        "activations": float(micro * activation_bytes(m, dtype_bytes, checkpointing, tokens, logit_tokens)),
        "kv_cache": 0.0,
    }
    path = cfg.rollout.sync_backend
    if path == "ipc":  # one bucket: up to the bucket size, or the largest layer when that is larger
        bucket = max(cfg.rollout.ipc_bucket_mib * 1024 ** 2, max(m.largest_layer, m.largest) * dtype_bytes)
        parts["sync_buffers"] = float(min(trainable * dtype_bytes, bucket))
    else:
        parts["sync_buffers"] = float(m.largest * dtype_bytes)
    return parts


def engine_gpu(cfg: Any, m: ModelShape, gpu_bytes: float, dtype_bytes: int) -> Dict[str, float]:
    """vLLM takes gpu_memory_utilization of the GPU: its weights (over TP), the KV cache in the rest."""
    r = cfg.rollout
    reserved = r.gpu_memory_utilization * gpu_bytes
    weights = m.params * dtype_bytes / r.tensor_parallel_size
    return {"weights": weights, "gradients": 0.0, "optimizer": 0.0, "activations": 0.0,
            "kv_cache": max(0.0, reserved - weights), "sync_buffers": float(m.largest * dtype_bytes)}


def reference_gpu(m: ModelShape, tokens: int, micro: int, dtype_bytes: int) -> Dict[str, float]:
    return {"weights": float(m.params * dtype_bytes), "gradients": 0.0, "optimizer": 0.0,
            "activations": float(micro * tokens * (2 * 4 * m.vocab + dtype_bytes * (6 * m.hidden + 3 * m.ffn))),
            "kv_cache": 0.0, "sync_buffers": 0.0}


def estimate(cfg: Any, sft: bool = False) -> Dict[str, Any]:
    """{"model": shape name, "gpu_gib": declared, "roles": {role: parts}, "peak": {role: bytes}} for RFT (or SFT)."""
    m = model_shape(cfg.model.path)
    gpu = float(cfg.resources.gpu_memory_gib) * GIB
    ranks = cfg.learner.num_nodes * cfg.learner.num_gpus_per_node
    if sft:
        s = cfg.sft
        b = 2 if s.bf16 else DTYPE_BYTES.get(cfg.model.dtype, 4)
        roles = {"learner rank": learner_rank(cfg, m, ranks, s.cutoff_len, s.cutoff_len, s.per_device_batch_size, s.zero_stage, b,
                                              cfg.model.gradient_checkpointing)}
        roles["learner rank"]["sync_buffers"] = 0.0
    else:
        b = DTYPE_BYTES.get(cfg.model.dtype, 4)
        tokens = cfg.data.prompt_max_len + cfg.rollout.generate_max_len
        roles = {"learner rank": learner_rank(cfg, m, ranks, tokens, cfg.rollout.generate_max_len, cfg.rft.micro_train_batch_size,
                                              cfg.learner.zero_stage, b, cfg.model.gradient_checkpointing),
                 "rollout engine": engine_gpu(cfg, m, gpu, b)}
        if cfg.rft.init_kl_coef > 0:
            roles["reference"] = reference_gpu(m, tokens, cfg.rft.micro_train_batch_size, b)
    peak = {k: sum(v.values()) for k, v in roles.items()}
    if not sft and cfg.resources.colocate_all:
        ln, en = roles["learner rank"], roles["rollout engine"]
        resident = ln["weights"] + ln["optimizer"]  # between steps: the gradients are freed (zero_grad to None)
        asleep = ENGINE_ASLEEP if cfg.rollout.enable_sleep else peak["rollout engine"]
        ref = peak.get("reference", 0.0)
        peak = {"colocated GPU (training)": peak["learner rank"] - ln["sync_buffers"] + asleep + ref,
                # the update: the engine's weights awake, the learner's export of its trainable weights beside them
                "colocated GPU (weight sync)": resident + ln["sync_buffers"] + (en["weights"] + ENGINE_ASLEEP if cfg.rollout.enable_sleep
                                                                                 else peak["rollout engine"]) + ref,
                "colocated GPU (generating)": peak["rollout engine"] + resident + ref}
    return {"model": m.name, "params": m.params, "gpu_gib": cfg.resources.gpu_memory_gib, "ranks": ranks, "roles": roles, "peak": peak}


def table(est: Dict[str, Any]) -> str:
    cols = ["weights", "gradients", "optimizer", "activations", "kv_cache", "sync_buffers"]
    lines = [f"estimated peak GPU memory (GiB) for {est['model']} ({est['params'] / 1e9:.2f} B parameters), {est['ranks']} learner "
             f"rank(s), GPUs of {est['gpu_gib']:g} GiB ('resources.gpu_memory_gib')",
             "| role | " + " | ".join(cols) + " | total |", "|---" * (len(cols) + 2) + "|"]
    for role, parts in est["roles"].items():
        lines.append(f"| {role} | " + " | ".join(f"{parts[c] / GIB:.1f}" for c in cols) + f" | {sum(parts.values()) / GIB:.1f} |")
    for name, v in est["peak"].items():
        if name not in est["roles"]:
            lines.append(f"| {name} | " + " | ".join("" for _ in cols) + f" | {v / GIB:.1f} |")
    return "\n".join(lines)


def over_budget(est: Dict[str, Any]) -> List[str]:
    """The roles (or colocated phases) whose estimate exceeds the declared GPU, with the numbers."""
    cap = float(est["gpu_gib"])
    return [f"{k}: {v / GIB:.1f} GiB > {cap:g} GiB" for k, v in est["peak"].items() if v / GIB > cap]
