"""GeoAAC's equations as small pure functions (paper Sec. III-B/C, Eqs. 2-13).

Every choice the paper leaves open is fixed as in ``shared/specs/geoaac.md``. Each function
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

from functools import lru_cache
from typing import Any

import numpy as np

__all__ = [
    "EPS",
    "axis_angle_to_quaternion",
    "boundary",
    "chunk_motion",
    "cumulative_evidence",
    "default_flow_times",
    "k50_boundary",
    "local_variation",
    "motion_level",
    "motion_lower_bound",
    "positive_growth",
    "prefix_geometry",
    "prefix_motion",
    "prefix_velocity_norms",
    "quaternion_angle",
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
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ValueError(f"steps (T) must be an integer >= 1, got {steps!r}")
    return _temporal_weights(int(steps))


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


def local_variation(velocities: np.ndarray, times: Any = None, eps: float = EPS) -> np.ndarray:
    """Eq. 2: ``b_k^(t) = ‖(v^(t+1)_{1:k} - v^(t)_{1:k}) / (|Δτ_t| + ε)‖_F``.

    Returns (..., T-1, H): transition t on axis -2, prefix length k = 1..H on axis -1.

    >>> v = np.zeros((2, 2, 1)); v[1] = [[3.0], [4.0]]
    >>> local_variation(v, times=[0.0, 1.0], eps=0.0)   # prefixes: |3|, ‖(3, 4)‖
    array([[3., 5.]])
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    dtau = _abs_time_steps(times, velocities)
    diff = (velocities[..., 1:, :, :] - velocities[..., :-1, :, :]) / (dtau + eps)[..., None, None]
    return np.sqrt(np.cumsum(np.einsum("...hd,...hd->...h", diff, diff), axis=-1))


def prefix_velocity_norms(velocities: np.ndarray) -> np.ndarray:
    """``‖v^(t)_{1:k}‖_F`` for every step t and prefix k: (..., T, H)."""
    velocities = np.asarray(velocities, dtype=np.float64)
    return np.sqrt(np.cumsum(np.einsum("...hd,...hd->...h", velocities, velocities), axis=-1))


def prefix_geometry(
    velocities: np.ndarray,
    times: Any = None,
    weights: np.ndarray | None = None,
    eps: float = EPS,
) -> np.ndarray:
    """Eq. 3 (``weights=None``) or Eq. 5 (``weights=temporal_weights(T)``): the profile (..., H).

    ``U_k = T · Σ_t w_t b_k^(t) / (Σ_{t=0}^{T-1} ‖v^(t)_{1:k}‖ + ε)``. With T = 1 there is no
    transition and the profile is all zeros (no geometry).

    >>> v = np.zeros((2, 1, 1)); v[1] = 1.0      # T=2, dτ=1/2: b = 2, Σ‖v‖ = 1
    >>> prefix_geometry(v, eps=0.0)              # 2 · 2 / 1
    array([4.])
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.ndim < 3:
        raise ValueError(f"velocities must have shape (..., T, H, D), got {velocities.shape}")
    steps = velocities.shape[-3]
    variation = local_variation(velocities, times, eps)  # (..., T-1, H)
    if weights is None:
        numerator = variation.sum(axis=-2)
    else:
        weights = np.asarray(weights, dtype=np.float64)
        if weights.shape != (steps - 1,):
            raise ValueError(
                f"weights must have shape (T-1,) = ({steps - 1},), got {weights.shape}"
            )
        numerator = np.einsum("t,...th->...h", weights, variation)
    return steps * numerator / (prefix_velocity_norms(velocities).sum(axis=-2) + eps)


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
    evidence = np.asarray(evidence, dtype=np.float64)
    running = np.cumsum(evidence, axis=-1)
    total = running[..., -1:] if running.shape[-1] else np.zeros((*running.shape[:-1], 1))
    if not np.isfinite(total).all():
        raise ValueError("the profile's relative growth overflowed; check the velocity scale")
    with np.errstate(invalid="ignore", divide="ignore"):
        fraction = np.where(total > 0, running / np.where(total > 0, total, 1.0), 0.0)
    return np.concatenate([np.zeros((*fraction.shape[:-1], 1)), fraction], axis=-1)


def boundary(profile: np.ndarray, eps: float = EPS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eqs. 7-10 with every intermediate: ``(k50, k_hat, F)``, shapes (...), (...), (..., H).

    No positive growth (or H = 1): ``k50 = k_hat = H``. Otherwise the first k with
    ``F_k >= 0.5``; ``k_hat = k`` if ``F_k = 0.5`` exactly, else the linear interpolation
    ``(k-1) + (0.5 - F_{k-1}) / (F_k - F_{k-1})`` (Eq. 10); ``k50 = ⌊k_hat + ½⌋``.
    """
    profile = np.asarray(profile, dtype=np.float64)
    horizon = profile.shape[-1]
    cdf = cumulative_evidence(positive_growth(relative_growth(profile, eps)))
    has_evidence = cdf[..., -1] > 0
    first = np.argmax(cdf >= 0.5, axis=-1)  # 0-based index of the first k with F_k >= 0.5
    f_k = np.take_along_axis(cdf, first[..., None], axis=-1)[..., 0]
    f_prev = np.take_along_axis(cdf, np.maximum(first - 1, 0)[..., None], axis=-1)[..., 0]
    k = first + 1.0
    with np.errstate(invalid="ignore", divide="ignore"):
        interpolated = (k - 1.0) + (0.5 - f_prev) / (f_k - f_prev)
    k_hat = np.where(has_evidence, np.where(f_k == 0.5, k, interpolated), float(horizon))
    k50 = np.floor(k_hat + 0.5).astype(np.int64)
    return k50, k_hat, cdf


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
    """Axis-angle vectors (..., 3) to unit quaternions (..., 4) as (w, x, y, z)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    angle = np.sqrt(np.einsum("...i,...i->...", rotvec, rotvec))
    # sin(θ/2)/θ = ½·sinc(θ/2π) is smooth at θ = 0, where the quaternion is the identity.
    scale = 0.5 * np.sinc(angle / (2.0 * np.pi))
    return np.concatenate([np.cos(angle / 2.0)[..., None], rotvec * scale[..., None]], axis=-1)


def quaternion_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` (apply q, then p) of (..., 4) quaternions."""
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - np.einsum("...i,...i->...", pv, qv)[..., None]
    v = pw * qv + qw * pv + np.cross(pv, qv)
    return np.concatenate([w, v], axis=-1)


def quaternion_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, π] of (..., 4) quaternions: ``2·atan2(‖v‖, |w|)``."""
    return 2.0 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0]))


def _compose_all(quats: np.ndarray) -> np.ndarray:
    """``q_H ⊗ ⋯ ⊗ q_1`` for (..., H, 4), by pairwise reduction (log2 H vectorised products)."""
    while quats.shape[-2] > 1:
        odd = quats.shape[-2] % 2
        paired = quaternion_multiply(
            quats[..., 1::2, :], quats[..., 0 : quats.shape[-2] - odd : 2, :]
        )
        quats = np.concatenate([paired, quats[..., -1:, :]], axis=-2) if odd else paired
    return quats[..., 0, :]


def _dims(actions: np.ndarray, indices: tuple[int, ...]) -> np.ndarray:
    """``actions[..., indices]`` in C order. Fancy indexing returns a strided array whose
    layout depends on the leading axes, and einsum/sum round differently on different
    layouts: a contiguous copy makes one trace give bit for bit what it gives in a batch."""
    return np.ascontiguousarray(actions[..., list(indices)])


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
    motion = np.zeros(actions.shape[:-2])
    if layout.translation:
        net = _dims(actions, layout.translation).sum(axis=-2)
        motion = motion + np.sqrt(np.einsum("...i,...i->...", net, net))
    if layout.rotation:
        quats = axis_angle_to_quaternion(_dims(actions, layout.rotation))
        motion = motion + quaternion_angle(_compose_all(quats))
    return float(motion) if motion.ndim == 0 else motion


def prefix_motion(actions: np.ndarray, layout: Any, toggle_weight: float = 0.2) -> np.ndarray:
    """MS's movement of every prefix (baselines.md step 5): (..., H), entry k-1 for prefix k.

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
        net = np.cumsum(_dims(actions, layout.translation), axis=-2)
        motion = motion + np.sqrt(np.einsum("...i,...i->...", net, net))
    if layout.rotation:
        quats = axis_angle_to_quaternion(_dims(actions, layout.rotation))
        running = np.empty_like(quats)
        running[..., 0, :] = quats[..., 0, :]
        for k in range(1, quats.shape[-2]):
            running[..., k, :] = quaternion_multiply(quats[..., k, :], running[..., k - 1, :])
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
    return np.minimum(np.asarray(motion, dtype=np.float64) / alpha, 1.0)


def motion_lower_bound(motion: Any, horizon: int, k_min: int, alpha: float) -> Any:
    """Eq. 13: ``k_motion = ⌊k_min + (1 - q)(H - k_min) + ½⌋`` with q from Eq. 12.

    ``k_min`` is clamped to [1, H] first, so the bound is always a valid horizon.

    >>> motion_lower_bound(0.0, 16, 4, 3.0), motion_lower_bound(1.5, 16, 4, 3.0)
    (16, 10)
    """
    k_min = min(max(int(k_min), 1), horizon)
    q = motion_level(motion, alpha)
    bound = np.floor(k_min + (1.0 - q) * (horizon - k_min) + 0.5).astype(np.int64)
    return int(bound) if bound.ndim == 0 else bound
