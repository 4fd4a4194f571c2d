"""The calibration's mathematics on arrays: the leave-one-out reference R_k, the stage-wise
terms c_k^{(t)}, the fidelity errors, and :func:`analyze_traces` (Figs. 3, 5a, 5b; the
formulas: docs/calibration.md).

>>> a = np.array([0.0, 1.0, 5.0]).reshape(1, 3, 1, 1)   # 1 observation, N=3, H=1, D=1
>>> leave_one_out_variance(a, np.ones(1))[0, :, 0]  # the others: {1, 5}, {0, 5}, {0, 1}
array([4.  , 6.25, 0.25])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from geoaac_gym.geometry import (
    EPS,
    local_variation,
    prefix_geometry,
    prefix_velocity_norms,
    temporal_weights,
)
from geoaac_gym.harness.stats import (
    bootstrap_counts,
    bootstrap_mean,
    bootstrap_spearman,
    percentile_ci,
    spearman_by_column,
    warnings_ignored,
)
from geoaac_gym.types import ChunkBatch
from geoaac_gym.utils.validation import check_int

__all__ = [
    "analyze_traces",
    "chunk_fidelity_errors",
    "leave_one_out_variance",
    "normalized_local_variation",
    "pooled_scale",
    "trace_errors",
    "within_groups",
]


# --- reference uncertainty -------------------------------------------------------------------


def pooled_scale(actions: np.ndarray) -> np.ndarray:
    """σ_d: the population std of each action dim over every other axis; 0 becomes 1.

    ``actions`` (..., D) -> (D,).

    >>> pooled_scale(np.array([[[0.0, 2.0], [2.0, 2.0]]]))
    array([1., 1.])
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim < 1 or actions.shape[-1] < 1 or actions.size == 0:
        raise ValueError(f"actions must have shape (..., D) with D >= 1, got {actions.shape}")
    scale = actions.reshape(-1, actions.shape[-1]).std(axis=0)
    return np.where(scale > 0.0, scale, 1.0)


def leave_one_out_variance(actions: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """R_k^{(o,i)}: the per-element variance of the other N − 1 samples' prefixes, (O, N, H).

    ``actions`` (O, N, H, D): N samples of each of O observations; ``scale`` (D,) the σ that
    standardises them (default :func:`pooled_scale` of ``actions``). For sample i and prefix
    k, ``R = Σ_{j≠i} ‖P_j − mean_{j≠i} P_j‖² / ((N − 1)·k·D)`` with ``P_j = vec(A_j[:k] / σ)``.
    Needs N >= 3 (two others make the smallest variance).
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 4:
        raise ValueError(f"actions must have shape (O, N, H, D), got {actions.shape}")
    count, horizon, dim = actions.shape[1:]
    if count < 3:
        raise ValueError(f"leave-one-out variance needs N >= 3 samples, got N={count}")
    scale = pooled_scale(actions) if scale is None else np.asarray(scale, dtype=np.float64)
    if scale.shape != (dim,) or not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError(f"scale must hold {dim} positive finite numbers, got {scale!r}")
    standard = actions / scale
    # No N × N loop: removing sample i from S (the squared deviations of all N samples from
    # their mean m̄) leaves S − N/(N−1)·‖Ã_i − m̄‖²; prefix sums over h give every k at once.
    deviation = standard - standard.mean(axis=1, keepdims=True)
    own = np.einsum("onhd,onhd->onh", deviation, deviation)  # ‖Ã_i,h − m̄_h‖², (O, N, H)
    total = own.sum(axis=1, keepdims=True)  # S_h, (O, 1, H)
    others = np.cumsum(total - count / (count - 1) * own, axis=-1)  # prefix sums over h ≤ k
    others = np.maximum(others, 0.0)  # rounding can leave -1e-17 where the others coincide
    elements = (count - 1) * dim * np.arange(1, horizon + 1, dtype=np.float64)
    return others / elements


# --- geometry and fidelity -------------------------------------------------------------------


def normalized_local_variation(
    velocities: np.ndarray, times: npt.ArrayLike | None = None, eps: float = EPS
) -> np.ndarray:
    """c_k^{(t)} = T·b_k^{(t)} / (Σ_{t'} ‖v^{(t')}_{1:k}‖ + ε): (..., T−1, H).

    The terms of Eq. 3: ``c.sum(axis=-2)`` is U_k and ``(w[:, None] * c).sum(axis=-2)`` is Ũ_k
    (up to rounding). ``velocities`` (..., T, H, D); ``times`` as for
    :func:`~geoaac_gym.geometry.local_variation`.

    >>> v = np.zeros((2, 1, 1)); v[1] = 1.0      # b = 1 / (1/2) = 2, Σ‖v‖ = 1
    >>> normalized_local_variation(v, eps=0.0)   # 2 · 2 / 1 = U_1
    array([[4.]])
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.ndim < 3:
        raise ValueError(f"velocities must have shape (..., T, H, D), got {velocities.shape}")
    steps = velocities.shape[-3]
    change = local_variation(velocities, times, eps)  # (..., T-1, H)
    magnitude = prefix_velocity_norms(velocities).sum(axis=-2)  # (..., H)
    return steps * change / (magnitude + eps)[..., None, :]


def chunk_fidelity_errors(batch: ChunkBatch) -> np.ndarray:
    """Max abs difference between each chunk of ``batch`` (with ``velocities`` and ``noise``)
    and the re-integration of its trace (:func:`geoaac_gym.policies.adapters.reintegrate`): (B,).
    """
    from geoaac_gym.policies.adapters import reintegrate

    return np.abs(reintegrate(batch) - batch.actions).max(axis=(-2, -1))


def trace_errors(
    actions: np.ndarray, velocities: np.ndarray, times: np.ndarray, noise: np.ndarray
) -> np.ndarray:
    """The fidelity error of each observation (the max over its N chunks) from arrays: (O,)."""
    obs, count = actions.shape[:2]
    batch = ChunkBatch(
        actions.reshape(obs * count, *actions.shape[2:]),
        velocities=velocities.reshape(obs * count, *velocities.shape[2:]),
        times=times,
        noise=noise.reshape(obs * count, *noise.shape[2:]),
    )
    return chunk_fidelity_errors(batch).reshape(obs, count).max(axis=1)


# --- the analysis ----------------------------------------------------------------------------


def _interval(point: np.ndarray, boot: np.ndarray) -> dict[str, Any]:
    low, high = percentile_ci(boot)
    return {"value": point, "ci_low": low, "ci_high": high}


def analyze_traces(
    actions: np.ndarray,
    velocities: np.ndarray,
    times: npt.ArrayLike | None = None,
    *,
    bootstrap: int = 1000,
    seed: int = 3000,
    eps: float = EPS,
    scale: np.ndarray | None = None,
    groups: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """Figs. 3, 5a and 5b from N generations of each of O observations.

    Args:
        actions: (O, N, H, D) the chunks.
        velocities: (O, N, T, H, D) their velocity traces, in evaluation order.
        times: (T,) the flow times (default ``t / T``).
        bootstrap: resamples of the observations for the 95 % intervals.
        seed: seeds the resamples (:func:`~geoaac_gym.harness.stats.bootstrap_counts`).
        eps: the ε of the geometry.
        scale: σ (D,); default :func:`pooled_scale` of ``actions``.
        groups: a label per observation (its task): adds ``within_group``, ρ_k within each
            group of at least 3 observations (``per_group``) and averaged over the groups
            (``U``, ``U_tilde``, ``difference``; point estimates).

    Returns:
        A dict of NumPy arrays and numbers: ``scale``, ``temporal_weights``, ``fig3`` (``U``,
        ``U_tilde``: ``value``/``ci_low``/``ci_high`` (H,) each, their means over k and the
        spread of the per-generation ρ), ``fig5a`` (``mean_c_H``, ``rho_at_H``,
        ``rho_mean_over_k``: (T−1,) with intervals; ``mean_c``, ``rho``: (T−1, H)), ``fig5b``
        (``difference`` (H,) and ``difference_mean_over_k``, paired intervals),
        ``reference`` (mean and median R_k) and ``bootstrap`` (resamples, undefined ones).
    """
    actions, velocities = _checked_traces(actions, velocities, bootstrap)
    obs, count, horizon, dim = actions.shape
    steps = velocities.shape[2]
    scale = pooled_scale(actions) if scale is None else np.asarray(scale, dtype=np.float64)
    weights = temporal_weights(steps)

    reference = leave_one_out_variance(actions, scale)  # (O, N, H)
    raw = prefix_geometry(velocities, times, None, eps)  # (O, N, H)
    corrected = prefix_geometry(velocities, times, weights, eps)
    stages = normalized_local_variation(velocities, times, eps)  # (O, N, T-1, H)
    counts = bootstrap_counts(obs, int(bootstrap), seed)
    fig3, boot = _prefix_correlations(raw, corrected, reference, counts)
    difference = fig3["U_tilde"]["value"] - fig3["U"]["value"]
    difference_boot = boot["U_tilde"] - boot["U"]
    extra = {}
    if groups is not None:
        extra["within_group"] = _within_groups(groups, raw, corrected, reference)
    return {
        "observations": obs,
        "samples": count,
        "horizon": horizon,
        "action_dim": dim,
        "denoising_steps": steps,
        "scale": scale,
        "temporal_weights": weights,
        "fig3": fig3,
        "fig5a": _stagewise(stages, reference, counts),
        "fig5b": {
            "difference": _interval(difference, difference_boot),
            "difference_mean_over_k": _interval(difference.mean(), difference_boot.mean(axis=1)),
            "resamples_with_improvement_over_k": float(np.mean(difference_boot.mean(axis=1) > 0.0)),
        },
        "reference": {
            "mean_R": reference.mean(axis=(0, 1)),
            "median_R": np.median(reference, axis=(0, 1)),
        },
        "bootstrap": {
            "resamples": int(bootstrap),
            "undefined_U": int(np.isnan(boot["U"]).any(axis=1).sum()),
            "undefined_U_tilde": int(np.isnan(boot["U_tilde"]).any(axis=1).sum()),
        },
        **extra,
    }


def _checked_traces(
    actions: npt.ArrayLike, velocities: npt.ArrayLike, bootstrap: int
) -> tuple[np.ndarray, np.ndarray]:
    """``actions`` (O, N, H, D) and ``velocities`` (O, N, T, H, D) as float64, checked."""
    actions = np.asarray(actions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    if actions.ndim != 4:
        raise ValueError(f"actions must have shape (O, N, H, D), got {actions.shape}")
    obs, count, horizon, dim = actions.shape
    if (
        velocities.ndim != 5
        or velocities.shape[:2] != (obs, count)
        or velocities.shape[3:] != (horizon, dim)
    ):
        raise ValueError(
            f"velocities must have shape (O, N, T, H, D) = ({obs}, {count}, T, {horizon}, "
            f"{dim}), got {velocities.shape}"
        )
    steps = velocities.shape[2]
    if steps < 2:
        raise ValueError(f"the traces need T >= 2 steps for any geometry, got T={steps}")
    if obs < 3:
        raise ValueError(f"a rank correlation across observations needs O >= 3, got O={obs}")
    check_int(bootstrap, "bootstrap", 1)
    return actions, velocities


def _prefix_correlations(
    raw: np.ndarray, corrected: np.ndarray, reference: np.ndarray, counts: np.ndarray
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Fig. 3: ρ_k of U and Ũ with R_k, averaged over the generations, with intervals; and
    the bootstrap values (B, H) of each."""
    fig3: dict[str, Any] = {}
    boot = {}
    for name, geometry in (("U", raw), ("U_tilde", corrected)):
        per_generation = spearman_by_column(geometry, reference)  # (N, H)
        rho = per_generation.mean(axis=0)
        with warnings_ignored():
            boot[name] = np.nanmean(bootstrap_spearman(geometry, reference, counts), axis=1)
        fig3[name] = {**_interval(rho, boot[name]), "generation_std": per_generation.std(axis=0)}
        fig3[f"{name}_mean_over_k"] = _interval(rho.mean(), boot[name].mean(axis=1))
    return fig3, boot


def _stagewise(stages: np.ndarray, reference: np.ndarray, counts: np.ndarray) -> dict[str, Any]:
    """Fig. 5a: the mean c_H^{(t)} and ρ(c_k^{(t)}, R_k) at k = H and over k, with intervals."""
    stage_rho = spearman_by_column(stages, reference[:, :, None, :]).mean(axis=0)  # (T-1, H)
    with warnings_ignored():
        stage_boot = np.nanmean(
            bootstrap_spearman(stages, reference[:, :, None, :], counts), axis=1
        )  # (B, T-1, H)
    per_observation_c_h = stages[..., -1].mean(axis=1)  # (O, T-1)
    return {
        "mean_c_H": _interval(
            per_observation_c_h.mean(axis=0), bootstrap_mean(per_observation_c_h, counts)
        ),
        "mean_c": stages.mean(axis=(0, 1)),  # (T-1, H)
        "rho_at_H": _interval(stage_rho[:, -1], stage_boot[:, :, -1]),
        "rho_mean_over_k": _interval(stage_rho.mean(axis=1), stage_boot.mean(axis=2)),
        "rho": stage_rho,  # (T-1, H)
    }


def _within_groups(
    groups: Sequence[Any], raw: np.ndarray, corrected: np.ndarray, reference: np.ndarray
) -> dict[str, Any]:
    """ρ_k of U and Ũ within each group (>= 3 observations), and their mean over the groups."""
    per_group, mean = within_groups(
        groups,
        raw.shape[0],
        lambda rows: {
            name: spearman_by_column(values[rows], reference[rows]).mean(axis=0)
            for name, values in (("U", raw), ("U_tilde", corrected))
        },
        ("U", "U_tilde"),
    )
    if not per_group:
        return {"groups": 0, "per_group": {}}
    return {
        "groups": len(per_group),
        "U": mean["U"],
        "U_tilde": mean["U_tilde"],
        "difference": mean["U_tilde"] - mean["U"],
        "per_group": per_group,
    }


def within_groups(
    groups: Sequence[Any],
    count: int,
    statistic: Callable[[np.ndarray], dict[str, Any]],
    keys: Sequence[str],
) -> tuple[dict[str, dict[str, Any]], dict[str, Any]]:
    """A statistic within each group of at least 3 observations, and its means over the groups.

    Args:
        groups: a label per observation (its task), ``count`` of them.
        count: how many observations there are.
        statistic: ``rows -> {key: value}`` of one group, ``rows`` its (count,) boolean mask.
        keys: the keys whose values are averaged over the groups (ignoring NaN).

    Returns:
        ``(per_group, means)``: the statistic of each group, by label in the order the labels
        first occur, and ``{key: nanmean over the groups (axis 0)}`` (NaN without groups).

    >>> per_group, means = within_groups("aaab", 4, lambda rows: {"n": rows.sum()}, ("n",))
    >>> {label: int(s["n"]) for label, s in per_group.items()}, float(means["n"])
    ({'a': 3}, 3.0)
    """
    labels = list(groups)
    if len(labels) != count:
        raise ValueError(f"groups must label the {count} observations, got {len(labels)}")
    per_group = {}
    for label in dict.fromkeys(labels):
        rows = np.array([g == label for g in labels])
        if rows.sum() >= 3:
            per_group[str(label)] = statistic(rows)
    with warnings_ignored():
        means = {
            key: np.nanmean([g[key] for g in per_group.values()], axis=0) if per_group else math.nan
            for key in keys
        }
    return per_group, means
