"""Training statistics as additive sums, so micro-batches and ranks combine exactly: token means are a sum and a
token count until the end (a plain mean of micro-batch means weights a 3-token micro-batch like a 300-token one)."""

from __future__ import annotations

from typing import Dict, Iterable

# per-token quantities whose mean over every response token of the round is reported
TOKEN_SUMS = ("clip_fraction", "approx_kl", "ratio_mean", "kl", "entropy", "is_weight_mean", "is_capped_fraction")


def add(acc: Dict[str, float], part: Dict[str, float]) -> Dict[str, float]:
    """Accumulates one micro-batch's (or rank's) sums into `acc`: maxima keep the max, the rest add up."""
    for k, v in part.items():
        if k.endswith("_max"):
            acc[k] = max(acc.get(k, v), v)
        else:
            acc[k] = acc.get(k, 0.0) + v
    return acc


def finalize(acc: Dict[str, float], ranks: int = 1) -> Dict[str, float]:
    """Means from the sums. `policy_loss` is each rank's share of the global loss (its micro-batches already divide
    by the round's global denominator over the world size), so ranks average it; nothing divides it again."""
    tokens = acc.get("tokens", 0.0)
    out = {k: v for k, v in acc.items() if k not in TOKEN_SUMS and k != "tokens"}
    if "policy_loss" in acc:
        out["policy_loss"] = acc["policy_loss"] / max(ranks, 1)
    for k in TOKEN_SUMS:
        if k in acc:
            out[k] = acc[k] / tokens if tokens else (1.0 if k in ("ratio_mean", "is_weight_mean") else 0.0)
    return out


def combine_ranks(results: Iterable[Dict[str, float]]) -> Dict[str, float]:
    """Rank results (sums, plus per-rank scalars such as grad_norm and the lr that every rank agrees on)."""
    results = list(results)
    acc: Dict[str, float] = {}
    for r in results:
        add(acc, {k: v for k, v in r.items() if k not in ("grad_norm", "actor_lr", "train_seconds")})
    out = finalize(acc, len(results))
    for k in ("grad_norm", "actor_lr"):
        vals = [r[k] for r in results if k in r]
        if vals:
            out[k] = sum(vals) / len(vals)  # the same on every rank (global norm, one schedule)
    secs = [r["train_seconds"] for r in results if "train_seconds" in r]
    if secs:
        out["train_seconds"] = max(secs)  # the round lasts as long as its slowest rank
    return out
