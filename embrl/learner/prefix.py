"""Shared-prefix forward passes. The rows of a micro-batch often open with the same tokens: a GRPO group's samples
share their whole prompt, RFT prompts (one fixed action list) share the system text and the action list, and so do
EB-ALFRED prompts of one scene (about 2,200 of ~2,800 tokens; across scenes they part at the action count, token ~410). The prefix then runs once, for one row; its keys and values are repeated across the batch
and the rows continue from them. Forward, backward and activation memory for the prefix are paid once, not B times,
and the result is the plain forward's (tests/unit/test_learner.py checks logits and gradients)."""

from __future__ import annotations

from typing import Any, Dict

import torch

MODEL_INPUTS = ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "mm_token_type_ids")
# below this many shared tokens the second call costs more than it saves
MIN_SHARED_PREFIX = 32


def shared_prefix_len(input_ids: torch.Tensor) -> int:
    """How many leading positions hold the same token in every row."""
    same = (input_ids == input_ids[:1]).all(dim=0)
    if bool(same.all()):
        return int(input_ids.shape[1])
    return int(same.to(torch.int8).argmin())


def forget_rope_deltas(model: Any) -> None:
    """Qwen2.5-VL keeps the M-RoPE offsets of its last image forward (`rope_deltas`) and adds them to any later call
    that continues from a cache: a text batch's shared-prefix pass after an image batch would run at shifted
    positions. Every learner forward starts from none; an image batch computes its own."""
    inner = getattr(model, "module", model)  # DeepSpeed's engine wraps the model
    base = getattr(inner, "model", None)
    if base is not None and hasattr(base, "rope_deltas"):
        base.rope_deltas = None


def can_share_prefix(batch: Dict[str, torch.Tensor]) -> bool:
    """Text rows without an attention mask (right-padded, so no row's real tokens see a pad): images would need
    their own rope positions per row, and left padding moves each row's positions."""
    return "pixel_values" not in batch and "attention_mask" not in batch and batch["input_ids"].shape[0] > 1


def forward_logits(model: Any, batch: Dict[str, torch.Tensor], device: Any, start: int = 0, share_prefix: bool = True) -> torch.Tensor:
    """Logits of positions start .. T-2 (each predicts the next token); the LM head runs on those positions only.
    The shared prefix never reaches `start`, so it needs no logits."""
    T = batch["input_ids"].shape[1]
    forget_rope_deltas(model)
    P = min(shared_prefix_len(batch["input_ids"]), start) if share_prefix and can_share_prefix(batch) else 0
    if P < MIN_SHARED_PREFIX:
        kw = {k: v.to(device) for k, v in batch.items() if k in MODEL_INPUTS}
        if start > 0:
            kw["logits_to_keep"] = T - start
        return model(**kw).logits[:, :-1]
    ids = batch["input_ids"].to(device)
    head = model(input_ids=ids[:1, :P], use_cache=True, logits_to_keep=1)
    cache = head.past_key_values
    cache.batch_repeat_interleave(ids.shape[0])  # repeat_interleave is differentiable: the rows' gradients sum into the prefix
    out = model(input_ids=ids[:, P:], past_key_values=cache, use_cache=True, logits_to_keep=T - start)
    return out.logits[:, :-1]
