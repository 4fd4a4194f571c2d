"""Real-time chunking's guidance in the reference flow policy's samplers.

A prediction given an :class:`~geoaac_gym.ActionPrefix` (what the previous chunk still runs)
is guided towards it (:mod:`geoaac_gym.guidance`): :func:`prefix_guide` turns one prefix per
row into a :class:`Guide`, and every Euler step of either sampler
(:mod:`geoaac_gym.policies.flow_sampling`) adds :func:`guided_velocity`'s correction to the
network's velocity. Rows without a prefix get a correction of exactly zero.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from geoaac_gym.guidance import RTCOptions, guidance_weight, prefix_weights
from geoaac_gym.types import ActionPrefix

__all__ = ["Guide", "VelocityFn", "guided_velocity", "prefix_guide"]

#: A sampler's velocity at a state: ``velocity(x) -> (v, attention maps or None)``.
VelocityFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor | None]]


@dataclasses.dataclass(frozen=True)
class Guide:
    """Real-time chunking's guidance for R generations (see :mod:`geoaac_gym.guidance`):
    ``target`` (R, H, D) float64, the previous chunks' tails in normalised units, zero-padded;
    ``weights`` (R, H, 1) float64, the soft masks (zero rows: no guidance for that row);
    ``max_weight``: β; ``network_jacobian``: the vector-Jacobian product through the network
    (else the identity: :class:`~geoaac_gym.guidance.RTCOptions`)."""

    target: torch.Tensor
    weights: torch.Tensor
    max_weight: float
    network_jacobian: bool = True

    def repeat(self, num_samples: int) -> Guide:
        """Each row repeated for ``num_samples`` samples of its observation."""
        return dataclasses.replace(
            self,
            target=self.target.repeat_interleave(num_samples, dim=0),
            weights=self.weights.repeat_interleave(num_samples, dim=0),
        )


def guided_velocity(
    velocity: VelocityFn, x: torch.Tensor, tau: float, guide: Guide
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The guided velocity v + w(τ)·(Y − Â¹)ᵀ diag(W) ∂Â¹/∂x at state ``x`` (R, H, D), flow
    time ``tau``, where Â¹ = x + (1 − τ)·v(x) is the chunk the flow would end at and w(τ) the
    clipped weight of :func:`~geoaac_gym.guidance.guidance_weight`.

    ``velocity(x) -> (v, extra)`` evaluates the network (autograd on); ``extra`` (attention
    maps or None) is passed on, detached. One vector-Jacobian product per call (none with
    ``guide.network_jacobian`` off: the correction is then the weighted error): rows whose
    mask is zero get a correction of exactly zero, so their velocity is the plain one.
    """
    weight = guidance_weight(tau, guide.max_weight)
    if not guide.network_jacobian:
        v, extra = velocity(x)
        return v + weight * ((guide.target - (x + (1.0 - tau) * v)) * guide.weights), extra
    with torch.enable_grad():
        x_in = x.detach().requires_grad_(True)
        v, extra = velocity(x_in)
        estimate = x_in + (1.0 - tau) * v
        error = ((guide.target - estimate) * guide.weights).detach()
        (correction,) = torch.autograd.grad(estimate, x_in, error)
    return v.detach() + weight * correction, None if extra is None else extra.detach()


def prefix_guide(
    prefixes: Any,
    *,
    batch: int,
    horizon: int,
    dim: int,
    mean: np.ndarray,
    std: np.ndarray,
    rtc: RTCOptions,
) -> Guide | None:
    """The :class:`Guide` of ``prefixes`` (one :class:`~geoaac_gym.ActionPrefix` or None per
    row of ``batch``), None if no row has one.

    Args:
        prefixes: what ``predict_batch(prefixes=...)`` got; checked here.
        batch, horizon, dim: B, H and D of the generation.
        mean, std: (D,) the action normalisation the tails are brought into.
        rtc: the guidance options (β, the mask's schedule, the Jacobian).
    """
    if prefixes is None:
        return None
    if isinstance(prefixes, ActionPrefix) or len(prefixes) != batch:
        raise ValueError(
            f"prefixes must be a sequence of {batch} ActionPrefix or None (one per "
            f"observation), got {prefixes!r}"
        )
    if all(p is None for p in prefixes):
        return None
    target = np.zeros((batch, horizon, dim))
    weights = np.zeros((batch, horizon, 1))
    for row, prefix in enumerate(prefixes):
        if prefix is None:
            continue
        if not isinstance(prefix, ActionPrefix):
            raise ValueError(f"prefixes[{row}] must be an ActionPrefix or None, got {prefix!r}")
        length, width = prefix.actions.shape
        if width != dim or length > horizon:
            raise ValueError(
                f"prefixes[{row}] must have at most H = {horizon} actions of D = {dim} "
                f"dims, got shape {prefix.actions.shape}"
            )
        target[row, :length] = (prefix.actions - mean) / std
        weights[row, :, 0] = prefix_weights(prefix.committed, length, horizon, rtc.schedule)
    return Guide(
        torch.from_numpy(target),
        torch.from_numpy(weights),
        rtc.max_guidance_weight,
        rtc.jacobian == "network",
    )
