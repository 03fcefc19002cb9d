"""Group-relative advantages (GRPO; the paper's eq. 11)."""

from __future__ import annotations

from typing import List, Sequence

import torch

EPS = 1e-6


def group_advantages(rewards: Sequence[float], estimator: str = "group_norm", eps: float = EPS) -> List[float]:
    """A_i for one prompt group of G responses; a group of one gets 0."""
    r = torch.as_tensor(list(rewards), dtype=torch.float64)
    if r.numel() <= 1:
        return [0.0] * r.numel()
    centered = r - r.mean()
    if estimator == "group_norm":
        adv = centered / (r.std(unbiased=True) + eps)  # A_i = (r_i - mean) / (std + eps)
    elif estimator == "dr_grpo":
        adv = centered  # Dr. GRPO: no std normalisation
    else:
        raise ValueError(f"unknown advantage estimator '{estimator}' (group_norm | dr_grpo)")
    return adv.tolist()
