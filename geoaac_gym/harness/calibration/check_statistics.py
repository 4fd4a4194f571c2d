"""The calibration check's statistics on arrays: k50 of every generation, the
between-observation share of its variance, ρ with the reference boundary, and the verdict.

:func:`check_traces` computes them all from N generations of O observations; :func:`judge`
applies the pre-registered :data:`CRITERION` (docs/calibration.md).

>>> k50 = np.array([[4, 4, 4], [9, 9, 9]])        # constant within each observation
>>> float(variance_share(k50)["eta2"])
1.0
>>> float(variance_share(np.array([[4, 9, 6], [9, 6, 4]]))["eta2"])   # equal means
0.0
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from geoaac_gym.geometry import EPS, boundary, prefix_geometry, temporal_weights
from geoaac_gym.harness.calibration.analysis import pooled_scale, within_groups
from geoaac_gym.harness.stats import (
    bootstrap_counts,
    bootstrap_spearman,
    percentile_ci,
    spearman_by_column,
    warnings_ignored,
)
from geoaac_gym.utils.validation import check_int

__all__ = [
    "CRITERION",
    "boundary_correlation",
    "bootstrap_share",
    "check_traces",
    "generation_boundaries",
    "judge",
    "reference_boundaries",
    "reference_profile",
    "variance_share",
]

#: The pre-registered rule, fixed in docs/calibration.md before any number of the check was
#: computed: the brief's example thresholds.
CRITERION: dict[str, Any] = {
    "min_observations": 30,
    "min_between_share": 0.5,
    "min_rho": 0.3,
    "min_rho_ci_low": 0.1,
    "text": (
        "A setting has within-chunk structure worth a study regime if, with at least 30 "
        "observations kept, (1) the between-observation share of k50's variance (eta^2 = "
        "SS_between / SS_total of the one-way ANOVA over observations, k50 from the profile "
        "U~ of the paper-exact geoaac selector) is >= 0.5, (2) the mean rho over the N "
        "generations (Spearman across observations of one generation's k50 with the k50 of "
        "the observation's N-sample reference profile R_k) is >= 0.3, and (3) the lower end "
        "of rho's 95% bootstrap interval is > 0.1. Fixed before any number of the check was "
        "computed; the baseline is judged by the same rule (it is the study's clean regime "
        "already); secondary numbers (ICC(1), the uncorrected profile U) are not part of it."
    ),
}


def _k50_matrix(k50: npt.ArrayLike) -> np.ndarray:
    k50 = np.asarray(k50, dtype=np.float64)
    if k50.ndim != 2 or k50.shape[0] < 2 or k50.shape[1] < 2:
        raise ValueError(
            f"k50 must have shape (O, N) with O >= 2 observations and N >= 2 generations, "
            f"got {k50.shape}"
        )
    return k50


def variance_share(k50: npt.ArrayLike) -> dict[str, float]:
    """The one-way ANOVA of k50 (O, N) with the observation as the factor.

    Returns:
        ``eta2`` = SS_B / SS_T = Var_o(k̄_o) / Var(k50) (population variances),
        ``within_share`` = 1 − η², the random-effects ``icc1`` = (MS_B − MS_W) / (MS_B +
        (N − 1)·MS_W), ``total_variance``, ``between_variance`` (of the means) and
        ``within_variance`` (the mean of the observations' variances); the shares are NaN
        when k50 is constant.

    >>> s = variance_share(np.array([[2.0, 4.0], [6.0, 8.0]]))  # means 3, 7; within ±1
    >>> [float(s[k]) for k in ("total_variance", "between_variance", "within_variance", "eta2")]
    [5.0, 4.0, 1.0, 0.8]
    """
    k50 = _k50_matrix(k50)
    obs, count = k50.shape
    means = k50.mean(axis=1)
    between = float(means.var())  # Var_o(k̄_o), population
    within = float(k50.var(axis=1).mean())  # mean over o of the population variance
    total = between + within  # = k50.var(): the law of total variance, balanced design
    ms_between = count * obs * between / (obs - 1)
    ms_within = count * obs * within / (obs * (count - 1))
    nan = math.nan
    denominator = ms_between + (count - 1) * ms_within
    return {
        "eta2": between / total if total > 0 else nan,
        "within_share": within / total if total > 0 else nan,
        "icc1": (ms_between - ms_within) / denominator if denominator > 0 else nan,
        "total_variance": total,
        "between_variance": between,
        "within_variance": within,
    }


def bootstrap_share(k50: npt.ArrayLike, counts: np.ndarray) -> np.ndarray:
    """η² of :func:`variance_share` in each bootstrap resample of the observations: (B,).

    ``counts`` (B, O) from :func:`~geoaac_gym.harness.stats.bootstrap_counts`; observation o
    enters resample b ``counts[b, o]`` times with all its N generations.

    >>> k50 = np.array([[2.0, 4.0], [6.0, 8.0], [1.0, 1.0]])
    >>> float(bootstrap_share(k50, np.array([[1, 1, 0]]))[0])   # the first two: 0.8
    0.8
    """
    k50 = _k50_matrix(k50)
    counts = np.asarray(counts, dtype=np.float64)
    if counts.ndim != 2 or counts.shape[1] != k50.shape[0]:
        raise ValueError(f"counts must have shape (B, O={k50.shape[0]}), got {counts.shape}")
    weights = counts / counts.sum(axis=1, keepdims=True)
    means, own = k50.mean(axis=1), k50.var(axis=1)
    grand = weights @ means
    between = weights @ means**2 - grand**2
    within = weights @ own
    total = between + within
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(total > 0, np.maximum(between, 0.0) / total, np.nan)


def generation_boundaries(
    velocities: npt.ArrayLike,
    times: npt.ArrayLike | None = None,
    *,
    corrected: bool = True,
    eps: float = EPS,
) -> np.ndarray:
    """k50 of every generation, (...): ``boundary`` of its Ũ_k (``corrected``) or U_k.

    ``velocities`` (..., T, H, D), as the GeoAAC selector reads them (T >= 2).
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.ndim < 3 or velocities.shape[-3] < 2:
        raise ValueError(
            f"velocities must have shape (..., T, H, D) with T >= 2, got {velocities.shape}"
        )
    weights = temporal_weights(velocities.shape[-3]) if corrected else None
    return boundary(prefix_geometry(velocities, times, weights, eps), eps)[0]


def reference_profile(actions: npt.ArrayLike, scale: npt.ArrayLike | None = None) -> np.ndarray:
    """R_k^{(o)}: the per-element variance of all N generations' prefixes, (O, H).

    ``actions`` (O, N, H, D) standardised by ``scale`` (D,) (default
    :func:`~geoaac_gym.harness.calibration.analysis.pooled_scale`);
    ``R_k = Σ_i ‖P_i − m̄‖² / ((N − 1)·k·D)``, ``P_i = vec(A_i[:k] / σ)``.

    >>> a = np.array([0.0, 2.0, 4.0, 2.0, 6.0, 0.0]).reshape(1, 3, 2, 1)  # N=3, H=2
    >>> # step 1: {0, 4, 6}, SS = 56/3, R_1 = SS / 2; step 2: {2, 2, 0}, SS = 8/3, R_2 = 64/3 / 4
    >>> np.round(reference_profile(a, np.ones(1)), 6).tolist()
    [[9.333333, 5.333333]]
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 4 or actions.shape[1] < 2:
        raise ValueError(f"actions must have shape (O, N >= 2, H, D), got {actions.shape}")
    count, horizon, dim = actions.shape[1:]
    scale = pooled_scale(actions) if scale is None else np.asarray(scale, dtype=np.float64)
    if scale.shape != (dim,) or not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError(f"scale must hold {dim} positive finite numbers, got {scale!r}")
    standard = actions / scale
    deviation = standard - standard.mean(axis=1, keepdims=True)
    per_step = np.einsum("onhd,onhd->oh", deviation, deviation)  # Σ_i ‖Ã_i,h − m̄_h‖²
    elements = (count - 1) * dim * np.arange(1, horizon + 1, dtype=np.float64)
    return np.cumsum(per_step, axis=-1) / elements


def reference_boundaries(
    actions: npt.ArrayLike, scale: npt.ArrayLike | None = None, eps: float = EPS
) -> np.ndarray:
    """k50 of each observation's reference profile :func:`reference_profile`: (O,) ints."""
    return boundary(reference_profile(actions, scale), eps)[0]


def boundary_correlation(
    k50: npt.ArrayLike, reference: npt.ArrayLike, counts: np.ndarray
) -> dict[str, Any]:
    """ρ = mean_i Spearman_o(k50[o, i], reference[o]) and its bootstrap interval.

    ``k50`` (O, N), ``reference`` (O,), ``counts`` (B, O). Undefined ρ_i (a constant column)
    are left out of the mean (``undefined_generations`` counts them); ``undefined_resamples``
    counts the resamples with no defined ρ_i.

    >>> k50 = np.array([[1, 2], [2, 1], [3, 3]]); ref = np.array([1, 2, 3])
    >>> float(boundary_correlation(k50, ref, np.array([[1, 1, 1]]))["value"])   # (1 + 0.5) / 2
    0.75
    """
    k50 = _k50_matrix(k50)
    reference = np.asarray(reference, dtype=np.float64)
    if reference.shape != k50.shape[:1]:
        raise ValueError(f"reference must have shape ({k50.shape[0]},), got {reference.shape}")
    per_generation = spearman_by_column(k50, reference[:, None])  # (N,)
    with warnings_ignored():
        boot = np.nanmean(bootstrap_spearman(k50, reference[:, None], counts), axis=1)
        value = float(np.nanmean(per_generation))
        spread = float(np.nanstd(per_generation))
    low, high = percentile_ci(boot)
    return {
        "value": value,
        "ci_low": float(low),
        "ci_high": float(high),
        "generation_std": spread,
        "undefined_generations": int(np.isnan(per_generation).sum()),
        "undefined_resamples": int(np.isnan(boot).sum()),
    }


def _histogram(values: np.ndarray, horizon: int) -> list[int]:
    """How often each of 1..H occurs."""
    return np.bincount(np.asarray(values, dtype=np.int64).ravel(), minlength=horizon + 1)[
        1 : horizon + 1
    ].tolist()


def check_traces(
    actions: npt.ArrayLike,
    velocities: npt.ArrayLike,
    times: npt.ArrayLike | None = None,
    *,
    bootstrap: int = 1000,
    seed: int = 3000,
    eps: float = EPS,
    groups: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """The check's numbers from N generations of O observations.

    Args:
        actions: (O, N, H, D) the chunks.
        velocities: (O, N, T, H, D) their velocity traces.
        times: (T,) the flow times (default ``t / T``).
        bootstrap: resamples for the 95 % intervals.
        seed: seeds the resamples.
        eps: the ε of the geometry.
        groups: a label per observation (its task): adds ``within_group``, η² and ρ within
            each group of at least 3 observations and their means (point estimates).

    Returns:
        For the corrected profile Ũ (``corrected``) and U (``uncorrected``): ``share``
        (:func:`variance_share` with η²'s interval), ``rho`` (:func:`boundary_correlation`),
        ``k50`` (O, N), its histogram over 1..H, ``mean_k50``; and ``reference_k50`` (O,),
        its histogram and the pooled ``scale``.
    """
    actions = np.asarray(actions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    if actions.ndim != 4 or velocities.ndim != 5 or velocities.shape[:2] != actions.shape[:2]:
        raise ValueError(
            f"actions (O, N, H, D) and velocities (O, N, T, H, D) must agree, got "
            f"{actions.shape}, {velocities.shape}"
        )
    obs, _, horizon, _ = actions.shape
    if obs < 3:
        raise ValueError(f"a rank correlation across observations needs O >= 3, got O={obs}")
    counts = bootstrap_counts(obs, check_int(bootstrap, "bootstrap", 1), seed)
    scale = pooled_scale(actions)
    reference = reference_boundaries(actions, scale, eps)
    out: dict[str, Any] = {"observations": obs, "samples": int(actions.shape[1])}
    for name, corrected in (("corrected", True), ("uncorrected", False)):
        k50 = generation_boundaries(velocities, times, corrected=corrected, eps=eps)
        low, high = percentile_ci(bootstrap_share(k50, counts))
        out[name] = {
            "share": {
                **variance_share(k50),
                "eta2_ci_low": float(low),
                "eta2_ci_high": float(high),
            },
            "rho": boundary_correlation(k50, reference, counts),
            "k50": k50,
            "k50_histogram": _histogram(k50, horizon),
            "mean_k50": float(k50.mean()),
        }
        if groups is not None:
            out[name]["within_group"] = _within_groups(groups, k50, reference)
    out.update(
        reference_k50=reference,
        reference_k50_histogram=_histogram(reference, horizon),
        scale=scale,
        bootstrap=int(bootstrap),
    )
    return out


def _within_groups(groups: Sequence[Any], k50: np.ndarray, reference: np.ndarray) -> dict[str, Any]:
    """η² and ρ within each group of >= 3 observations, and their means over the groups."""

    def statistic(rows: np.ndarray) -> dict[str, Any]:
        with warnings_ignored():
            rho = np.nanmean(spearman_by_column(k50[rows], reference[rows, None]))
        return {
            "observations": int(rows.sum()),
            "eta2": variance_share(k50[rows])["eta2"],
            "rho": float(rho),
        }

    per_group, means = within_groups(groups, len(k50), statistic, ("eta2", "rho"))
    return {
        "groups": len(per_group),
        "eta2": float(means["eta2"]),
        "rho": float(means["rho"]),
        "per_group": per_group,
    }


def judge(
    observations: int, share: float, rho: dict[str, Any], criterion: dict | None = None
) -> dict:
    """The verdict of ``criterion`` (default :data:`CRITERION`): each condition and ``meets``.

    >>> judge(100, 0.62, {"value": 0.41, "ci_low": 0.2})["meets"]
    True
    >>> judge(100, 0.62, {"value": 0.41, "ci_low": 0.05})["checks"]["rho_ci_low"]
    False
    """
    rule = CRITERION if criterion is None else criterion

    def at_least(value: float | None, bound: float, strict: bool = False) -> bool:  # NaN/None: no
        if value is None or not math.isfinite(value):
            return False
        return value > bound if strict else value >= bound

    checks = {
        "observations": observations >= rule["min_observations"],
        "between_share": at_least(share, rule["min_between_share"]),
        "rho": at_least(rho.get("value"), rule["min_rho"]),
        "rho_ci_low": at_least(rho.get("ci_low"), rule["min_rho_ci_low"], strict=True),
    }
    return {"meets": all(checks.values()), "checks": checks}
