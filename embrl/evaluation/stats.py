"""Error bars for evaluation tables: how far a rate measured on N episodes could move on another N, and whether two
models evaluated on the same episodes differ by more than chance. Plain functions on plain data (pure Python, so
the numbers do not depend on which numpy is installed and the bootstrap is the same for a seed everywhere).

Conventions: no episode, no interval: every function that takes a count or a list returns None for zero
episodes (a table prints "-"), never a made-up (0, 0)."""

from __future__ import annotations

import math
import random
from statistics import NormalDist
from typing import Any, Dict, Hashable, Mapping, Optional, Sequence, Tuple

Interval = Tuple[float, float]


def wilson(successes: float, n: int, z: float = 1.96) -> Optional[Interval]:
    """Wilson score interval for a success rate. Chosen over the normal (Wald) interval because evaluations here have
    tens of episodes and rates near 0 or 1, where Wald collapses to zero width (0/10 -> [0, 0]) while Wilson still
    says 0/10 is compatible with up to 28%. `successes` may be fractional (a per-episode mean over seeds): the
    formula is continuous in the rate."""
    if n <= 0:
        return None
    p = min(max(successes / n, 0.0), 1.0)
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    # at p = 0 or 1 one bound is exactly 0 or 1 in exact arithmetic; floating point can miss it by an ulp
    return (max(0.0, center - half), min(1.0, center + half))


def bootstrap_mean_ci(values: Sequence[float], n_resamples: int = 2000, seed: int = 0, alpha: float = 0.05) -> Optional[Interval]:
    """Percentile bootstrap interval of the mean over episodes, for progress rate: a per-episode fraction in [0, 1]
    with no binomial shape, so the episodes themselves are resampled. A private Random(seed) makes the same
    records give the same interval on every run and machine. The bootstrap only knows the spread it was shown:
    identical values (one episode, or every episode at 0) give a zero-width interval, which understates the
    uncertainty; read the success rate's Wilson interval for small N."""
    xs = [float(v) for v in values]
    n = len(xs)
    if n == 0:
        return None
    if min(xs) == max(xs):  # every resample has the same mean; skip 2000 resamples that say so
        return (xs[0], xs[0])
    rng = random.Random(seed)
    means = sorted(sum(rng.choices(xs, k=n)) / n for _ in range(n_resamples))
    lo = means[max(0, math.floor(alpha / 2 * n_resamples))]
    hi = means[min(n_resamples - 1, math.ceil((1 - alpha / 2) * n_resamples) - 1)]
    return (lo, hi)


def sign_test_p(wins: int, losses: int) -> float:
    """Exact two-sided sign test: the probability, with wins and losses equally likely, of a split at least as
    uneven as this one. On 0/1 success it is McNemar's exact test (only the discordant episodes carry
    information). Integer arithmetic so that large counts do not underflow."""
    d = wins + losses
    if d == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(d, i) for i in range(k + 1))
    return min(1.0, 2 * tail / 2 ** d)


def paired(a_by_episode: Mapping[Hashable, float], b_by_episode: Mapping[Hashable, float]) -> Dict[str, Any]:
    """Model A against model B on the episodes both were evaluated on (the intersection of the keys): A wins an
    episode where its value is higher. Pairing removes the episodes' own difficulty from the comparison, which
    two separate intervals cannot: two overlapping intervals may still hide a consistent win. Episodes only one
    side has are counted (only_a, only_b) so that a table can say what it could not pair."""
    keys = [k for k in a_by_episode if k in b_by_episode]
    wins = sum(1 for k in keys if a_by_episode[k] > b_by_episode[k])
    losses = sum(1 for k in keys if a_by_episode[k] < b_by_episode[k])
    diff = sum(a_by_episode[k] - b_by_episode[k] for k in keys) / len(keys) if keys else None
    return {"n": len(keys), "wins": wins, "losses": losses, "ties": len(keys) - wins - losses,
            "p_value": sign_test_p(wins, losses), "mean_difference": diff,
            "only_a": len(a_by_episode) - len(keys), "only_b": len(b_by_episode) - len(keys)}


def detectable_difference(n: int, alpha: float = 0.05, power: float = 0.8, p: float = 0.5) -> Optional[float]:
    """The smallest success-rate difference that a comparison of two models on n episodes each detects with
    `power` at two-sided level `alpha`: (z_{1-alpha/2} + z_power) * sqrt(2 p (1 - p) / n), capped at 1. Taken at the
    worst case p = 0.5 and as if the two samples were independent, so it is an upper bound: the paired test on the
    same episodes does better when the models agree on most of them. A difference below it in a table of n
    episodes is no evidence either way."""
    if n <= 0:
        return None
    z = NormalDist().inv_cdf(1 - alpha / 2) + NormalDist().inv_cdf(power)
    return min(1.0, z * math.sqrt(2 * p * (1 - p) / n))


def fmt_ci(ci: Optional[Sequence[float]], digits: int = 3) -> str:
    """"[lo, hi]", or "-" where no interval could be computed (no episode, a summary from before intervals)."""
    if ci is None:
        return "-"
    lo, hi = ci
    return f"[{lo:.{digits}f}, {hi:.{digits}f}]"
