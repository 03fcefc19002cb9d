"""The reference for the engines' log-prob convention (processed log-probs): each token's log-probability under the
distribution it was drawn from, i.e. temperature, then top-k, then top-p, renormalised. Tests and `embrl.gpucheck`
compare the engines' reported log-probs with this."""

from __future__ import annotations

import torch


def processed_logprobs(logits: torch.Tensor, tokens: torch.Tensor, temperature: float, top_p: float, top_k: int) -> torch.Tensor:
    """[T, V] logits -> log-prob of `tokens` [T] under the truncated, renormalised distribution (float64)."""
    z = logits.double() / temperature
    if top_k > 0:
        kth = torch.topk(z, top_k, dim=-1).values[..., -1:]
        z = z.masked_fill(z < kth, float("-inf"))
    if top_p < 1.0:
        p = torch.softmax(z, -1)
        sp, order = torch.sort(p, -1, descending=True)
        before = sp.cumsum(-1) - sp  # the mass ranked above each token
        drop = torch.zeros_like(p, dtype=torch.bool).scatter(-1, order, before >= top_p)
        z = z.masked_fill(drop, float("-inf"))
    return torch.log_softmax(z, -1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
