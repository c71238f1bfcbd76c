"""Paired comparisons of success: the exact McNemar test and Newcombe's interval for the
difference of two paired proportions.

Both are pure functions of the counts of a paired 2 x 2 table (the same scenes run at
two settings A and B; a run succeeds when it reaches the goal)::

                    B reached   B not
        A reached       a         b
        A not           c         d

with ``n = a + b + c + d`` pairs. A's success rate is ``(a + b) / n``, B's ``(a + c) / n``,
their difference ``(b - c) / n``: only the discordant pairs ``b`` (A reached, B not) and
``c`` (B reached, A not) tell the settings apart.
"""

from __future__ import annotations

import functools
import math

Z95 = 1.959963984540054  # two-sided 95% normal quantile
EXACT_LIMIT = 2000  # discordant pairs up to which the binomial tail is summed in exact integers


def _count(value, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or value < 0:
        raise ValueError(f"{name} must be a count (an integer >= 0), got {value!r}")
    return int(value)


@functools.lru_cache(maxsize=65536)
def binomial_half_cdf(k: int, n: int) -> float:
    """``P(X <= k)`` for ``X ~ Binomial(n, 1/2)``.

    Up to :data:`EXACT_LIMIT` trials the tail ``sum_{j <= k} C(n, j) / 2^n`` is summed in
    exact integers and divided once (correctly rounded). Above it the terms are summed in
    floating point from ``j = k`` down, each from the one above by ``t(j - 1) = t(j) * j /
    (n - j + 1)``, starting from ``log t(k) = lgamma(n + 1) - lgamma(k + 1) - lgamma(n - k +
    1) - n log 2`` and stopping when a term no longer changes the sum. The log-gamma
    difference limits the relative error to about ``1e-16 n log n`` (1e-9 at 250,000
    trials), far below what a p-value needs. ``k > n / 2`` is taken from the other tail.
    """
    n = _count(n, "n")
    if isinstance(k, bool) or int(k) != k:
        raise ValueError(f"k must be an integer, got {k!r}")
    k = int(k)
    if k < 0:
        return 0.0
    if k >= n:
        return 1.0
    if n <= EXACT_LIMIT:
        total, term = 0, 1
        for j in range(k + 1):
            total += term
            term = term * (n - j) // (j + 1)
        return min(1.0, total / (1 << n))
    if 2 * k > n:
        return 1.0 - binomial_half_cdf(n - k - 1, n)
    log_top = math.lgamma(n + 1) - math.lgamma(k + 1) - math.lgamma(n - k + 1) - n * math.log(2.0)
    total, term = 1.0, 1.0  # relative to t(k)
    for j in range(k, 0, -1):
        term *= j / (n - j + 1)
        total += term
        if term < 1e-17 * total:
            break
    return min(1.0, math.exp(log_top + math.log(total)))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value for ``only_a`` pairs where A alone succeeded and
    ``only_b`` where B alone did.

    Under the null hypothesis (A and B succeed equally often) each of the ``m = only_a +
    only_b`` discordant pairs goes either way with probability 1/2, so::

        p = min(1, 2 * P(X <= min(only_a, only_b))),   X ~ Binomial(m, 1/2)

    and ``p = 1`` when there is no discordant pair. The concordant pairs do not enter.
    """
    b, c = _count(only_a, "only_a"), _count(only_b, "only_b")
    m = b + c
    if m == 0:
        return 1.0
    return min(1.0, 2.0 * binomial_half_cdf(min(b, c), m))


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """95% Wilson score interval for a binomial proportion of ``successes`` in ``n``
    (``(nan, nan)`` when n = 0)."""
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def newcombe_paired_interval(a: int, b: int, c: int, d: int, z: float = Z95) -> tuple[float, float]:
    """95% interval (``z`` = 1.96) for the paired difference ``theta = (b - c) / n`` of
    success rates: Newcombe (1998), "Improved confidence intervals for the difference
    between binomial proportions based on paired data", Statistics in Medicine 17,
    2635-2650, method 10 (score interval, no continuity correction on the marginals).

    With ``p_A = (a + b) / n``, ``p_B = (a + c) / n`` and ``[l_A, u_A]``, ``[l_B, u_B]``
    their Wilson score intervals (:func:`wilson_interval`)::

        phi   = C / sqrt((a + b)(c + d)(a + c)(b + d))     (0 when a margin is 0)
        C     = ad - bc - n/2   if ad - bc > n/2
                0               if 0 <= ad - bc <= n/2
                ad - bc         if ad - bc < 0
        delta   = sqrt((p_A - l_A)^2 - 2 phi (p_A - l_A)(u_B - p_B) + (u_B - p_B)^2)
        epsilon = sqrt((u_A - p_A)^2 - 2 phi (u_A - p_A)(p_B - l_B) + (p_B - l_B)^2)
        interval = [theta - delta, theta + epsilon]

    ``phi`` is the correlation of the two outcomes over the pairs (with Newcombe's
    correction of ``ad - bc`` by ``n/2``, which his published limits use): correlated
    outcomes, as on shared scenes, narrow the interval. It lies within [-1, 1], contains
    ``theta``, and tends to the Wald interval ``theta +- z sqrt(b + c - (b - c)^2 / n) / n``
    as ``n`` grows. ``(nan, nan)`` when ``n = 0``.
    """
    a, b, c, d = (_count(v, name) for v, name in ((a, "a"), (b, "b"), (c, "c"), (d, "d")))
    n = a + b + c + d
    if n == 0:
        return (math.nan, math.nan)
    pa, pb = (a + b) / n, (a + c) / n
    la, ua = wilson_interval(a + b, n, z)
    lb, ub = wilson_interval(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    cross = a * d - b * c
    if margins == 0:
        phi = 0.0
    else:
        corrected = cross - n / 2 if cross > n / 2 else (0.0 if cross >= 0 else cross)
        phi = corrected / math.sqrt(margins)
    theta = (b - c) / n
    dla, dua, dlb, dub = pa - la, ua - pa, pb - lb, ub - pb
    delta = math.sqrt(max(0.0, dla * dla - 2 * phi * dla * dub + dub * dub))
    epsilon = math.sqrt(max(0.0, dua * dua - 2 * phi * dua * dlb + dlb * dlb))
    return (max(-1.0, theta - delta), min(1.0, theta + epsilon))


def paired_counts(reached_a, reached_b) -> tuple[int, int, int, int]:
    """``(a, b, c, d)`` of two equally long boolean sequences (pair i: A's and B's outcome
    on the same scene)."""
    import numpy as np

    ra, rb = np.asarray(reached_a, dtype=bool), np.asarray(reached_b, dtype=bool)
    if ra.shape != rb.shape:
        raise ValueError(f"paired outcomes must have one shape, got {ra.shape} and {rb.shape}")
    a = int(np.count_nonzero(ra & rb))
    b = int(np.count_nonzero(ra & ~rb))
    c = int(np.count_nonzero(~ra & rb))
    return a, b, c, ra.size - a - b - c


def paired_comparison(a: int, b: int, c: int, d: int) -> dict:
    """The statistics of one paired table, as ``apfjax compare`` reports them: ``n``,
    ``success_a``, ``success_b``, ``difference`` (A - B) with its Newcombe interval
    ``diff_ci_low`` / ``diff_ci_high``, the discordant counts ``only_a`` (= b) and
    ``only_b`` (= c), and the exact McNemar ``mcnemar_p``."""
    n = a + b + c + d
    lo, hi = newcombe_paired_interval(a, b, c, d)
    return {
        "n": n,
        "success_a": (a + b) / n if n else math.nan,
        "success_b": (a + c) / n if n else math.nan,
        "difference": (b - c) / n if n else math.nan,
        "diff_ci_low": lo,
        "diff_ci_high": hi,
        "only_a": b,
        "only_b": c,
        "mcnemar_p": mcnemar_exact(b, c),
    }


def sign_test(positive: int, negative: int) -> float:
    """Two-sided exact sign test: ``positive`` units went one way, ``negative`` the other
    (ties dropped before). The same binomial tail as :func:`mcnemar_exact` (each of the
    ``positive + negative`` units goes either way with probability 1/2 under the null), so
    it equals ``scipy.stats.binomtest(positive, positive + negative, 0.5).pvalue``."""
    return mcnemar_exact(positive, negative)


def holm(pvalues) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (same order as given).

    With the ``m`` p-values sorted ascending, ``p_(1) <= ... <= p_(m)``, the adjusted value
    of the j-th is ``max_{i <= j} min(1, (m - i + 1) p_(i))``: it controls the chance of any
    false rejection in the family at the nominal level, whatever their dependence."""
    p = [float(v) for v in pvalues]
    order = sorted(range(len(p)), key=lambda i: p[i])
    out = [math.nan] * len(p)
    running = 0.0
    for rank, i in enumerate(order):
        if math.isnan(p[i]):
            continue
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        out[i] = running
    return out


BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0


def bootstrap_mean_interval(values, *, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                            level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` (n,): ``resamples`` draws of
    n values with replacement from a ``numpy.random.default_rng(seed)`` stream, so the same
    values always give the same interval. ``(nan, nan)`` for no values; one value gives a
    zero-width interval."""
    import numpy as np

    v = np.asarray(values, dtype=np.float64)
    n = v.size
    if n == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    chunk = max(1, min(resamples, 20_000_000 // n))  # at most about 160 MB of indices at once
    for start in range(0, resamples, chunk):
        k = min(chunk, resamples - start)
        means[start:start + k] = v[rng.integers(0, n, size=(k, n))].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return (float(lo), float(hi))


def median_interval(values, level: float = 0.95) -> tuple[float, float]:
    """Distribution-free interval for the median of ``values`` (n,): the order statistics
    ``x_(k)`` and ``x_(n - k + 1)`` with k the largest count such that
    ``P(X < k) <= (1 - level) / 2``, ``X ~ Binomial(n, 1/2)`` (coverage at least ``level``
    for any continuous distribution). ``(nan, nan)`` when n is too small for any such k
    (n < 6 at 95%)."""
    import numpy as np

    x = np.sort(np.asarray(values, dtype=np.float64))
    n = x.size
    alpha = (1.0 - level) / 2.0
    k = 0
    while k + 1 <= n and binomial_half_cdf(k, n) <= alpha:  # P(X <= k) = P(X < k + 1)
        k += 1
    if k == 0:
        return (math.nan, math.nan)
    return (float(x[k - 1]), float(x[n - k]))


def wilcoxon_p(a, b) -> float:
    """Two-sided Wilcoxon signed-rank p of paired values (``scipy.stats.wilcoxon`` with its
    defaults: zero differences dropped, exact or normal by size). 1.0 when every
    difference is zero (nothing tells the two apart); nan without a pair."""
    import warnings

    import numpy as np
    from scipy.stats import wilcoxon

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.size == 0:
        return math.nan
    if np.all(a == b):
        return 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(wilcoxon(a, b).pvalue)


def paired_values(a, b) -> dict:
    """The statistics of one paired comparison of a per-run metric over the pairs (n,) of
    values ``a`` and ``b`` (finite): ``n``, the medians ``value_a`` and ``value_b``, the
    median paired difference ``difference`` = median(a - b) with its distribution-free
    interval :func:`median_interval`, ``only_a`` (pairs where A's value is the larger),
    ``only_b`` (B's), and the Wilcoxon signed-rank ``p`` (:func:`wilcoxon_p`)."""
    import numpy as np

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    d = a - b
    n = int(d.size)
    lo, hi = median_interval(d)
    return {
        "n": n,
        "value_a": float(np.median(a)) if n else math.nan,
        "value_b": float(np.median(b)) if n else math.nan,
        "difference": float(np.median(d)) if n else math.nan,
        "diff_ci_low": lo,
        "diff_ci_high": hi,
        "only_a": int(np.count_nonzero(d > 0)),
        "only_b": int(np.count_nonzero(d < 0)),
        "p": wilcoxon_p(a, b),
    }


def pooled_by_scene(diff_sum, count, a_sum, b_sum, *, seed: int = BOOTSTRAP_SEED) -> dict:
    """The pooled statistics of a comparison with the scene as the unit.

    diff_sum, count, a_sum, b_sum: (S,) per scene, the sums over the matched settings that
    ran it of (A - B), of 1, of A and of B (a run's 0/1 outcome, or its metric value).
    Each scene with ``count > 0`` is one unit: its mean difference ``d_s = diff_sum /
    count``. Returns ``n`` (scenes), ``value_a`` / ``value_b`` (the scenes' mean A and B),
    ``difference`` (mean of d_s) with a seeded percentile bootstrap interval over scenes
    (:func:`bootstrap_mean_interval`; nan with fewer than two scenes), ``only_a`` /
    ``only_b`` (scenes with d_s > 0 / < 0) and ``p``, the exact two-sided sign test on the
    scenes with d_s != 0 (nan without scenes)."""
    import numpy as np

    count = np.asarray(count, dtype=np.float64)
    used = count > 0
    d = np.asarray(diff_sum, dtype=np.float64)[used] / count[used]
    a = np.asarray(a_sum, dtype=np.float64)[used] / count[used]
    b = np.asarray(b_sum, dtype=np.float64)[used] / count[used]
    n = int(d.size)
    # One scene resamples to itself: an "interval" of one value would read as certainty.
    lo, hi = bootstrap_mean_interval(d, seed=seed) if n >= 2 else (math.nan, math.nan)
    pos, neg = int(np.count_nonzero(d > 0)), int(np.count_nonzero(d < 0))
    return {
        "n": n,
        "value_a": float(a.mean()) if n else math.nan,
        "value_b": float(b.mean()) if n else math.nan,
        "difference": float(d.mean()) if n else math.nan,
        "diff_ci_low": lo,
        "diff_ci_high": hi,
        "only_a": pos,
        "only_b": neg,
        "p": sign_test(pos, neg) if n else math.nan,  # no scene: no test, not p = 1
    }
