"""GeoAAC's equations as small pure functions (paper Sec. III-B/C, Eqs. 2-13).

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
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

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


def _prefix_norms(x: np.ndarray) -> np.ndarray:
    """``‖x_{1:k}‖_F`` over the last two axes (..., H, D) -> (..., H)."""
    return np.sqrt(np.cumsum(np.einsum("...hd,...hd->...h", x, x), axis=-1))


def local_variation(velocities: np.ndarray, times: Any = None, eps: float = EPS) -> np.ndarray:
    """Eq. 2: ``b_k^(t) = ‖(v^(t+1)_{1:k} - v^(t)_{1:k}) / (|Δτ_t| + ε)‖_F``.

    Returns (..., T-1, H): transition t on axis -2, prefix length k = 1..H on axis -1.
    Computed as ``‖Δv_{1:k}‖ / (|Δτ_t| + ε)`` (the norm is homogeneous), which saves a pass.

    >>> v = np.zeros((2, 2, 1)); v[1] = [[3.0], [4.0]]
    >>> local_variation(v, times=[0.0, 1.0], eps=0.0)   # prefixes: |3|, ‖(3, 4)‖
    array([[3., 5.]])
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    dtau = _abs_time_steps(times, velocities)
    change = _prefix_norms(velocities[..., 1:, :, :] - velocities[..., :-1, :, :])
    return change / (dtau + eps)[..., None]


def prefix_velocity_norms(velocities: np.ndarray) -> np.ndarray:
    """``‖v^(t)_{1:k}‖_F`` for every step t and prefix k: (..., T, H)."""
    return _prefix_norms(np.asarray(velocities, dtype=np.float64))


def prefix_geometry(
    velocities: np.ndarray,
    times: Any = None,
    weights: np.ndarray | None = None,
    eps: float = EPS,
) -> np.ndarray:
    """Eq. 3 (``weights=None``) or Eq. 5 (``weights=temporal_weights(T)``): the profile (..., H).

    ``U_k = T · Σ_t w_t b_k^(t) / (Σ_{t=0}^{T-1} ‖v^(t)_{1:k}‖ + ε)``. With T = 1 there is no
    transition and the profile is all zeros (no geometry). The per-transition factors
    ``T · w_t / (|Δτ_t| + ε)`` are applied to the (..., T-1, H) prefix norms, not to the trace.

    >>> v = np.zeros((2, 1, 1)); v[1] = 1.0      # T=2, dτ=1/2: b = 2, Σ‖v‖ = 1
    >>> prefix_geometry(v, eps=0.0)              # 2 · 2 / 1
    array([4.])
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.ndim < 3:
        raise ValueError(f"velocities must have shape (..., T, H, D), got {velocities.shape}")
    steps = velocities.shape[-3]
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
    # One pass of prefix norms over [Δv; v]: rows 0..T-2 are ‖Δv_{1:k}‖, rows T-1.. ‖v_{1:k}‖;
    # one product with the (2, 2T-1) reducer gives numerator and denominator of Eq. 5.
    stacked = np.empty((*velocities.shape[:-3], 2 * steps - 1, *velocities.shape[-2:]))
    np.subtract(
        velocities[..., 1:, :, :], velocities[..., :-1, :, :], out=stacked[..., : steps - 1, :, :]
    )
    stacked[..., steps - 1 :, :, :] = velocities
    sums = reducer @ _prefix_norms(stacked)
    return sums[..., 0, :] / (sums[..., 1, :] + eps)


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
        raise ValueError("the profile's relative growth overflowed; check the velocity scale")
    cdf = np.zeros((*running.shape[:-1], running.shape[-1] + 1))
    np.divide(running, total, out=cdf[..., 1:], where=total > 0.0)
    return cdf


def _boundary_1d(profile: np.ndarray, eps: float) -> tuple[int, float, np.ndarray]:
    """:func:`boundary` for one profile in plain floats: the same IEEE operations in the
    same order as the vectorised path (hence bit-identical results), without its ~20 NumPy
    calls on 16 numbers."""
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
        raise ValueError("the profile's relative growth overflowed; check the velocity scale")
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
    horizon = profile.shape[-1]
    cdf = cumulative_evidence(positive_growth(relative_growth(profile, eps)))
    has_evidence = cdf[..., -1] > 0.0
    first = np.argmax(cdf >= 0.5, axis=-1)
    f_k = np.take_along_axis(cdf, first[..., None], axis=-1)[..., 0]
    f_prev = np.take_along_axis(cdf, np.maximum(first - 1, 0)[..., None], axis=-1)[..., 0]
    k_hat = np.full(first.shape, float(horizon))
    np.divide(0.5 - f_prev, f_k - f_prev, out=k_hat, where=has_evidence)
    k_hat = np.where(has_evidence, np.where(f_k == 0.5, first + 1.0, first + k_hat), k_hat)
    return np.floor(k_hat + 0.5).astype(np.int64), k_hat, cdf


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


# --- Motion (Eqs. 11-13) ------------------------------------------------------------------


def axis_angle_to_quaternion(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3) to unit quaternions (..., 4) as (w, x, y, z).

    ``(cos(θ/2), sin(θ/2)·r/θ)``; at θ = 0 the vector r is 0, so any finite scale gives the
    identity.
    """
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.sqrt(np.einsum("...i,...i->...", rotvec, rotvec))
    half = 0.5 * angle
    quats = np.empty((*rotvec.shape[:-1], 4))
    np.cos(half, out=quats[..., 0])
    np.multiply(rotvec, (np.sin(half) / np.maximum(angle, 1e-300))[..., None], out=quats[..., 1:])
    return quats


def quaternion_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` (apply q, then p) of (..., 4) quaternions."""
    return (
        quaternion_left_matrix(np.asarray(p, dtype=np.float64))
        @ np.asarray(q, dtype=np.float64)[..., None]
    )[..., 0]


def quaternion_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, π] of (..., 4) quaternions: ``2·atan2(‖v‖, |w|)``."""
    vector = q[..., 1:]
    return 2.0 * np.arctan2(np.sqrt(np.einsum("...i,...i->...", vector, vector)), np.abs(q[..., 0]))


# p ⊗ q = L(p) q with L(p) linear in p: L(p) = Σ_i p_i · _LEFT[i] (4 x 4 each).
_LEFT = np.array(
    [
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
        [[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 0, -1], [0, 0, 1, 0]],
        [[0, 0, -1, 0], [0, 0, 0, 1], [1, 0, 0, 0], [0, -1, 0, 0]],
        [[0, 0, 0, -1], [0, 0, -1, 0], [0, 1, 0, 0], [1, 0, 0, 0]],
    ],
    dtype=np.float64,
).reshape(4, 16)


def quaternion_left_matrix(q: np.ndarray) -> np.ndarray:
    """The 4 x 4 left-multiplication matrices L(q) of quaternions (..., 4): (..., 4, 4)."""
    return (q @ _LEFT).reshape(*q.shape[:-1], 4, 4)


def _rotation_matrices(rotvec: np.ndarray) -> np.ndarray:
    """L(q) of the quaternions of axis-angle vectors (..., H, 3): (..., H, 4, 4)."""
    return quaternion_left_matrix(axis_angle_to_quaternion(rotvec))


def compose_left_matrices(left: np.ndarray) -> np.ndarray:
    """``L_H ⋯ L_1`` of (..., H, 4, 4) by pairwise products (log2 H batched matmuls)."""
    count = left.shape[-3]
    padded = 1 << (count - 1).bit_length()
    if padded != count:  # identities on the left (later) change nothing
        eye = np.broadcast_to(np.eye(4), (*left.shape[:-3], padded - count, 4, 4))
        left = np.concatenate([left, eye], axis=-3)
    while left.shape[-3] > 1:
        left = left[..., 1::2, :, :] @ left[..., 0::2, :, :]
    return left[..., 0, :, :]


@lru_cache(maxsize=256)
def _index(indices: tuple[int, ...]) -> slice | list[int]:
    first = indices[0]
    consecutive = indices == tuple(range(first, first + len(indices)))
    return slice(first, first + len(indices)) if consecutive else list(indices)


def _dims(actions: np.ndarray, indices: tuple[int, ...]) -> np.ndarray:
    """``actions[..., indices]``: a view for consecutive indices, else a C-order copy.

    Fancy indexing returns a strided array whose layout depends on the leading axes, and
    reductions round differently on different layouts; a view or a contiguous copy makes
    one trace give bit for bit what it gives inside a batch."""
    index = _index(indices)
    if type(index) is slice:
        return actions[..., index]
    return np.ascontiguousarray(actions[..., index])


def _translation_norm(translation: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", translation, translation))


def chunk_motion(actions: np.ndarray, layout: Any) -> np.ndarray | float:
    """Eq. 11's M(A): net translation plus net rotation angle of a chunk of delta actions.

    ``M = ‖Σ_k a_k[trans]‖ + angle(R(a_H[rot]) ⋯ R(a_1[rot]))``; the gripper never counts.
    ``actions`` (..., H, D); ``layout`` an :class:`~geoaac_gym.types.ActionLayout`.

    >>> from geoaac_gym.types import ActionLayout
    >>> a = np.zeros((2, 7)); a[:, 0] = [3.0, 1.0]; a[:, 1] = [0.0, 3.0]   # net (4, 3, 0)
    >>> a[:, 5] = [0.5, 0.25]                                               # about z: 0.75 rad
    >>> float(chunk_motion(a, ActionLayout(rotation=(3, 4, 5))))
    5.75
    """
    actions = np.asarray(actions, dtype=np.float64)
    motion = 0.0
    if layout.translation:
        motion = _translation_norm(_dims(actions, layout.translation).sum(axis=-2))
    if layout.rotation:
        composed = compose_left_matrices(_rotation_matrices(_dims(actions, layout.rotation)))
        motion = motion + quaternion_angle(composed[..., :, 0])  # L(q) e_0 = q
    if not layout.translation and not layout.rotation:
        motion = np.zeros(actions.shape[:-2])
    return float(motion) if motion.ndim == 0 else motion


def prefix_motion(actions: np.ndarray, layout: Any, toggle_weight: float = 0.2) -> np.ndarray:
    """MS's movement of every prefix (``docs/method.md``, MS step 4): (..., H), entry k-1 for prefix k.

    ``m_k = ‖Σ_{i≤k} a_i[trans]‖ + angle(R(a_k) ⋯ R(a_1)) + toggle_weight · (number of
    gripper toggles, binarised at 0, within a_1..a_k)``.

    >>> from geoaac_gym.types import ActionLayout
    >>> a = np.array([[1.0, 0, 0, 1], [1.0, 0, 0, -1], [0.0, 0, 0, 1]])
    >>> prefix_motion(a, ActionLayout(gripper=3))     # 1, 2 + 0.2, 2 + 0.4
    array([1. , 2.2, 2.4])
    """
    actions = np.asarray(actions, dtype=np.float64)
    motion = np.zeros(actions.shape[:-1])
    if layout.translation:
        motion = motion + _translation_norm(np.cumsum(_dims(actions, layout.translation), axis=-2))
    if layout.rotation:
        left = _rotation_matrices(_dims(actions, layout.rotation))
        running = np.empty(left.shape[:-2] + (4,))  # quaternion of each prefix product
        product = left[..., 0, :, :]
        running[..., 0, :] = product[..., :, 0]
        for k in range(1, left.shape[-3]):
            product = left[..., k, :, :] @ product
            running[..., k, :] = product[..., :, 0]
        motion = motion + quaternion_angle(running)
    if layout.gripper is not None and toggle_weight:
        closed = actions[..., layout.gripper] > 0
        toggles = np.cumsum(closed[..., 1:] != closed[..., :-1], axis=-1)
        motion[..., 1:] += toggle_weight * toggles
    return motion


def motion_level(motion: Any, alpha: float) -> Any:
    """Eq. 12: ``q = min(M / α, 1)``."""
    if not alpha > 0:
        raise ValueError(f"alpha must be > 0, got {alpha!r}")
    if isinstance(motion, float):
        return min(motion / alpha, 1.0)
    return np.minimum(np.asarray(motion, dtype=np.float64) / alpha, 1.0)


def motion_lower_bound(motion: Any, horizon: int, k_min: int, alpha: float) -> Any:
    """Eq. 13: ``k_motion = ⌊k_min + (1 - q)(H - k_min) + ½⌋`` with q from Eq. 12.

    ``k_min`` is clamped to [1, H] first, so the bound is always a valid horizon.
    A float ``motion`` gives an int; an array gives an int array (same arithmetic).

    >>> motion_lower_bound(0.0, 16, 4, 3.0), motion_lower_bound(1.5, 16, 4, 3.0)
    (16, 10)
    """
    return level_lower_bound(motion_level(motion, alpha), horizon, k_min)


def level_lower_bound(q: Any, horizon: int, k_min: int) -> Any:
    """Eq. 13 from the motion level q of Eq. 12 (for callers that keep q too)."""
    k_min = min(max(int(k_min), 1), horizon)
    if isinstance(q, float):
        return math.floor(k_min + (1.0 - q) * (horizon - k_min) + 0.5)
    bound = np.floor(k_min + (1.0 - q) * (horizon - k_min) + 0.5).astype(np.int64)
    return int(bound) if bound.ndim == 0 else bound
