"""The engines' log-prob convention (processed log-probs): each token's log-probability under the distribution it
was drawn from, i.e. temperature, then top-k, then top-p, renormalised. The hf engine samples from
`processed_log_softmax`; tests and `embrl.gpucheck` compare the engines' reported log-probs (vLLM's too) with
`processed_logprobs`."""

from __future__ import annotations

import torch


def processed_log_softmax(logits: torch.Tensor, temperature: float, top_p: float, top_k: int) -> torch.Tensor:
    """[..., V] logits -> log-probs of the truncated, renormalised distribution (masked tokens at -inf), computed in
    the logits' dtype."""
    z = logits / temperature
    if top_k > 0:
        kth = torch.topk(z, min(top_k, z.shape[-1]), dim=-1).values[..., -1:]
        z = z.masked_fill(z < kth, float("-inf"))
    if top_p < 1.0:
        sp, order = torch.sort(torch.softmax(z, -1), -1, descending=True)
        before = sp.cumsum(-1) - sp  # the mass ranked above each token
        z = z.masked_fill(torch.zeros_like(z, dtype=torch.bool).scatter(-1, order, before >= top_p), float("-inf"))
    return torch.log_softmax(z, -1)


def processed_logprobs(logits: torch.Tensor, tokens: torch.Tensor, temperature: float, top_p: float, top_k: int) -> torch.Tensor:
    """[T, V] logits -> log-prob of `tokens` [T] under the truncated, renormalised distribution (float64)."""
    return processed_log_softmax(logits.double(), temperature, top_p, top_k).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
