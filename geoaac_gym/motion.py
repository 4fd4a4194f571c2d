"""GeoAAC's motion terms as small pure functions (paper Sec. III-C, Eqs. 11-13), and the
quaternion helpers they use; MS's prefix movement (``docs/method.md``) beside them.

``actions`` are (..., H, D) delta actions; a ``layout`` is an
:class:`~geoaac_gym.types.ActionLayout` (which dims translate, which rotate, the gripper).
Each function takes one chunk or a batch: leading axes are carried through.

One chunk gives bit for bit what it gives inside a batch, and the motions are exact at any
magnitude. These functions are importable from :mod:`geoaac_gym.geometry` too.

>>> from geoaac_gym.types import ActionLayout
>>> motion_lower_bound(chunk_motion(np.zeros((16, 7)), ActionLayout()), 16, 4, 3.0)
16
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

from geoaac_gym.types import ActionLayout

__all__ = [
    "axis_angle_to_quaternion",
    "chunk_motion",
    "compose_left_matrices",
    "level_lower_bound",
    "motion_level",
    "motion_lower_bound",
    "prefix_motion",
    "quaternion_angle",
    "quaternion_left_matrix",
    "quaternion_multiply",
]

# --- Motion (Eqs. 11-13) ------------------------------------------------------------------


def _squared_norms(x: np.ndarray) -> np.ndarray:
    """``Σ_i x_i²`` over the last axis: np.einsum's fixed order for a last axis of unit
    stride (every caller passes one), so a vector alone and in a batch sum alike."""
    return np.einsum("...i,...i->...", x, x)


def _norms(x: np.ndarray, safe: bool = False) -> np.ndarray:
    """``‖x‖`` over the last axis. ``safe``: every vector scaled by a power of two first
    (exact), so that no square overflows or underflows: the bits of the plain route where
    that one is exact, the right norm where it is not (the rare slow path)."""
    if not safe:
        return np.sqrt(_squared_norms(x))
    largest = np.max(np.abs(x), axis=-1, keepdims=True)
    exponent = np.where(np.isfinite(largest), np.frexp(largest)[1], 0)
    return np.ldexp(np.sqrt(_squared_norms(np.ldexp(x, -exponent))), exponent[..., 0])


def _quaternions(rotvec: np.ndarray, safe: bool = False) -> np.ndarray:
    angle = _norms(rotvec, safe)
    half = 0.5 * angle
    quats = np.empty((*rotvec.shape[:-1], 4))
    np.cos(half, out=quats[..., 0])
    np.multiply(rotvec, (np.sin(half) / np.maximum(angle, 1e-300))[..., None], out=quats[..., 1:])
    return quats


def axis_angle_to_quaternion(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle vectors (..., 3) to unit quaternions (..., 4) as (w, x, y, z).

    ``(cos(θ/2), sin(θ/2)·r/θ)``; at θ = 0 the vector r is 0, so any finite scale gives the
    identity. θ is exact for any finite r (its square is never left to overflow).
    """
    rotvec = np.asarray(rotvec, dtype=np.float64)
    quats = _quaternions(rotvec)
    if not np.isfinite(quats).all():  # θ² overflowed: the rare slow path
        quats = _quaternions(rotvec, safe=True)
    return quats


def quaternion_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` (apply q, then p) of (..., 4) quaternions."""
    return (
        quaternion_left_matrix(np.asarray(p, dtype=np.float64))
        @ np.asarray(q, dtype=np.float64)[..., None]
    )[..., 0]


def _angle(q: np.ndarray, safe: bool = False) -> np.ndarray:
    return 2.0 * np.arctan2(_norms(q[..., 1:], safe), np.abs(q[..., 0]))


def quaternion_angle(q: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, π] of (..., 4) quaternions: ``2·atan2(‖v‖, |w|)``."""
    return _angle(np.asarray(q, dtype=np.float64))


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


def compose_left_matrices(left: np.ndarray) -> np.ndarray:
    """``L_H ⋯ L_1`` of (..., H, 4, 4) by pairwise products (log2 H batched matmuls).

    One 4 x 4 product per matrix pair, the same call for a chunk alone and in a batch."""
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


#: A motion outside this range may have lost digits to an overflowing or underflowing
#: square (or be infinite): it is recomputed with every norm scaled first (exact).
_MOTION_LOW, _MOTION_HIGH = 2.0**-300, 2.0**300


def _motion_in_range(motion: np.ndarray) -> bool:
    if motion.ndim == 0:
        return _MOTION_LOW <= float(motion) <= _MOTION_HIGH
    return motion.size == 0 or (motion.min() >= _MOTION_LOW and motion.max() <= _MOTION_HIGH)


def _net(deltas: np.ndarray) -> np.ndarray:
    """``Σ_k deltas[..., k, :]`` over the H axis of (..., H, n), in the same order alone and
    in a batch: for n >= 2 one k at a time (a cumsum's last row), n = 1 pairwise."""
    if deltas.shape[-1] == 1:
        return deltas.sum(axis=-2)
    return np.cumsum(deltas, axis=-2)[..., -1, :]


def _chunk_motion(actions: np.ndarray, layout: ActionLayout, safe: bool) -> np.ndarray:
    motion: Any = 0.0
    if layout.translation:
        motion = _norms(_net(_dims(actions, layout.translation)), safe)
    if layout.rotation:
        left = quaternion_left_matrix(_quaternions(_dims(actions, layout.rotation), safe))
        composed = compose_left_matrices(left)
        motion = motion + _angle(composed[..., :, 0], safe)  # L(q) e_0 = q
    return motion


def chunk_motion(actions: np.ndarray, layout: ActionLayout) -> np.ndarray | float:
    """Eq. 11's M(A): net translation plus net rotation angle of a chunk of delta actions.

    ``M = ‖Σ_k a_k[trans]‖ + angle(R(a_H[rot]) ⋯ R(a_1[rot]))`` of ``actions`` (..., H, D);
    the gripper never counts. M is in the actions' own units (Eq. 12 compares it with α).

    >>> a = np.zeros((2, 7)); a[:, 0] = [3.0, 1.0]; a[:, 1] = [0.0, 3.0]   # net (4, 3, 0)
    >>> a[:, 5] = [0.5, 0.25]                                               # about z: 0.75 rad
    >>> float(chunk_motion(a, ActionLayout(rotation=(3, 4, 5))))
    5.75
    """
    actions = np.asarray(actions, dtype=np.float64)
    if not layout.translation and not layout.rotation:
        motion = np.zeros(actions.shape[:-2])
        return float(motion) if motion.ndim == 0 else motion
    motion = _chunk_motion(actions, layout, safe=False)
    if not _motion_in_range(motion):
        motion = _chunk_motion(actions, layout, safe=True)  # rare: the same bits elsewhere
        if np.isnan(motion).any():
            raise ValueError("the chunk's motion is not a number (rotation deltas beyond ~1e308?)")
    return float(motion) if motion.ndim == 0 else motion


def _prefix_motion(actions: np.ndarray, layout: ActionLayout, safe: bool) -> np.ndarray:
    motion = np.zeros(actions.shape[:-1])
    if layout.translation:
        motion = motion + _norms(np.cumsum(_dims(actions, layout.translation), axis=-2), safe)
    if layout.rotation:
        left = quaternion_left_matrix(_quaternions(_dims(actions, layout.rotation), safe))
        running = np.empty(left.shape[:-2] + (4,))  # quaternion of each prefix product
        product = left[..., 0, :, :]
        running[..., 0, :] = product[..., :, 0]
        for k in range(1, left.shape[-3]):
            product = left[..., k, :, :] @ product
            running[..., k, :] = product[..., :, 0]
        motion = motion + _angle(running, safe)
    return motion


def prefix_motion(
    actions: np.ndarray, layout: ActionLayout, toggle_weight: float = 0.2
) -> np.ndarray:
    """MS's movement of every prefix (``docs/method.md``, MS step 4): (..., H), entry k-1 for prefix k.

    ``m_k = ‖Σ_{i≤k} a_i[trans]‖ + angle(R(a_k) ⋯ R(a_1)) + toggle_weight · 1[the gripper,
    binarised at 0, toggles at least once within a_1..a_k]``: two toggles add
    ``toggle_weight`` once. In action units, like :func:`chunk_motion`.

    >>> a = np.array([[1.0, 0, 0, 1], [1.0, 0, 0, -1], [0.0, 0, 0, 1]])
    >>> prefix_motion(a, ActionLayout(gripper=3))     # 1, 2 + 0.2, 2 + 0.2 (toggled: once)
    array([1. , 2.2, 2.2])
    """
    actions = np.asarray(actions, dtype=np.float64)
    motion = _prefix_motion(actions, layout, safe=False)
    if (layout.translation or layout.rotation) and not _motion_in_range(motion):
        motion = _prefix_motion(actions, layout, safe=True)  # rare: the same bits elsewhere
        if np.isnan(motion).any():
            raise ValueError(
                "the chunk's movement is not a number (rotation deltas beyond ~1e308?)"
            )
    if layout.gripper is not None and toggle_weight:
        closed = actions[..., layout.gripper] > 0
        toggled = np.logical_or.accumulate(closed[..., 1:] != closed[..., :-1], axis=-1)
        motion[..., 1:] += toggle_weight * toggled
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
