"""Partial groups (experimental.partial_group=k): draw k of a group's n samples first and the rest only if the group
can still pass the filter. Experimental: measured on one small real run (repro-mini's RFT, 16 prompts, 16 steps:
10.5 -> 6.9 generated per trained sample at the same reward, docs/results/filter_waste_20261218/) and on the mock
curriculum (docs/benchmarks.md); it changes which groups train under the history rule, which the paper's
method does not."""

from __future__ import annotations

import math
from typing import Mapping, Optional, Sequence

import numpy as np

from embrl.filter import BOUND_TOL, FULL_MATCH_TOL, filter_group, sample_values

VALUE_GRID = 1000  # the predictive's values are kept in thousandths, so the sum of the rest is a short vector
HISTORY_PRIOR = 1.0  # pseudo-samples, half at 0 and half at 1: a prompt without history may still go either way


def pass_probability(accuracies: Sequence[float], n: int, history: Optional[Mapping[float, float]] = None,
                     metric: str = "full_match_fraction", lower: float = 0.1, upper: float = 0.9) -> float:
    """Probability that the finished group of n passes the filter, given its first k samples and the prompt's history.

    The rest are taken as n - k independent draws from a predictive over the metric's per-sample values: the
    prompt's earlier values (`history`, value -> weight, decayed by the caller), the k just drawn (weight 1 each)
    and HISTORY_PRIOR pseudo-samples split between 0 and 1. Exact for the sum of those draws (a convolution over a
    1/VALUE_GRID grid); a plug-in estimate, so with little history it leans on the k samples and the prior.
    """
    k = len(accuracies)
    if not 0 < k < n:
        raise ValueError(f"pass_probability needs 0 < k < n samples drawn (got k={k}, n={n})")
    drawn = sample_values(accuracies, metric)
    weights = np.zeros(VALUE_GRID + 1)
    weights[0] += HISTORY_PRIOR / 2
    weights[VALUE_GRID] += HISTORY_PRIOR / 2
    for v in drawn:
        weights[round(v * VALUE_GRID)] += 1.0
    for v, w in (history or {}).items():
        if w < 0 or not 0.0 <= v <= 1.0:
            raise ValueError(f"prompt history: value {v} with weight {w} (values in [0, 1], weights >= 0)")
        weights[round(v * VALUE_GRID)] += w
    support = np.nonzero(weights)[0]
    step = weights[support] / weights.sum()
    dist = np.ones(1)
    for _ in range(n - k):  # the distribution of the rest's summed values, one draw at a time
        nxt = np.zeros(len(dist) + VALUE_GRID)
        for idx, p in zip(support, step):
            nxt[idx: idx + len(dist)] += p * dist
        dist = nxt
    means = (math.fsum(drawn) + np.arange(len(dist)) / VALUE_GRID) / n
    inside = (means >= lower - BOUND_TOL) & (means <= upper + BOUND_TOL)
    return float(min(1.0, dist[inside].sum()))


def can_still_pass(accuracies: Sequence[float], n: int, metric: str = "full_match_fraction", lower: float = 0.1, upper: float = 0.9,
                   rule: str = "feasible", history: Optional[Mapping[float, float]] = None, min_pass: Optional[float] = None) -> bool:
    """Given the first samples of a group of n (experimental.partial_group): is it worth drawing the rest?

    feasible: some completion of the remaining n - k samples (each accuracy anywhere in [0, 1]) puts the group's metric
    inside the bounds; a group this rejects is one the full-group filter would reject too, whatever the rest are.
    prefix: the k samples pass the filter as a group of their own (a guess: it also drops groups that would pass).
    history: feasible, and the group passes with probability >= min_pass under the prompt's history (pass_probability;
    a prediction: it drops some groups that would pass, mostly those of prompts whose earlier groups were dropped).
    """
    k = len(accuracies)
    if not 0 < k < n:
        raise ValueError(f"can_still_pass needs 0 < k < n samples drawn (got k={k}, n={n})")
    if rule == "prefix":
        return filter_group(accuracies, metric, lower, upper).kept
    if rule == "history":
        if min_pass is None:
            raise ValueError("partial-group rule 'history' needs its threshold min_pass")
        # the tolerance: a certain pass sums to 1 only up to rounding, and min_pass=1 must finish it
        return (can_still_pass(accuracies, n, metric, lower, upper) and
                pass_probability(accuracies, n, history, metric, lower, upper) >= min_pass - 1e-9)
    if rule != "feasible":
        raise ValueError(f"unknown partial-group rule '{rule}' (feasible | prefix | history)")
    rest = n - k
    if metric == "full_match_fraction":
        done = sum(1 for a in accuracies if a >= 1.0 - FULL_MATCH_TOL)
        # the metric is j / n for a whole number j of full matches: some j in [done, done + rest] inside the bounds
        return any(lower - BOUND_TOL <= j / n <= upper + BOUND_TOL for j in range(done, done + rest + 1))
    if metric == "mean_accuracy":
        s = math.fsum(accuracies)
        return s / n <= upper + BOUND_TOL and (s + rest) / n >= lower - BOUND_TOL
    raise ValueError(f"unknown filter metric '{metric}' (full_match_fraction | mean_accuracy)")
