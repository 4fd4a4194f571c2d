"""Record the Euler trace of a LeRobot policy through LeRobot's shared ``euler_integrate``.

LeRobot's π0, π0.5, SmolVLA and EO1 sample with ``euler_integrate`` of
``lerobot.policies.common.flow_matching``; :func:`record_euler_integrate` patches that loop in
the policy's modeling module for a ``with`` block and records the velocity each Euler update
used, the guided one under real-time chunking (RTC). LeRobot itself is not imported: the
module is the one the policy's class was loaded from.
"""

from __future__ import annotations

import contextlib
import inspect
import sys
from collections.abc import Callable, Iterator
from typing import Any

from geoaac_gym.policies.euler_trace import float64_copy
from geoaac_gym.policies.velocity_recorder import VelocityRecorder, compile_disabled

__all__ = ["record_euler_integrate"]


class _GuidedVelocityRecorder:
    """Stands in for a LeRobot ``RTCProcessor`` inside one ``euler_integrate`` call: every
    attribute is the processor's, except that ``denoise_step`` (which returns the *guided*
    velocity the Euler update uses) records its ``(x_t, time, v)``."""

    def __init__(self, processor: Any, recorder: VelocityRecorder) -> None:
        self._processor = processor
        self._recorder = recorder
        self._signature = inspect.signature(processor.denoise_step)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._processor, name)

    def denoise_step(self, *args: Any, **kwargs: Any) -> Any:
        arguments = self._signature.bind(*args, **kwargs).arguments
        x = float64_copy(arguments["x_t"], "x_t")  # before the call: it may work on x_t in place
        v = self._processor.denoise_step(*args, **kwargs)
        self._recorder.record(x, arguments["time"], v)
        return v


def _no_shared_euler_message(policy: Any, module: Any) -> str:
    """Why ``policy``'s sampler cannot be recorded by :func:`record_euler_integrate`."""
    name = f"{type(policy).__name__} ({module.__name__})"
    config = getattr(policy, "config", None)
    method = getattr(config, "integration_method", None)
    if method == "rk4":  # LeRobot's multi_task_dit: FlowMatchingObjective._rk4_integrate
        return (
            f"{name} integrates with RK4 (config.integration_method='rk4'): four velocity "
            "evaluations per step, which no Euler trace re-integrates; GeoAAC needs an Euler "
            "sampler (integration_method='euler')"
        )
    hint = (
        "record its own loop with record_velocities(model, '<velocity method>') or write the "
        "loop around trace_euler (policies/ADAPTERS.md)"
    )
    if "groot" in module.__name__:  # N1.7's head runs its loop inline: no velocity method
        hint = (
            "GR00T N1.7's action head runs its Euler loop inline; record it with forward hooks "
            "on head.action_encoder / head.action_decoder (policies/ADAPTERS.md, GR00T N1.7)"
        )
    if method == "euler":  # multi_task_dit's own _euler_integrate calls its velocity network
        hint = (
            "its own Euler loop calls policy.noise_predictor(x, t, ...): record it with "
            "record_velocities(policy.noise_predictor, 'forward', x_arg=0, time_arg=1)"
        )
    return (
        f"{name} does not sample with LeRobot's shared euler_integrate "
        f"(lerobot.policies.common.flow_matching, used by pi0, pi05, smolvla and eo1): {hint}"
    )


@contextlib.contextmanager
def record_euler_integrate(policy: Any) -> Iterator[VelocityRecorder]:
    """Record the Euler trace of a LeRobot policy that samples with LeRobot's ``euler_integrate``.

    Patches ``euler_integrate`` in the policy's modeling module (the module of
    ``type(policy)``, which imports it by name) for the ``with`` block and records each call's
    ``(x_t, time, v)``; under RTC (``rtc_enabled``) the recorded velocity is the guided one
    ``rtc_processor.denoise_step`` returns, which the update adds. LeRobot's loop runs
    unchanged and the patch is excluded from ``torch.compile`` tracing.

    The recorded ``x`` and ``v`` are in the model's normalised space, padded to
    ``max_action_dim``: ``rec.prediction(actions=chunk, action_dim=D)`` cuts the padding. One
    generation per block (or ``rec.reset()`` between them). A policy whose module has no
    ``euler_integrate`` (GR00T, multi_task_dit) gets a ``ValueError`` that says what to use
    instead.

    >>> import types
    >>> import numpy as np
    >>> def euler_integrate(denoise_fn, noise, num_steps, **rtc):   # LeRobot's loop, NumPy
    ...     x_t, dt = noise, -1.0 / num_steps
    ...     for step in range(num_steps):
    ...         x_t = x_t + dt * denoise_fn(x_t, 1.0 + step * dt)
    ...     return x_t
    >>> modeling = types.ModuleType("modeling_toy")
    >>> modeling.euler_integrate = euler_integrate
    >>> Toy = type("Toy", (), {"__module__": "modeling_toy"})
    >>> sys.modules["modeling_toy"] = modeling
    >>> with record_euler_integrate(Toy()) as rec:
    ...     chunk = modeling.euler_integrate(lambda x, t: np.ones_like(x), np.zeros((2, 1)), 2)
    >>> rec.prediction(actions=chunk).times.tolist(), modeling.euler_integrate is euler_integrate
    ([1.0, 0.5], True)
    >>> del sys.modules["modeling_toy"]
    """
    module = sys.modules.get(type(policy).__module__)
    original = None if module is None else vars(module).get("euler_integrate")
    if module is None or not callable(original):
        raise ValueError(_no_shared_euler_message(policy, module or type(policy)))
    recorder = VelocityRecorder()

    def recording_euler_integrate(
        denoise_fn: Callable[..., Any], noise: Any, num_steps: int, *args: Any, **kwargs: Any
    ) -> Any:
        processor = kwargs.get("rtc_processor")
        if kwargs.get("rtc_enabled") and processor is not None:
            kwargs["rtc_processor"] = _GuidedVelocityRecorder(processor, recorder)
            return original(denoise_fn, noise, num_steps, *args, **kwargs)

        def recording_denoise(x_t: Any, time: Any, *more: Any, **options: Any) -> Any:
            x = float64_copy(x_t, "x_t")
            v = denoise_fn(x_t, time, *more, **options)
            recorder.record(x, time, v)
            return v

        return original(recording_denoise, noise, num_steps, *args, **kwargs)

    vars(module)["euler_integrate"] = compile_disabled(recording_euler_integrate)
    try:
        yield recorder
    finally:
        vars(module)["euler_integrate"] = original
