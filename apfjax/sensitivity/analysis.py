"""Global sensitivity indices of a design sweep's per-point metric (pure functions; SALib
computes the indices).

A Sobol' design (Saltelli's scheme, :mod:`apfjax.sweep.designs`) gives first-order ``S1``
and total ``ST`` indices with SALib's bootstrap confidence intervals over the design; a
Morris design gives ``mu_star`` (the mean absolute elementary effect, in units of the
metric per whole range of the parameter, a log range measured in its logarithm) and
``sigma``. Each point's metric is a mean over the point's scenes, so the indices also
vary with the scenes drawn: :func:`scene_intervals` resamples the scenes.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from apfjax.sweep.designs import problem

CONF_LEVEL = 0.95
RESAMPLES = 100  # SALib's resamples of the design for its confidence intervals
SCENE_RESAMPLES = 200  # resamples of the scenes for scene_intervals
UNSTABLE_HALF_WIDTH = 0.1  # a scene interval wider than +-this (in index units, Sobol') is unstable


@dataclasses.dataclass(frozen=True)
class Indices:
    """One parameter's indices in one group: ``values`` {index: value}, ``conf`` {index:
    SALib's half-width of its CONF_LEVEL interval}, ``scenes`` {index: (low, high), the
    CONF_LEVEL interval over scene resamples} (empty when not computed)."""

    parameter: str
    values: dict
    conf: dict
    scenes: dict = dataclasses.field(default_factory=dict)


def sobol_indices(names: list[str], Y: np.ndarray, *, seed: int = 0, resamples: int = RESAMPLES) -> list[Indices]:
    """S1 and ST of each of ``names`` from ``Y`` (P,), the metric at a Saltelli design's
    points in sampling order (P = n (D + 2))."""
    from SALib.analyze import sobol

    Y = np.asarray(Y, np.float64)
    if np.ptp(Y) == 0:  # a constant metric: nothing varies, every index is 0 (SALib divides by the variance)
        zero = {"S1": 0.0, "ST": 0.0}
        return [Indices(n, dict(zero), dict(zero)) for n in names]
    out = sobol.analyze(problem(names), Y, calc_second_order=False, num_resamples=resamples, conf_level=CONF_LEVEL,
                        seed=seed)
    return [Indices(n, {"S1": float(out["S1"][j]), "ST": float(out["ST"][j])},
                    {"S1": float(out["S1_conf"][j]), "ST": float(out["ST_conf"][j])}) for j, n in enumerate(names)]


def morris_indices(names: list[str], X: np.ndarray, Y: np.ndarray, *, levels: int, seed: int = 0,
                   resamples: int = RESAMPLES) -> list[Indices]:
    """mu_star and sigma of each of ``names`` from the design's unit-cube points ``X`` (P, D)
    and the metric ``Y`` (P,) at them, in sampling order (P = n (D + 1))."""
    from SALib.analyze import morris

    out = morris.analyze(problem(names), np.asarray(X, np.float64), np.asarray(Y, np.float64), num_resamples=resamples,
                         conf_level=CONF_LEVEL, num_levels=levels, seed=seed)
    return [Indices(n, {"mu_star": float(out["mu_star"][j]), "sigma": float(out["sigma"][j])},
                    {"mu_star": float(out["mu_star_conf"][j]), "sigma": float("nan")}) for j, n in enumerate(names)]


def analyse(kind: str, names: list[str], X: np.ndarray, V: np.ndarray, *, levels: int = 4, seed: int = 0,
            scene_resamples: int = SCENE_RESAMPLES) -> list[Indices]:
    """The indices of the point metric ``V.mean(1)``, V (P, S) the metric of each design
    point (sampling order) and scene, with their intervals over scene resamples.
    X: (P, D) the points in the unit cube (Morris)."""
    V = np.asarray(V, np.float64)

    def indices(Y, resamples=RESAMPLES):
        if kind == "sobol":
            return sobol_indices(names, Y, seed=seed, resamples=resamples)
        return morris_indices(names, X, Y, levels=levels, seed=seed, resamples=resamples)

    found = indices(V.mean(axis=1))
    return [dataclasses.replace(f, scenes=s) for f, s in zip(found, scene_intervals(indices, V, scene_resamples, seed))]


def scene_intervals(indices, V: np.ndarray, resamples: int, seed: int) -> list[dict]:
    """Per parameter, {index: (low, high)}: the CONF_LEVEL interval of each index over
    ``resamples`` resamples of the scenes (V's columns, drawn with replacement); empty
    with a single scene."""
    P, S = V.shape
    if S < 2 or resamples < 1:
        return [{} for _ in indices(V.mean(axis=1), 2)]
    rng = np.random.default_rng(seed)
    draws = []
    with warnings.catch_warnings(), np.errstate(all="ignore"):  # each draw's own (unused) intervals from 2 resamples
        warnings.simplefilter("ignore")
        for _ in range(resamples):
            draws.append(indices(V[:, rng.integers(0, S, S)].mean(axis=1), 2))
    alpha = (1 - CONF_LEVEL) / 2
    out = []
    for j, first in enumerate(draws[0]):
        out.append({k: tuple(float(q) for q in np.quantile([d[j].values[k] for d in draws], [alpha, 1 - alpha]))
                    for k in first.values})
    return out


def unstable(found: list[Indices]) -> float:
    """The widest half-width of the scene intervals of S1 and ST (0 when none)."""
    widths = [(hi - lo) / 2 for f in found for k, (lo, hi) in f.scenes.items() if k in ("S1", "ST")]
    return max(widths, default=0.0)
