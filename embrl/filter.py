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


def can_still_pass(accuracies: Sequence[float], n: int, metric: str = "full_match_fraction", lower: float = 0.1, upper: float = 0.9,
                   rule: str = "feasible") -> bool:
    """Given the first samples of a group of n (filter.partial_group): is it worth drawing the rest?

    feasible: some completion of the remaining n - k samples (each accuracy anywhere in [0, 1]) puts the group's metric
    inside the bounds; a group this rejects is one the full-group filter would reject too, whatever the rest are.
    prefix: the k samples pass the filter as a group of their own (a guess: it also drops groups that would pass).
    """
    k = len(accuracies)
    if not 0 < k < n:
        raise ValueError(f"can_still_pass needs 0 < k < n samples drawn (got k={k}, n={n})")
    if rule == "prefix":
        return filter_group(accuracies, metric, lower, upper).kept
    if rule != "feasible":
        raise ValueError(f"unknown partial-group rule '{rule}' (feasible | prefix)")
    rest = n - k
    if metric == "full_match_fraction":
        done = sum(1 for a in accuracies if a >= 1.0 - FULL_MATCH_TOL)
        # the metric is j / n for a whole number j of full matches: some j in [done, done + rest] inside the bounds
        return any(lower - BOUND_TOL <= j / n <= upper + BOUND_TOL for j in range(done, done + rest + 1))
    if metric == "mean_accuracy":
        s = math.fsum(accuracies)
        return s / n <= upper + BOUND_TOL and (s + rest) / n >= lower - BOUND_TOL
    raise ValueError(f"unknown filter metric '{metric}' (full_match_fraction | mean_accuracy)")
