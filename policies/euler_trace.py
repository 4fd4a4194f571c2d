"""The Euler trace of a flow sampler: record it, step it, re-integrate it.

:func:`trace_euler` integrates a velocity function and records every evaluation;
:func:`euler_steps` gives the signed step sizes that evaluation times imply, and
:func:`reintegrate` is the fidelity check: it re-runs the Euler updates from a prediction's
``noise``, ``velocities`` and ``times`` and must give back its chunk.

Time conventions (``docs/method.md``): ``"gr00t"`` integrates τ from 0 (noise) to 1
(data), ``x ← x + (1/T)·v(x, t/T)``; ``"openpi"`` (alias ``"lerobot"``) from 1 (noise) to 0,
``x ← x + (−1/T)·v(x, 1 − t/T)``. The geometry uses ``|Δτ|`` only, so both give the same
horizon for the same velocities; the sign matters for :func:`reintegrate`.

The array helpers here (:func:`float64_copy`, the shape checks) are shared by the recorders
of :mod:`geoaac_gym.policies.velocity_recorder` and :mod:`geoaac_gym.policies.lerobot_hooks`.
This module never imports torch: a tensor is recognised by its methods.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from geoaac_gym.types import ChunkBatch, ChunkPrediction
from geoaac_gym.utils.validation import check_int

__all__ = [
    "CONVENTIONS",
    "check_chunk_shape",
    "check_velocity",
    "euler_steps",
    "float64_copy",
    "is_tensor",
    "reintegrate",
    "shape_text",
    "trace_euler",
    "trace_prediction",
]

#: Accepted ``convention`` names and the flow time each starts from (the noise end).
CONVENTIONS = {"gr00t": 0.0, "openpi": 1.0, "lerobot": 1.0}


def is_tensor(value: Any) -> bool:
    """A torch tensor, recognised without importing torch."""
    return hasattr(value, "detach") and hasattr(value, "cpu") and hasattr(value, "numpy")


def float64_copy(value: Any, name: str) -> np.ndarray:
    """A float64 NumPy *copy* of an array or tensor (any device, grad, or bfloat16)."""
    if is_tensor(value):
        # .double() first: NumPy has no bfloat16, the usual dtype of VLA action experts.
        value = value.detach().cpu().double().numpy()
    try:
        return np.array(value, dtype=np.float64)  # np.array copies: later in-place edits are safe
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{name} must be a numeric array, got {type(value).__name__}: {exc}"
        ) from exc


def shape_text(shape: tuple[int | str, ...]) -> str:
    """A shape as Python writes a tuple: ``(3,)``, ``(B, H, D)``."""
    return "(" + ", ".join(map(str, shape)) + (",)" if len(shape) == 1 else ")")


def check_velocity(v: np.ndarray, expected: tuple[int, ...], where: str) -> None:
    """A velocity must have the shape of x and be finite; ``where`` names the step or call."""
    if v.shape != expected:
        names = ("B", "H", "D")[-len(expected) :]
        raise ValueError(
            f"velocity_fn returned shape {shape_text(v.shape)} at {where}; expected the shape of x, "
            f"{shape_text(tuple(names))} = {shape_text(expected)}"
        )
    if not np.isfinite(v).all():
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(v))[0])
        raise ValueError(
            f"velocity_fn returned a non-finite velocity at {where}: v[{', '.join(map(str, bad))}]"
            f" = {v[bad]}"
        )


def check_chunk_shape(x: np.ndarray, name: str) -> None:
    if x.ndim not in (2, 3) or 0 in x.shape:
        raise ValueError(
            f"{name} must have shape (H, D) or (B, H, D) with no empty axis, got {shape_text(x.shape)}"
        )


def euler_steps(times: Any) -> np.ndarray:
    """The signed Euler step sizes ``Δτ_t = τ_{t+1} − τ_t`` implied by evaluation times.

    ``times`` is (T,) or (B, T), strictly monotone along the last axis. The last step ends at
    the data end: 1 for ascending times (GR00T), 0 for descending ones (openpi/LeRobot). With
    one evaluation (T = 1) the step goes to the farther end (1 if τ_0 < ½, else 0). Each
    evaluation must lie strictly before the data end, as in an explicit Euler sampler.

    >>> euler_steps([0.0, 0.25, 0.5, 0.75]).tolist()
    [0.25, 0.25, 0.25, 0.25]
    >>> euler_steps([1.0, 0.5]).tolist()
    [-0.5, -0.5]
    >>> euler_steps([0.0, 0.5, 1.0])
    Traceback (most recent call last):
    ...
    ValueError: times must lie strictly before the data end 1.0 (ascending times end at 1, descending at 0), but the last time is 1.0
    """
    times = float64_copy(times, "times")
    if times.ndim not in (1, 2) or times.shape[-1] == 0:
        raise ValueError(
            f"times must have shape (T,) or (B, T) with T >= 1, got {shape_text(times.shape)}"
        )
    if not np.isfinite(times).all():
        raise ValueError(f"times must be finite, got {times.tolist()}")
    rows = np.atleast_2d(times)  # (B, T): one rule per row, rows may differ in direction
    if rows.shape[-1] > 1:
        steps = np.diff(rows, axis=-1)
        ascending = steps[:, 0] > 0
        monotone = np.where(ascending[:, None], steps > 0, steps < 0).all(axis=-1)
        if not monotone.all():
            raise ValueError(
                f"times must be strictly increasing (GR00T) or strictly decreasing "
                f"(openpi/LeRobot), got {rows[~monotone][0].tolist()}"
            )
    else:
        if np.any(rows[:, 0] == 0.5):
            raise ValueError(
                "a single time of 0.5 leaves the direction of the Euler step undefined; "
                "expected 0 (GR00T) or 1 (openpi/LeRobot)"
            )
        ascending = rows[:, 0] < 0.5
    end = np.where(ascending, 1.0, 0.0)
    last = rows[:, -1]
    overshoot = np.where(ascending, last >= end, last <= end)
    if overshoot.any():
        row = int(np.argmax(overshoot))
        raise ValueError(
            f"times must lie strictly before the data end {end[row]} (ascending times end at 1, "
            f"descending at 0), but the last time is {last[row]}"
        )
    dtau = np.diff(np.concatenate([rows, end[:, None]], axis=-1), axis=-1)
    return dtau.reshape(times.shape)


def reintegrate(pred: ChunkPrediction | ChunkBatch) -> np.ndarray:
    """Re-run the Euler sampler from the recorded trace: ``noise + Σ_t Δτ_t · velocities[t]``.

    This is the fidelity check of an adapter: for a trace recorded from an explicit Euler
    sampler, ``reintegrate(pred)`` equals ``pred.actions`` up to the sampler's rounding (1e-12
    for a float64 sampler, ~1e-6 relative for float32/bfloat16). Step sizes come from
    :func:`euler_steps` on ``pred.flow_times()`` (the default ``t/T`` when times are absent),
    signed, so that both conventions are reproduced; the additions are done in evaluation
    order, as the sampler did them.

    Returns (H, D) for a :class:`ChunkPrediction`, (B, H, D) for a :class:`ChunkBatch`.

    >>> import numpy as np
    >>> v = np.stack([np.full((2, 1), 1.0), np.full((2, 1), 3.0)])   # T=2 velocities
    >>> reintegrate(ChunkPrediction(np.zeros((2, 1)), velocities=v, times=[1.0, 0.5],
    ...                             noise=np.zeros((2, 1)))).ravel().tolist()  # 1 -> 0
    [-2.0, -2.0]
    """
    if not isinstance(pred, ChunkPrediction | ChunkBatch):
        raise ValueError(
            f"pred must be a ChunkPrediction or a ChunkBatch, got {type(pred).__name__}"
        )
    velocities, noise = pred.velocities, pred.noise
    if velocities is None or noise is None:
        missing = [
            name for name, value in (("velocities", velocities), ("noise", noise)) if value is None
        ]
        raise ValueError(
            f"reintegrate needs {' and '.join(missing)}, which this prediction does not have: "
            "build it with trace_euler or VelocityRecorder, or pass velocities= and noise="
        )
    dtau = euler_steps(pred.flow_times())
    x = noise.copy()
    for t in range(velocities.shape[-3]):  # one addition per step, in the sampler's order
        x = x + dtau[..., t, None, None] * velocities[..., t, :, :]
    return x


def _convention_start(convention: Any) -> float:
    key = convention.strip().lower() if isinstance(convention, str) else convention
    if key not in CONVENTIONS:
        raise ValueError(f"unknown convention {convention!r}; expected one of {list(CONVENTIONS)}")
    return CONVENTIONS[key]


def trace_prediction(
    actions: Any, velocities: np.ndarray, times: np.ndarray, noise: np.ndarray
) -> ChunkPrediction | ChunkBatch:
    """velocities (T, [B,] H, D) in evaluation order -> a prediction (batch when 4-d)."""
    if velocities.ndim == 4:
        return ChunkBatch(actions, velocities=velocities.swapaxes(0, 1), times=times, noise=noise)
    return ChunkPrediction(actions, velocities=velocities, times=times, noise=noise)


def trace_euler(
    velocity_fn: Callable[..., Any],
    x0: Any,
    steps: int,
    *,
    convention: str = "gr00t",
    **kwargs: Any,
) -> ChunkPrediction | ChunkBatch:
    """Euler-integrate ``velocity_fn`` from ``x0`` with ``steps`` evaluations, recording the trace.

    ``"gr00t"``: ``τ_t = t/steps``, ``x ← x + (1/steps)·v``; ``"openpi"``/``"lerobot"``:
    ``τ_t = 1 + t·(−1/steps)``, ``x ← x + (−1/steps)·v``, the floats GR00T N1.7's action head
    and LeRobot's ``euler_integrate`` compute (openpi accumulates ``time += dt`` in float32,
    which agrees to float32 rounding).

    Args:
        velocity_fn: called as ``velocity_fn(x, tau, **kwargs)`` and returning v of x's shape.
            ``x`` is a float64 NumPy array when ``x0`` is anything ``np.asarray`` takes, and
            a torch tensor of ``x0``'s dtype and device when ``x0`` is a tensor (the update is
            then done in torch, as the policy would). ``tau`` is always a Python float, the
            exact time the update uses; a model that wants LeRobot's ``(B,)`` float32 time
            tensor can build it: ``torch.full((x.shape[0],), tau, device=x.device)``.
        x0: the noise, (H, D) or (B, H, D).
        steps: the number of velocity evaluations, T >= 1.
        convention: ``"gr00t"`` (τ from 0 to 1), ``"openpi"`` or ``"lerobot"`` (τ from 1 to 0).
        kwargs: passed on to every ``velocity_fn`` call (observation features, caches, ...).

    Returns:
        A :class:`ChunkPrediction` for (H, D) noise, a :class:`ChunkBatch` for (B, H, D), with
        ``actions`` the final x, ``velocities`` (T, H, D) in evaluation order, ``times`` (T,)
        and ``noise`` = x0.

    >>> import numpy as np
    >>> pred = trace_euler(lambda x, tau: -x, np.ones((3, 1)), steps=2, convention="openpi")
    >>> pred.times.tolist(), pred.actions.ravel().tolist()   # x <- x - 0.5 * (-x), twice
    ([1.0, 0.5], [2.25, 2.25, 2.25])
    """
    start = _convention_start(convention)
    steps = check_int(steps, "steps", 1)
    if not callable(velocity_fn):
        raise ValueError(f"velocity_fn must be callable, got {type(velocity_fn).__name__}")
    torch_mode = is_tensor(x0)
    noise = float64_copy(x0, "x0")
    check_chunk_shape(noise, "x0")
    if not np.isfinite(noise).all():
        raise ValueError("x0 must be finite, but it holds NaN or Inf")
    x = x0 if torch_mode else noise.copy()
    dt = 1.0 / steps if start == 0.0 else -1.0 / steps
    velocities, times = [], []
    for t in range(steps):
        # GR00T: t / steps; LeRobot/openpi: 1.0 + t * dt (the same floats those loops use).
        tau = t / steps if start == 0.0 else 1.0 + t * dt
        v = velocity_fn(x, tau, **kwargs)
        if torch_mode != is_tensor(v):
            kind = "a torch tensor" if torch_mode else "a NumPy array"
            raise ValueError(
                f"velocity_fn must return {kind} like x0, got {type(v).__name__} at step {t}"
            )
        recorded = float64_copy(v, "velocity")
        check_velocity(recorded, noise.shape, f"step {t} (tau={tau:g})")
        velocities.append(recorded)
        times.append(tau)
        x = x + dt * (v if torch_mode else recorded)
    return trace_prediction(x, np.stack(velocities), np.asarray(times), noise)
