"""Real-time chunking's guidance, as pure functions (Black, Galliker and Levine 2025,
"Real-Time Execution of Action Chunking Flow Policies", Sec. 4 and Algorithm 1).

Under an inference delay of d control steps the next chunk is generated while the previous
one runs its first d (*committed*) actions. RTC generates the new chunk by inpainting: at
every denoising step the velocity is corrected so that the one-step estimate of the final
chunk moves towards the previous chunk's tail,

    Â¹ = A^τ + (1 − τ)·v(A^τ, τ)                       (the chunk the flow would end at)
    v_guided = v + min(β, (1 − τ)/τ · 1/r_τ²) · (Y − Â¹)ᵀ diag(W) ∂Â¹/∂A^τ,
    r_τ² = (1 − τ)² / (τ² + (1 − τ)²),

with flow time τ from 0 (noise) to 1 (data), Y the previous chunk's tail (zero-padded to H
rows), W the soft mask of :func:`prefix_weights` and β the clipped guidance weight
(:func:`guidance_weight`). The vector–Jacobian product is the policy's (it needs autograd);
what is here is the scalar and the mask, shared by every sampler.

>>> prefix_weights(committed=2, overlap=6, horizon=8).round(3).tolist()
[1.0, 1.0, 0.571, 0.287, 0.114, 0.026, 0.0, 0.0]
>>> guidance_weight(0.0, max_weight=5.0), round(guidance_weight(0.5, max_weight=5.0), 3)
(5.0, 2.0)
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from geoaac_gym.utils.validation import check_choice, check_int, check_number

__all__ = ["RTC_JACOBIANS", "RTC_SCHEDULES", "RTCOptions", "guidance_weight", "prefix_weights"]

#: How the mask decays over the overlap after the committed actions.
RTC_SCHEDULES = ("exp", "linear", "ones", "zeros")
#: How the correction's Jacobian ∂Â¹/∂A^τ is taken (see :class:`RTCOptions`).
RTC_JACOBIANS = ("network", "identity")


@dataclasses.dataclass(frozen=True)
class RTCOptions:
    """The options of guided generation, with the paper's defaults.

    Attributes:
        max_guidance_weight: β, the clip of the guidance weight (the paper uses 5; 0 turns
            guidance off: the sampler's plain velocity, bit for bit).
        schedule: the soft mask over the overlap after the committed actions: ``"exp"``
            (the paper's exponential decay), ``"linear"``, ``"ones"`` (the whole overlap
            weighs 1) or ``"zeros"`` (only the committed actions: hard inpainting).
        jacobian: ``"network"`` (the paper's: the vector–Jacobian product through the
            velocity network, one backward pass per step) or ``"identity"`` (∂Â¹/∂A^τ taken
            as the identity: the correction is the weighted error W ⊙ (Y − Â¹), as LeRobot's
            ``RTCProcessor`` computes it).
    """

    max_guidance_weight: float = 5.0
    schedule: str = "exp"
    jacobian: str = "network"

    def __post_init__(self) -> None:
        check_number(self.max_guidance_weight, "max_guidance_weight", low=0.0)
        check_choice(self.schedule, "schedule", RTC_SCHEDULES)
        check_choice(self.jacobian, "jacobian", RTC_JACOBIANS)


def prefix_weights(committed: int, overlap: int, horizon: int, schedule: str = "exp") -> np.ndarray:
    """The soft mask W (horizon,) over the new chunk's indices.

    1 on the ``committed`` actions (indices < d), decaying over the rest of the ``overlap``
    (the previous chunk's tail length L: indices d … L−1), 0 after it. With
    c_i = (L − i)/(L − d + 1) the ``"exp"`` schedule is c_i·(e^{c_i} − 1)/(e − 1) (the
    paper's), ``"linear"`` is c_i.
    """
    check_int(horizon, "horizon", 1)
    check_int(overlap, "overlap", 0)
    check_int(committed, "committed", 0)
    check_choice(schedule, "schedule", RTC_SCHEDULES)
    if overlap > horizon:
        raise ValueError(f"overlap must be <= horizon = {horizon}, got {overlap}")
    if committed > overlap:
        raise ValueError(f"committed must be <= overlap = {overlap}, got {committed}")
    weights = np.zeros(horizon)
    weights[:committed] = 1.0
    if schedule == "ones":
        weights[committed:overlap] = 1.0
    elif schedule in ("exp", "linear") and overlap > committed:
        c = (overlap - np.arange(committed, overlap)) / (overlap - committed + 1)
        weights[committed:overlap] = c if schedule == "linear" else c * np.expm1(c) / (math.e - 1)
    return weights


def guidance_weight(tau: float, max_weight: float) -> float:
    """min(β, (1 − τ)/τ · (τ² + (1 − τ)²)/(1 − τ)²) at flow time ``tau`` in [0, 1)
    (β at τ = 0, where the formula is infinite)."""
    tau = check_number(tau, "tau", low=0.0)
    if tau >= 1.0:
        raise ValueError(f"tau must be in [0, 1), got {tau}")
    if tau == 0.0:
        return float(max_weight)
    inverse_r2 = (tau**2 + (1.0 - tau) ** 2) / (1.0 - tau) ** 2
    return float(min(max_weight, (1.0 - tau) / tau * inverse_r2))
