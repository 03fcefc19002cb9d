"""Samples -> padded tensors for log-prob passes: prompt + response ids, the response-token mask, and (VL)
the images re-processed so their <|image_pad|> runs match."""

from __future__ import annotations

from typing import Any, Dict, List, Sequence

import torch

from embrl.models.processor import VLProcessor
from embrl.samples import Sample


def response_start(samples: Sequence[Sample]) -> int:
    """The first position whose logits any response needs (position t predicts token t + 1): the learner computes
    the LM head and log-softmax from here on only, not over the prompts."""
    return min(len(s.prompt_ids) for s in samples) - 1


def drop_right_padding_mask(batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
    """Right padding under a causal mask: no real token sees a pad and pads are out of every loss, so the attention
    mask changes nothing but costs SDPA its fused causal kernel (1.6x slower measured on CPU)."""
    batch.pop("attention_mask", None)
    return batch


def collate(samples: Sequence[Sample], proc: Any, pad_id: int, keep_mask: bool = False, banned: Sequence[int] = ()) -> Dict[str, torch.Tensor]:
    """`banned` (the vision placeholder ids): a response token among them is read as text, never as an image (the
    model's forward would count it as one and find no features for it): it becomes pad_id and carries no loss."""
    banned_set = set(banned)
    seqs = [list(s.prompt_ids) + ([pad_id if t in banned_set else t for t in s.response_ids] if banned_set else list(s.response_ids))
            for s in samples]
    T = max(len(x) for x in seqs)
    B = len(seqs)
    input_ids = torch.full((B, T), pad_id, dtype=torch.long)
    attention = torch.zeros((B, T), dtype=torch.long)
    mask = torch.zeros((B, T - 1), dtype=torch.bool)  # position t predicts token t + 1
    for i, (s, ids) in enumerate(zip(samples, seqs)):
        input_ids[i, : len(ids)] = torch.tensor(ids)
        attention[i, : len(ids)] = 1
        p, r = len(s.prompt_ids), len(s.response_ids)
        if s.loss_mask is None:
            mask[i, p - 1: p - 1 + r] = True
        else:  # a multi-turn trajectory: the environment's feedback tokens carry no gradient
            if len(s.loss_mask) != r:
                raise ValueError(f"sample {s.uid}#{s.index}: loss_mask has {len(s.loss_mask)} entries for {r} response tokens")
            mask[i, p - 1: p - 1 + r] = torch.tensor(s.loss_mask, dtype=torch.bool)
        if banned_set:
            for j, t in enumerate(s.response_ids):
                if t in banned_set:
                    mask[i, p - 1 + j] = False
    batch = {"input_ids": input_ids, "attention_mask": attention, "response_mask": mask}
    if not keep_mask:
        drop_right_padding_mask(batch)
    images = [im for s in samples for im in s.images]
    if images:
        if not isinstance(proc, VLProcessor):
            raise ValueError("samples carry images but the learner's model is text-only")
        batch.update(proc.batch_images(batch["input_ids"], images))
    return batch


def trained_tokens(s: Sample) -> int:
    """Response tokens that carry gradient: all of a single-turn response, the planner turns of a trajectory."""
    return len(s.response_ids) if s.loss_mask is None else int(sum(s.loss_mask))


def micro_batches(items: List[Any], size: int) -> List[List[Any]]:
    return [items[i: i + size] for i in range(0, len(items), size)]


def response_logps(per_token: torch.Tensor, batch: Dict[str, torch.Tensor], samples: Sequence[Sample], start: int = 0) -> List[List[float]]:
    """Per-sample lists of the response tokens' log-probs, out of a [B, T-1-start] tensor of positions start.."""
    out = []
    for i, s in enumerate(samples):
        p, r = len(s.prompt_ids) - 1 - start, len(s.response_ids)
        out.append(per_token[i, p: p + r].tolist())
    return out


def to_padded(values: Sequence[Sequence[float]], samples: Sequence[Sample], T: int, start: int = 0) -> torch.Tensor:
    """Inverse of response_logps: lists of per-response values back into [B, T-1-start] positions."""
    t = torch.zeros((len(samples), T - 1 - start), dtype=torch.float32)
    for i, (s, v) in enumerate(zip(samples, values)):
        p = len(s.prompt_ids) - 1 - start
        t[i, p: p + len(v)] = torch.tensor(v, dtype=torch.float32)
    return t
