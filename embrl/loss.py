"""GRPO policy loss with a clipped ratio and an optional KL term (REWARD_SPEC.md "Policy loss")."""

from __future__ import annotations

from typing import Dict, Optional, Tuple

import torch


def kl_estimate(logp: torch.Tensor, ref_logp: torch.Tensor, estimator: str = "k3") -> torch.Tensor:
    """Per-token KL(pi_theta || pi_ref) estimators k1, k2, k3 (Schulman's)."""
    log_ratio = logp - ref_logp
    if estimator == "k1":
        return log_ratio
    if estimator == "k2":
        return log_ratio.pow(2) / 2
    if estimator == "k3":
        neg = -log_ratio  # logp_ref - logp
        return torch.exp(neg) - neg - 1
    raise ValueError(f"unknown KL estimator '{estimator}' (k1 | k2 | k3)")


def aggregate(values: torch.Tensor, mask: torch.Tensor, mode: str, denominator: Optional[float] = None) -> torch.Tensor:
    """Reduce per-token values over response tokens.

    `denominator` makes a micro-batch's share of a global mean exact under gradient accumulation:
    the number of sequences (seq-mean-token-mean) or tokens (token-mean) of the whole batch.
    """
    mask = mask.to(values.dtype)
    if mode == "token-mean":
        total = (values * mask).sum()
        return total / (denominator if denominator is not None else mask.sum().clamp(min=1))
    if mode == "seq-mean-token-mean":
        per_seq = (values * mask).sum(-1) / mask.sum(-1).clamp(min=1)
        return per_seq.sum() / (denominator if denominator is not None else per_seq.numel())
    raise ValueError(f"unknown loss aggregation '{mode}' (seq-mean-token-mean | token-mean)")


def policy_loss(
    logp: torch.Tensor,
    old_logp: torch.Tensor,
    advantages: torch.Tensor,
    mask: torch.Tensor,
    eps_low: float = 0.2,
    eps_high: float = 0.2,
    ref_logp: Optional[torch.Tensor] = None,
    beta: float = 0.0,
    kl_estimator: str = "k3",
    agg: str = "seq-mean-token-mean",
    denominator: Optional[float] = None,
    is_weights: Optional[torch.Tensor] = None,
) -> Tuple[torch.Tensor, Dict[str, float]]:
    """l_t = -w_t min(ratio_t A, clip(ratio_t, 1-eps_low, 1+eps_high) A) + beta KL_t, over response tokens.

    Shapes: logp/old_logp/mask/ref_logp [B, T]; advantages [B] (one per response) or [B, T]; `is_weights` [B, T]
    (w_t = 1 without them) are constants that correct for tokens sampled by an older policy than `old_logp`'s.
    """
    if advantages.dim() == 1:
        advantages = advantages.unsqueeze(-1).expand_as(logp)
    advantages = advantages.to(logp.dtype)
    log_ratio = logp - old_logp
    ratio = torch.exp(log_ratio)
    clipped = ratio.clamp(1 - eps_low, 1 + eps_high)
    surrogate = torch.min(ratio * advantages, clipped * advantages)
    if is_weights is not None:
        surrogate = surrogate * is_weights.detach().to(surrogate.dtype)
    per_token = -surrogate
    kl = None
    if beta > 0:
        if ref_logp is None:
            raise ValueError("beta > 0 needs the reference log-probs")
        kl = kl_estimate(logp, ref_logp, kl_estimator)
        per_token = per_token + beta * kl
    loss = aggregate(per_token, mask, agg, denominator)

    with torch.no_grad():
        # sums over this micro-batch's response tokens (embrl/learner/stats.py turns them into round means)
        m = mask.bool()
        clip_active = ((ratio * advantages) > (clipped * advantages)) & m
        stats = {
            "policy_loss": float(aggregate(-surrogate, mask, agg, denominator)),  # this micro-batch's share of the loss
            "tokens": float(m.sum()),
            "clip_fraction": float(clip_active.sum()),
            "approx_kl": float(((ratio - 1) - log_ratio)[m].sum()),  # k3 of pi_theta vs pi_old
            "ratio_mean": float(ratio[m].sum()),
            "ratio_max": float(ratio[m].max()) if m.any() else 1.0,
            "kl": float(kl[m].sum()) if kl is not None else 0.0,
        }
    return loss, stats


def tis_weights(old_logp: torch.Tensor, behaviour_logp: torch.Tensor, cap: float) -> torch.Tensor:
    """Truncated importance sampling: min(pi_old / pi_behaviour, cap) per token. The behaviour policy is the one that
    sampled the tokens (the engine, possibly a version behind); truncation bounds the variance it adds."""
    return torch.exp(old_logp - behaviour_logp).clamp(max=cap)


def token_logprobs(logits: torch.Tensor, tokens: torch.Tensor, temperature: float = 1.0,
                   banned: Optional[torch.Tensor] = None) -> torch.Tensor:
    """log p(tokens) under logits [B, T, V]; divides by the sampling temperature like the engines do. `banned` ids
    (the vision placeholders, which the engines never sample) are taken out of the distribution the way the engines
    take them out: renormalised over the rest, by subtracting log(1 - p(banned)) instead of copying the logits."""
    if temperature and temperature != 1.0:
        logits = logits / temperature
    logp = torch.log_softmax(logits.float(), dim=-1)
    out = logp.gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
    if banned is not None and banned.numel():
        p_banned = logp.index_select(-1, banned.to(logp.device)).exp().sum(-1).clamp(max=1 - 1e-6)
        out = out - torch.log1p(-p_banned)
    return out


def entropy_from_logits(logits: torch.Tensor, mask: torch.Tensor, reduce: str = "mean") -> float:
    """Entropy of the (untempered) policy over response tokens: their mean, or their sum (`reduce="sum"`)."""
    with torch.no_grad():
        logp = torch.log_softmax(logits.float(), dim=-1)
        ent = -(logp.exp() * logp).sum(-1)
        m = mask.bool()
        if reduce == "sum":
            return float(ent[m].sum())
        return float(ent[m].mean()) if m.any() else 0.0
