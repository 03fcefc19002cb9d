"""Online accuracy filter over prompt groups (the paper's eq. 12; MM-Eureka / PRIME style)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

FULL_MATCH_TOL = 1e-9
BOUND_TOL = 1e-9  # a mean on a bound counts as on it: eight accuracies of 0.1 sum to 0.7999... in floats


@dataclass(frozen=True)
class FilterDecision:
    kept: bool
    metric: float


def group_metric(accuracies: Sequence[float], metric: str = "full_match_fraction") -> float:
    if not accuracies:
        return 0.0
    if metric == "full_match_fraction":
        return sum(1 for a in accuracies if a >= 1.0 - FULL_MATCH_TOL) / len(accuracies)
    if metric == "mean_accuracy":
        return math.fsum(accuracies) / len(accuracies)  # exactly rounded, whatever the order
    raise ValueError(f"unknown filter metric '{metric}' (full_match_fraction | mean_accuracy)")


def filter_group(accuracies: Sequence[float], metric: str = "full_match_fraction", lower: float = 0.1, upper: float = 0.9, enabled: bool = True) -> FilterDecision:
    """Keep the whole group when lower <= m <= upper (inclusive, to a float tolerance)."""
    m = group_metric(accuracies, metric)
    return FilterDecision(kept=(not enabled) or (lower - BOUND_TOL <= m <= upper + BOUND_TOL), metric=m)


def sample_values(accuracies: Sequence[float], metric: str = "full_match_fraction") -> list:
    """What the filter's metric averages over a group: 1/0 per full match, or the accuracy itself."""
    if metric == "full_match_fraction":
        return [1.0 if a >= 1.0 - FULL_MATCH_TOL else 0.0 for a in accuracies]
    if metric == "mean_accuracy":
        return [min(max(float(a), 0.0), 1.0) for a in accuracies]
    raise ValueError(f"unknown filter metric '{metric}' (full_match_fraction | mean_accuracy)")
