"""GeoAAC's equations as small pure functions (paper Sec. III-B/C, Eqs. 2-13).

Eqs. 2-10 (the prefix geometry and its boundary) are here; the motion terms, Eqs. 11-13,
and their quaternion helpers are :mod:`geoaac_gym.motion`'s, importable from here too.

Every choice the paper leaves open is fixed as ``docs/method.md`` states it. Each function
takes one trace or a batch: leading axes are carried through, so ``f(x[None])[0] == f(x)``.

Shapes: ``velocities`` (..., T, H, D), ``times`` (T,) or (..., T), ``profile`` (..., H),
``actions`` (..., H, D).

Example — the whole rule on a trace whose later actions vary more across denoising steps:

>>> import numpy as np
>>> T, H, D = 4, 8, 2
>>> v = np.ones((T, H, D))
>>> v[:, 5:] += np.arange(T)[:, None, None]      # actions 6..8 change during denoising
>>> profile = prefix_geometry(v, weights=temporal_weights(T))
>>> k50, k_hat = k50_boundary(profile)
>>> k50
6

One trace gives bit for bit what it gives inside a batch, and the results are exact at any
magnitude of the input (``docs/method.md``, Magnitude). NaN or infinity in an input is a
:class:`ValueError`.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

from geoaac_gym.motion import (
    axis_angle_to_quaternion,
    chunk_motion,
    compose_left_matrices,
    level_lower_bound,
    motion_level,
    motion_lower_bound,
    prefix_motion,
    quaternion_angle,
    quaternion_left_matrix,
    quaternion_multiply,
)
from geoaac_gym.utils.validation import check_int

__all__ = [
    "EPS",
    "axis_angle_to_quaternion",
    "boundary",
    "chunk_motion",
    "compose_left_matrices",
    "cumulative_evidence",
    "default_flow_times",
    "k50_boundary",
    "level_lower_bound",
    "local_variation",
    "motion_level",
    "motion_lower_bound",
    "positive_growth",
    "prefix_geometry",
    "prefix_motion",
    "prefix_velocity_norms",
    "quaternion_angle",
    "quaternion_left_matrix",
    "quaternion_multiply",
    "relative_growth",
    "temporal_weights",
]

#: The spec's ε, used wherever the caller does not set another.
EPS = 1e-8


def default_flow_times(steps: int) -> np.ndarray:
    """The spec's default flow times ``τ_t = t / T`` for ``t = 0..T-1``."""
    return np.arange(steps, dtype=np.float64) / steps


@lru_cache(maxsize=64)
def _temporal_weights(steps: int) -> np.ndarray:
    t = np.arange(steps - 1, dtype=np.float64)
    mid = (2.0 * t + 1.0) / (2.0 * steps)  # s̄_t = (s_t + s_{t+1}) / 2 with s_t = t / T
    raw = mid * (1.0 - mid) ** 2
    weights = raw / raw.mean() if steps > 1 else raw
    weights.setflags(write=False)  # cached and shared: nobody may change it
    return weights


def temporal_weights(steps: int) -> np.ndarray:
    """Eq. 4: stage weights ``w_t`` of the T-1 denoising transitions, mean 1.

    ``w_t = s̄_t (1 - s̄_t)^2 / mean_j[s̄_j (1 - s̄_j)^2]`` with ``s̄_t = (2t + 1) / (2T)``;
    the step index is used, not the flow time. T = 1 has no transition: an empty array.

    >>> temporal_weights(2)      # one transition: its weight is the mean, 1
    array([1.])
    >>> temporal_weights(3).round(6)   # s̄ = 1/6, 1/2: raw 25/216, 27/216
    array([0.961538, 1.038462])
    """
    return _temporal_weights(check_int(steps, "steps (T)", low=1))


def _abs_time_steps(times: Any, velocities: np.ndarray) -> np.ndarray:
    """|τ_{t+1} - τ_t| broadcastable against (..., T-1)."""
    steps = velocities.shape[-3]
    if times is None:
        return np.full(steps - 1, 1.0 / steps)
    times = np.asarray(times, dtype=np.float64)
    if times.shape[-1] != steps:
        raise ValueError(
            f"times must have T={steps} entries on its last axis, got shape {times.shape}"
        )
    return np.abs(np.diff(times, axis=-1))


# --- prefix norms, exact at any scale -----------------------------------------------------

#: Where S = Σ_t ‖v^(t)‖ of a chunk lies in this range, no square of the trace's larger
#: entries overflows (above ~1.3e154) or loses digits (below ~1.5e-154): each step's
#: ‖v^(t)‖² is at most S², the largest at least (S/T)². Outside it the trace is scaled
#: by a power of two first (exact).
_TOTAL_LOW, _TOTAL_HIGH = 2.0**-250, 2.0**300


def _trace_norms(velocities: np.ndarray) -> np.ndarray:
    """(..., T, H, D) -> (..., 2T-1, H): ``‖x_{1:k}‖`` of x = Δv^(t) (rows t < T-1) and
    x = v^(t) (rows T-1+t), k = 1..H: the squares summed over d by einsum (its inner loop
    runs along d, the same for a trace alone and in a batch), then over k by cumsum."""
    steps = velocities.shape[-3]
    if velocities.ndim == 3:  # one trace: [Δv; v] stacked, one einsum (fewer calls)
        stacked = np.empty((2 * steps - 1, *velocities.shape[-2:]))
        np.subtract(velocities[1:], velocities[:-1], out=stacked[: steps - 1])
        stacked[steps - 1 :] = velocities
        squares = np.einsum("...hd,...hd->...h", stacked, stacked)
    else:  # a batch: one einsum each, without copying the traces into a stack
        squares = np.empty((*velocities.shape[:-3], 2 * steps - 1, velocities.shape[-2]))
        change = np.subtract(velocities[..., 1:, :, :], velocities[..., :-1, :, :])
        np.einsum("...hd,...hd->...h", change, change, out=squares[..., : steps - 1, :])
        np.einsum("...hd,...hd->...h", velocities, velocities, out=squares[..., steps - 1 :, :])
    return np.sqrt(squares.cumsum(axis=-1, out=squares), out=squares)


def _trace_exponents(velocities: np.ndarray) -> np.ndarray | None:
    """Per trace, the power of two e with ``max|v| / 2^e`` in [0.5, 1) (0 for an all-zero
    trace); ``None`` when every e is 0. A ValueError for NaN or infinity."""
    largest = np.max(np.abs(velocities).reshape(velocities.shape[0], -1), axis=1)
    if not np.isfinite(largest).all():
        row = int(np.flatnonzero(~np.isfinite(largest))[0])
        raise ValueError(f"velocities must be finite, but trace {row} holds NaN or infinity")
    exponents = np.frexp(largest)[1]
    return exponents if exponents.any() else None


def _in_range(values: np.ndarray) -> bool:
    """Whether every Σ_t ‖v^(t)‖ lies where no square of the trace under- or overflowed
    (False for NaN)."""
    if values.size == 1:
        return _TOTAL_LOW <= float(values.reshape(())) <= _TOTAL_HIGH
    return bool(values.min() >= _TOTAL_LOW and values.max() <= _TOTAL_HIGH)


def _safe_trace_norms(velocities: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`_trace_norms` of the traces, scaled by 2^-e first (exact) where their squares
    would leave float64's normal range; and e (``None``: no trace was scaled). A trace that
    did not need the scaling gets the same bits either way."""
    norms = _trace_norms(velocities)
    totals = norms[:, velocities.shape[1] - 1 :, -1].sum(axis=1)  # Σ_t ‖v^(t)‖ per trace
    if velocities.shape[0] and not _in_range(totals):
        exponents = _trace_exponents(velocities)
        if exponents is not None:
            return _trace_norms(np.ldexp(velocities, -exponents[:, None, None, None])), exponents
    return norms, None


def _as_traces(velocities: Any) -> np.ndarray:
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.ndim < 3:
        raise ValueError(f"velocities must have shape (..., T, H, D), got {velocities.shape}")
    return velocities


def _unscaled(norms: np.ndarray, exponents: np.ndarray | None) -> np.ndarray:
    return norms if exponents is None else np.ldexp(norms, exponents[:, None, None])


def local_variation(velocities: np.ndarray, times: Any = None, eps: float = EPS) -> np.ndarray:
    """Eq. 2: ``b_k^(t) = ‖(v^(t+1)_{1:k} - v^(t)_{1:k}) / (|Δτ_t| + ε)‖_F``.

    Returns (..., T-1, H): transition t on axis -2, prefix length k = 1..H on axis -1.
    Computed as ``‖Δv_{1:k}‖ / (|Δτ_t| + ε)`` (the norm is homogeneous), which saves a pass.

    >>> v = np.zeros((2, 2, 1)); v[1] = [[3.0], [4.0]]
    >>> local_variation(v, times=[0.0, 1.0], eps=0.0)   # prefixes: |3|, ‖(3, 4)‖
    array([[3., 5.]])
    """
    velocities = _as_traces(velocities)
    lead, (steps, horizon, dim) = velocities.shape[:-3], velocities.shape[-3:]
    dtau = _abs_time_steps(times, velocities)
    norms, exponents = _safe_trace_norms(velocities.reshape(-1, steps, horizon, dim))
    change = _unscaled(norms[:, : steps - 1], exponents).reshape(*lead, steps - 1, horizon)
    return change / (dtau + eps)[..., None]


def prefix_velocity_norms(velocities: np.ndarray) -> np.ndarray:
    """``‖v^(t)_{1:k}‖_F`` for every step t and prefix k: (..., T, H)."""
    velocities = _as_traces(velocities)
    lead, (steps, horizon, dim) = velocities.shape[:-3], velocities.shape[-3:]
    norms, exponents = _safe_trace_norms(velocities.reshape(-1, steps, horizon, dim))
    return _unscaled(norms[:, steps - 1 :], exponents).reshape(*lead, steps, horizon)


def prefix_geometry(
    velocities: np.ndarray,
    times: Any = None,
    weights: np.ndarray | None = None,
    eps: float = EPS,
) -> np.ndarray:
    """Eq. 3 (``weights=None``) or Eq. 5 (``weights=temporal_weights(T)``): the profile (..., H).

    ``U_k = T · Σ_t w_t b_k^(t) / (Σ_{t=0}^{T-1} ‖v^(t)_{1:k}‖ + ε)``. With T = 1 there is no
    transition and the profile is all zeros (no geometry). Scale-free up to ε:
    ``Ũ(c·v) = N / (S + ε/c)`` with N, S those of v, at any magnitude.

    >>> v = np.zeros((2, 1, 1)); v[1] = 1.0      # T=2, dτ=1/2: b = 2, Σ‖v‖ = 1
    >>> prefix_geometry(v, eps=0.0)              # 2 · 2 / 1
    array([4.])
    >>> big = np.ones((3, 4, 2)) * np.arange(1, 4)[:, None, None]  # squares overflow at 1e200
    >>> with np.errstate(over="ignore", invalid="ignore"):  # NumPy would warn about them
    ...     huge = prefix_geometry(1e200 * big)
    >>> bool(np.allclose(huge, prefix_geometry(big), rtol=1e-7))
    True
    """
    velocities = _as_traces(velocities)
    lead, (steps, horizon, dim) = velocities.shape[:-3], velocities.shape[-3:]
    if weights is not None:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (steps - 1,):
            raise ValueError(
                f"weights must have shape (T-1,) = ({steps - 1},), got {weights.shape}"
            )
    if times is None and (weights is None or weights is _temporal_weights(steps)):
        reducer = _default_reducer(steps, weights is not None, eps)  # the common case, cached
    else:
        factor = steps / (_abs_time_steps(times, velocities) + eps)  # (T-1,) or (..., T-1)
        reducer = _reducer(factor if weights is None else factor * weights)
        if reducer.ndim > 2:  # one per trace: line them up with the flattened traces
            reducer = np.broadcast_to(reducer, (*lead, 2, 2 * steps - 1)).reshape(
                -1, 2, 2 * steps - 1
            )
    # Prefix norms of [Δv; v] (rows 0..T-2 ‖Δv_{1:k}‖, rows T-1.. ‖v_{1:k}‖); one product
    # with the (2, 2T-1) reducer per trace gives numerator and denominator of Eq. 5.
    if velocities.ndim == 3:  # one trace, the common case: no reshapes
        sums = reducer @ _trace_norms(velocities)
        if _TOTAL_LOW <= sums[1, -1] <= _TOTAL_HIGH:  # no square under- or overflowed
            return sums[0] / (sums[1] + eps)
    norms, exponents = _safe_trace_norms(velocities.reshape(-1, steps, horizon, dim))
    sums = reducer @ norms
    eps_term = eps if exponents is None else np.ldexp(eps, -exponents)[:, None]  # ε / 2^e
    return (sums[:, 0] / (sums[:, 1] + eps_term)).reshape(*lead, horizon)


def _reducer(factor: np.ndarray) -> np.ndarray:
    """(..., 2, 2T-1): row 0 weights the T-1 transitions by ``factor``, row 1 sums the T steps."""
    transitions = factor.shape[-1]
    reducer = np.zeros((*factor.shape[:-1], 2, 2 * transitions + 1))
    reducer[..., 0, :transitions] = factor
    reducer[..., 1, transitions:] = 1.0
    return reducer


@lru_cache(maxsize=64)
def _default_reducer(steps: int, corrected: bool, eps: float) -> np.ndarray:
    """The reducer for the default times ``t / T``: factors ``T · w_t / (1/T + ε)``."""
    factor = steps / (np.full(steps - 1, 1.0 / steps) + eps)
    reducer = _reducer(factor * _temporal_weights(steps) if corrected else factor)
    reducer.setflags(write=False)
    return reducer


def relative_growth(profile: np.ndarray, eps: float = EPS) -> np.ndarray:
    """Eq. 7: ``r_k = (Ũ_k - Ũ_{k-1}) / (|Ũ_{k-1}| + ε)`` for k = 2..H: (..., H-1).

    >>> relative_growth(np.array([1.0, 2.0, 1.0]), eps=0.0)
    array([ 1. , -0.5])
    """
    profile = np.asarray(profile, dtype=np.float64)
    return (profile[..., 1:] - profile[..., :-1]) / (np.abs(profile[..., :-1]) + eps)


def positive_growth(growth: np.ndarray) -> np.ndarray:
    """Eq. 8: ``e_k = max(r_k, 0)``."""
    return np.maximum(growth, 0.0)


def cumulative_evidence(evidence: np.ndarray) -> np.ndarray:
    """Eq. 9: ``F_1 = 0``, ``F_k = Σ_{i=2..k} e_i / Σ_{j=2..H} e_j``: (..., H) from (..., H-1).

    Where ``Σ e = 0`` there is no evidence and F is all zeros. ``F_H`` is exactly 1 otherwise.

    >>> cumulative_evidence(np.array([1.0, 0.0, 3.0]))
    array([0.  , 0.25, 0.25, 1.  ])
    """
    running = np.cumsum(np.asarray(evidence, dtype=np.float64), axis=-1)
    total = running[..., -1:] if running.shape[-1] else np.zeros((*running.shape[:-1], 1))
    if not np.isfinite(total).all():
        raise ValueError(
            "the profile's relative growth overflowed (eps = 0 with a zero profile value?)"
        )
    cdf = np.zeros((*running.shape[:-1], running.shape[-1] + 1))
    np.divide(running, total, out=cdf[..., 1:], where=total > 0.0)
    return cdf


def _boundary_1d(profile: np.ndarray, eps: float) -> tuple[int, float, np.ndarray]:
    """:func:`boundary` for one profile in plain floats: the same IEEE operations in the
    same order as the vectorised path, hence bit-identical results."""
    values = profile.tolist()
    horizon = len(values)
    running, total, prev = [0.0], 0.0, values[0]
    for cur in values[1:]:
        growth = (cur - prev) / (abs(prev) + eps)  # Eq. 7; eps > 0 keeps it non-NaN
        if growth > 0.0:  # Eq. 8, max(r, 0)
            total += growth
        running.append(total)
        prev = cur
    if not math.isfinite(total):
        raise ValueError(
            "the profile's relative growth overflowed (eps = 0 with a zero profile value?)"
        )
    if total <= 0.0:
        return horizon, float(horizon), np.zeros(horizon)
    cdf = [c / total for c in running]
    first = next(i for i, f in enumerate(cdf) if f >= 0.5)
    f_k, f_prev = cdf[first], cdf[first - 1]
    k_hat = first + 1.0 if f_k == 0.5 else first + (0.5 - f_prev) / (f_k - f_prev)
    return math.floor(k_hat + 0.5), k_hat, np.array(cdf)


def boundary(profile: np.ndarray, eps: float = EPS) -> tuple[Any, Any, np.ndarray]:
    """Eqs. 7-10 with every intermediate: ``(k50, k_hat, F)``, shapes (...), (...), (..., H).

    No positive growth (or H = 1): ``k50 = k_hat = H``. Otherwise the first k with
    ``F_k >= 0.5``; ``k_hat = k`` if ``F_k = 0.5`` exactly, else the linear interpolation
    ``(k-1) + (0.5 - F_{k-1}) / (F_k - F_{k-1})`` (Eq. 10); ``k50 = ⌊k_hat + ½⌋``.
    One profile (H,) gives ``(int, float, F)``.
    """
    profile = np.asarray(profile, dtype=np.float64)
    if profile.ndim == 1 and eps > 0:  # eps = 0 can divide by zero: the NumPy path handles it
        return _boundary_1d(profile, eps)
    lead, horizon = profile.shape[:-1], profile.shape[-1]
    k50, k_hat, cdf = _boundary_rows(profile.reshape(-1, horizon), eps)
    return k50.reshape(lead), k_hat.reshape(lead), cdf.reshape(*lead, horizon)


def _boundary_rows(profile: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`boundary` for profiles (B, H): the IEEE operations of :func:`_boundary_1d`, in
    its order, one vectorised call per step for all rows."""
    batch, horizon = profile.shape
    previous = profile[:, :-1]
    scale = np.abs(previous)
    scale += eps
    growth = np.subtract(profile[:, 1:], previous)  # Eq. 7
    growth /= scale
    np.maximum(growth, 0.0, out=growth)  # Eq. 8
    running = growth.cumsum(axis=1, out=growth)  # the running Σ e, in index order
    cdf = np.zeros((batch, horizon))
    if horizon > 1:
        total = running[:, -1:]
        if not total.max() < math.inf:  # NaN fails too
            raise ValueError(
                "the profile's relative growth overflowed (eps = 0 with a zero profile value?)"
            )
        # Eq. 9; where Σ e = 0 the running sums are 0 too, and 0 / (the smallest float) = 0
        np.divide(running, np.maximum(total, _TINY), out=cdf[:, 1:])
    evidence = cdf[:, -1] > 0.0  # F_H = 1 exactly where Σ e > 0
    first = np.argmax(cdf >= 0.5, axis=1)  # >= 1 where there is evidence (F_1 = 0)
    at = first + _row_offsets(batch, horizon)
    flat = cdf.reshape(-1)
    f_k, f_prev = flat.take(at), flat.take(at - 1)
    k_hat = np.full(batch, float(horizon))
    np.divide(0.5 - f_prev, f_k - f_prev, out=k_hat, where=evidence)  # Eq. 10
    k_hat += first
    k_hat = np.where(f_k == 0.5, first + 1.0, k_hat)
    k_hat = np.where(evidence, k_hat, float(horizon))
    return np.floor(k_hat + 0.5).astype(np.int64), k_hat, cdf


#: The smallest positive float64: max(Σ e, _TINY) is Σ e itself wherever Σ e > 0.
_TINY = float(np.nextafter(0.0, 1.0))


@lru_cache(maxsize=64)
def _row_offsets(batch: int, horizon: int) -> np.ndarray:
    offsets = np.arange(batch) * horizon
    offsets.setflags(write=False)
    return offsets


def k50_boundary(profile: np.ndarray, eps: float = EPS) -> tuple[Any, Any]:
    """Eqs. 7-10: the geometry-based execution boundary ``(k50, k_hat)``.

    One profile (H,) gives ``(int, float)``; a batch (B, H) gives two (B,) arrays.

    >>> k50_boundary(np.array([1.0, 1.0, 2.0, 2.0]))       # all growth at k = 3: F = 0, 0, 1, 1
    (3, 2.5)
    >>> k50_boundary(np.array([3.0, 2.0, 1.0]))            # no positive growth: k50 = H
    (3, 3.0)
    """
    k50, k_hat, _ = boundary(profile, eps)
    if np.ndim(k50) == 0:
        return int(k50), float(k_hat)
    return k50, k_hat
