"""Group-relative advantages (GRPO; the paper's eq. 11)."""

from __future__ import annotations

import math
from typing import List, Sequence

# plain floats (float64), no torch: the reward/filter worker and the buffer actor import this, and torch would add ~2 s
# of import to each one's start
EPS = 1e-6


def group_advantages(rewards: Sequence[float], estimator: str = "group_norm", eps: float = EPS) -> List[float]:
    """A_i for one prompt group of G responses; a group of one gets 0."""
    r = [float(x) for x in rewards]
    if len(r) <= 1:
        return [0.0] * len(r)
    mean = math.fsum(r) / len(r)
    centered = [x - mean for x in r]
    if estimator == "group_norm":
        std = math.sqrt(math.fsum(c * c for c in centered) / (len(r) - 1))  # unbiased, as torch.std
        return [c / (std + eps) for c in centered]  # A_i = (r_i - mean) / (std + eps)
    if estimator == "dr_grpo":
        return centered  # Dr. GRPO: no std normalisation
    raise ValueError(f"unknown advantage estimator '{estimator}' (group_norm | dr_grpo)")
