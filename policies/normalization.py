"""Put a prediction recorded in a policy's normalised action space into env units.

:func:`unnormalize` applies an affine map ``a ↦ scale⊙a + offset`` to a prediction (points
get all of it, velocities only the scale); :func:`normalization_affine` gives ``scale`` and
``offset`` for each of LeRobot's normalisation modes from a feature's statistics.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from geoaac_gym.policies.euler_trace import float64_copy, shape_text
from geoaac_gym.types import ChunkBatch, ChunkPrediction

__all__ = ["NORMALIZATION_MODES", "normalization_affine", "unnormalize"]


#: LeRobot's ``NormalizationMode`` names :func:`normalization_affine` maps, with the
#: statistics each reads (``IDENTITY`` reads none).
NORMALIZATION_MODES = {
    "IDENTITY": (),
    "MEAN_STD": ("mean", "std"),
    "MIN_MAX": ("min", "max"),
    "QUANTILES": ("q01", "q99"),
    "QUANTILE10": ("q10", "q90"),
}


def normalization_affine(
    mode: Any, stats: Mapping[str, Any] | None = None, *, eps: float = 1e-8
) -> tuple[np.ndarray, np.ndarray]:
    """``(scale, offset)`` of LeRobot's un-normalisation ``a_env = scale ⊙ a + offset``.

    ``mode`` is a LeRobot ``NormalizationMode`` (or its name), ``stats`` the feature's
    statistics (``{"mean": ..., "std": ...}`` etc., arrays or tensors). The maps are those of
    ``UnnormalizerProcessorStep`` in LeRobot 0.6.1, with its guard for a zero range
    (replaced by ``eps``): MEAN_STD ``std``, ``mean``; MIN_MAX (from [−1, 1])
    ``(max − min)/2``, ``min + (max − min)/2``; QUANTILES the same with ``q01``/``q99``,
    QUANTILE10 with ``q10``/``q90``; IDENTITY ``1``, ``0``. Pass the result to
    :func:`unnormalize`.

    >>> scale, offset = normalization_affine("QUANTILES", {"q01": [-1.0, 0.0], "q99": [3.0, 0.0]})
    >>> scale.tolist(), offset.tolist()
    ([2.0, 5e-09], [1.0, 5e-09])
    """
    name = getattr(mode, "value", mode)
    if name not in NORMALIZATION_MODES:
        raise ValueError(
            f"mode must be one of LeRobot's normalisation modes {list(NORMALIZATION_MODES)}, "
            f"got {mode!r}"
        )
    keys = NORMALIZATION_MODES[name]
    if not keys:
        return np.ones(()), np.zeros(())
    stats = stats or {}
    missing = [k for k in keys if k not in stats]
    if missing:
        raise ValueError(
            f"{name} un-normalisation needs the statistics {', '.join(keys)}; stats has "
            f"{sorted(stats)} (missing {', '.join(missing)})"
        )
    low, high = (float64_copy(stats[k], f"stats[{k!r}]") for k in keys)
    if name == "MEAN_STD":
        return high, low  # x * std + mean
    span = high - low
    span = np.where(span == 0, eps, span)  # LeRobot's guard for a zero range
    return span / 2, low + span / 2  # (x + 1) / 2 * span + low


def unnormalize(
    pred: ChunkPrediction | ChunkBatch, scale: Any, offset: Any = 0.0
) -> ChunkPrediction | ChunkBatch:
    """Map a prediction from a policy's normalised action space to env units, ``a ↦ scale⊙a + offset``.

    ``actions``, ``noise`` and ``samples`` are points and get the full affine map;
    ``velocities`` are tangents (``dx/dτ``) and only get ``scale``; times and attention are
    unchanged. The map commutes with the Euler sampler, so :func:`reintegrate` still
    reproduces ``actions``. For LeRobot's MEAN_STD normaliser ``scale = std``,
    ``offset = mean``; for MIN_MAX (to [-1, 1]) ``scale = (max − min)/2``,
    ``offset = (max + min)/2``; :func:`normalization_affine` gives them for every LeRobot
    mode.

    GeoAAC's profile is invariant to a *global* scale only: a per-dim ``scale`` changes the
    geometry, so say which space the velocities are in.

    >>> import numpy as np
    >>> from geoaac_gym.policies.euler_trace import trace_euler
    >>> pred = trace_euler(lambda x, tau: np.ones_like(x), np.zeros((2, 2)), steps=2)
    >>> env = unnormalize(pred, scale=[2.0, 10.0], offset=[0.0, 1.0])
    >>> env.actions[0].tolist(), env.velocities[0, 0].tolist()
    ([2.0, 11.0], [2.0, 10.0])
    """
    if not isinstance(pred, ChunkPrediction | ChunkBatch):
        raise ValueError(
            f"pred must be a ChunkPrediction or a ChunkBatch, got {type(pred).__name__}"
        )
    dim = pred.actions.shape[-1]
    scale, offset = float64_copy(scale, "scale"), float64_copy(offset, "offset")
    for name, value in (("scale", scale), ("offset", offset)):
        if value.shape not in ((), (dim,)) or not np.isfinite(value).all():
            raise ValueError(
                f"{name} must be a finite scalar or have shape ({dim},) (D={dim}), "
                f"got shape {shape_text(value.shape)}"
            )
    fields = {
        "actions": pred.actions * scale + offset,
        "velocities": None if pred.velocities is None else pred.velocities * scale,
        "times": pred.times,
        "samples": None if pred.samples is None else pred.samples * scale + offset,
        "attention": pred.attention,
        "noise": None if pred.noise is None else pred.noise * scale + offset,
    }
    return type(pred)(**fields)
