"""Record the velocities a sampler evaluates, without owning its loop.

:class:`VelocityRecorder` wraps a velocity function (or is fed with
:meth:`VelocityRecorder.record`) and builds the :class:`~geoaac_gym.ChunkPrediction` from what
was recorded; :func:`record_velocities` patches the velocity method of a policy's model
(openpi's PyTorch ``denoise_step``, LeRobot's ``denoise_step`` without RTC) for the duration
of a ``with`` block. The patch is excluded from ``torch.compile`` tracing
(:func:`compile_disabled`), so a compiled sampler records too: Dynamo breaks its graph at the
recorder and runs it eagerly. Torch tensors are detached, moved to the CPU and widened to
float64 when recorded; this module never imports torch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import sys
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from geoaac_gym.policies.euler_trace import (
    check_chunk_shape,
    check_velocity,
    euler_steps,
    float64_copy,
    shape_text,
    trace_prediction,
)
from geoaac_gym.types import ChunkBatch, ChunkPrediction
from geoaac_gym.utils.validation import check_int

__all__ = ["VelocityRecord", "VelocityRecorder", "compile_disabled", "record_velocities"]


def compile_disabled(fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` excluded from ``torch.compile`` tracing when torch is loaded (else ``fn``).

    Dynamo would trace into a recorder and fail on its NumPy copies (a hard error at the
    first compiled call); a disabled function is a graph break that runs eagerly, with real
    tensors. torch is taken from ``sys.modules``, not imported: a policy that has not loaded
    torch cannot be compiled either.
    """
    torch = sys.modules.get("torch")
    disable = getattr(getattr(torch, "compiler", None), "disable", None)
    if disable is None:
        return fn

    def call(*args: Any, **kwargs: Any) -> Any:  # a plain function: what disable() wraps best
        return fn(*args, **kwargs)

    call.__wrapped__ = fn  # type: ignore[attr-defined]
    return disable(call)


@dataclasses.dataclass(frozen=True)
class VelocityRecord:
    """One recorded evaluation: ``x`` and ``v`` as float64 arrays of one shape, ``tau`` a float."""

    x: np.ndarray
    tau: float
    v: np.ndarray


class VelocityRecorder:
    """A drop-in wrapper around a velocity function that records every call's (x, τ, v).

    Args:
        velocity_fn: the function or bound method that computes the velocity; ``None`` for a
            recorder fed only through :meth:`record`.
        x_arg: where x is among the call's arguments: a positional index, or a parameter name
            (found among the keywords, else at that parameter's position in ``velocity_fn``'s
            signature). Default ``"x_t"``, LeRobot's and openpi's name.
        time_arg: the same for the flow time; default ``"timestep"``. A scalar, or a tensor
            with a batch axis whose entries are all equal.
        output: ``None`` when ``velocity_fn`` returns the velocity, else the index or key that
            selects it from a returned tuple or dict. The full return value is passed on.

    The recorder returns exactly what ``velocity_fn`` returns, so the sampler runs unchanged.
    Calls are recorded in order; :meth:`reset` between generations.

    >>> import numpy as np
    >>> from geoaac_gym.policies.euler_trace import reintegrate
    >>> rec = VelocityRecorder(lambda x_t, timestep: 2 * x_t)
    >>> x, dt = np.ones((3, 2)), -0.5                     # a LeRobot-style loop, 1 -> 0
    >>> for step in range(2):
    ...     x = x + dt * rec(x_t=x, timestep=1.0 + step * dt)
    >>> pred = rec.prediction(actions=x)
    >>> pred.times.tolist(), bool(np.allclose(reintegrate(pred), x))
    ([1.0, 0.5], True)
    """

    def __init__(
        self,
        velocity_fn: Callable[..., Any] | None = None,
        *,
        x_arg: int | str = "x_t",
        time_arg: int | str = "timestep",
        output: int | str | None = None,
    ) -> None:
        if velocity_fn is not None and not callable(velocity_fn):
            raise ValueError(
                f"velocity_fn must be callable or None, got {type(velocity_fn).__name__}"
            )
        for name, value in (("x_arg", x_arg), ("time_arg", time_arg)):
            if isinstance(value, bool) or not (
                (isinstance(value, int) and value >= 0) or (isinstance(value, str) and value)
            ):
                raise ValueError(
                    f"{name} must be a positional index >= 0 or a parameter name, got {value!r}"
                )
        if output is not None and (isinstance(output, bool) or not isinstance(output, int | str)):
            raise ValueError(f"output must be None, an index or a key, got {output!r}")
        self.velocity_fn = velocity_fn
        self.x_arg = x_arg
        self.time_arg = time_arg
        self.output = output
        self.records: list[VelocityRecord] = []
        self._positions = self._parameter_positions(velocity_fn)

    @staticmethod
    def _parameter_positions(fn: Callable[..., Any] | None) -> dict[str, int]:
        """Positional index of each parameter that can be passed positionally."""
        if fn is None:
            return {}
        try:
            params = inspect.signature(fn).parameters.values()
        except (TypeError, ValueError):  # a builtin without a signature: keywords only
            return {}
        kinds = (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD)
        return {p.name: i for i, p in enumerate(p for p in params if p.kind in kinds)}

    def __repr__(self) -> str:
        name = getattr(self.velocity_fn, "__qualname__", repr(self.velocity_fn))
        return f"VelocityRecorder({name}, calls={len(self.records)})"

    def __len__(self) -> int:
        return len(self.records)

    def _argument(self, args: tuple, kwargs: dict, which: str) -> Any:
        spec = getattr(self, which)
        if isinstance(spec, str) and spec in kwargs:
            return kwargs[spec]
        index = self._positions.get(spec) if isinstance(spec, str) else spec
        if index is not None and index < len(args):
            return args[index]
        raise ValueError(
            f"{which}={spec!r} is not among the arguments of this call ({len(args)} positional, "
            f"keywords {sorted(kwargs)}); pass the parameter's name or positional index"
        )

    def _velocity(self, result: Any) -> Any:
        if self.output is None:
            return result
        try:
            return result[self.output]
        except (KeyError, IndexError, TypeError) as exc:
            raise ValueError(
                f"output={self.output!r} does not select the velocity from velocity_fn's return "
                f"value of type {type(result).__name__}: {exc!r}"
            ) from exc

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        if self.velocity_fn is None:
            raise ValueError("this recorder wraps no velocity_fn; feed it with record(x, tau, v)")
        # Copy x and τ before the call, in case the model edits its input in place.
        x = float64_copy(self._argument(args, kwargs, "x_arg"), "x")
        tau = self._argument(args, kwargs, "time_arg")
        result = self.velocity_fn(*args, **kwargs)
        self.record(x, tau, self._velocity(result))
        return result

    def record(self, x: Any, tau: Any, v: Any) -> None:
        """Record one evaluation: x and v of shape (H, D) or (B, H, D), τ a scalar or (B,)."""
        x = float64_copy(x, "x")
        check_chunk_shape(x, "x")
        call = f"call {len(self.records)}"
        times = float64_copy(tau, "time")
        if times.size == 0 or not np.isfinite(times).all():
            raise ValueError(f"the time at {call} must be a finite number, got {times.tolist()}")
        if np.any(times != times.flat[0]):
            raise ValueError(
                f"the time at {call} differs across the batch ({times.tolist()}); only one flow "
                "time per evaluation is supported (not per-sample or per-position times)"
            )
        v = float64_copy(v, "velocity")
        check_velocity(v, x.shape, call)
        if self.records and x.shape != self.records[0].x.shape:
            raise ValueError(
                f"x has shape {shape_text(x.shape)} at {call} but {shape_text(self.records[0].x.shape)} "
                "at call 0; call reset() between generations of different shapes"
            )
        self.records.append(VelocityRecord(x, float(times.flat[0]), v))

    def reset(self) -> None:
        """Forget every recorded call (do this between generations)."""
        self.records.clear()

    def prediction(
        self,
        actions: Any = None,
        *,
        squeeze_batch: bool = False,
        action_dim: int | None = None,
    ) -> ChunkPrediction | ChunkBatch:
        """The recorded trace as a :class:`ChunkPrediction` (or a :class:`ChunkBatch`).

        Args:
            actions: the chunk the policy returned, (H, D) or (B, H, D), in the units of the
                recorded x (see ``policies/ADAPTERS.md`` for a normalising policy). ``None``
                takes the last Euler update from the recorded points,
                ``x_last + Δτ_last · v_last``, with Δτ_last from :func:`euler_steps`.
            squeeze_batch: the recorded x is (1, H, D): drop the batch axis and return a
                :class:`ChunkPrediction` (``actions`` may then be (H, D) or (1, H, D)).
            action_dim: keep the first ``action_dim`` action dims of x and v (LeRobot's π0
                pads actions to ``max_action_dim`` and cuts the returned chunk back).

        Returns:
            ``velocities`` (T, H, D) in call order, ``times`` (T,), ``noise`` the first x.
        """
        if not self.records:
            raise ValueError(
                "no velocity was recorded: was the patched method called (inside the with "
                "block, by this instance)?"
            )
        times = np.array([r.tau for r in self.records])
        if times.size > 1 and not (np.all(np.diff(times) > 0) or np.all(np.diff(times) < 0)):
            raise ValueError(
                f"the recorded times {times.tolist()} are not strictly monotone: did the sampler "
                "run more than once, or evaluate twice per step? call reset() between generations"
            )
        xs = np.stack([r.x for r in self.records])
        vs = np.stack([r.v for r in self.records])
        if squeeze_batch:
            if xs.ndim != 4 or xs.shape[1] != 1:
                raise ValueError(
                    f"squeeze_batch=True needs a recorded x of shape (1, H, D), got "
                    f"{shape_text(xs.shape[1:])}"
                )
            xs, vs = xs[:, 0], vs[:, 0]
        if action_dim is not None:
            full = xs.shape[-1]
            try:
                action_dim = check_int(action_dim, "action_dim", 1, full)
            except ValueError as err:
                raise ValueError(f"{err} (the recorded D is {full})") from None
            xs, vs = xs[..., :action_dim], vs[..., :action_dim]
        if actions is None:
            actions = xs[-1] + euler_steps(times)[-1] * vs[-1]
        else:
            actions = float64_copy(actions, "actions")
            if squeeze_batch and actions.ndim == 3 and actions.shape[0] == 1:
                actions = actions[0]
            if actions.shape[:-1] == xs.shape[1:-1] and actions.shape[-1] < xs.shape[-1]:
                raise ValueError(
                    f"actions have D={actions.shape[-1]} but the recorded x has D={xs.shape[-1]}: "
                    f"if the policy pads its actions, pass action_dim={actions.shape[-1]}"
                )
            if actions.shape != xs.shape[1:]:
                raise ValueError(
                    f"actions must have the shape of the recorded x, {shape_text(xs.shape[1:])}, "
                    f"got {shape_text(actions.shape)}"
                )
        return trace_prediction(actions, vs, times, xs[0])


@contextlib.contextmanager
def record_velocities(
    obj: Any,
    method_name: str,
    *,
    x_arg: int | str = "x_t",
    time_arg: int | str = "timestep",
    output: int | str | None = None,
) -> Iterator[VelocityRecorder]:
    """Patch ``obj.<method_name>`` with a :class:`VelocityRecorder` for the ``with`` block.

    Only this instance is patched (an instance attribute shadows the class's method), and the
    original is restored on exit, also when the block raises. The sampler must look the
    method up on the instance at call time (``self.denoise_step(...)``, as LeRobot and openpi
    do); a method captured before the block is not seen. A ``torch.compile``d sampler is fine:
    the patch is excluded from tracing, Dynamo recompiles for the patched instance and runs
    the recorder eagerly. Under LeRobot's real-time chunking the sampler integrates a guided
    velocity, not ``denoise_step``'s: use :func:`record_euler_integrate` there.

    >>> import numpy as np
    >>> class Flow:                                        # LeRobot-style: tau 1 -> 0
    ...     def denoise_step(self, x_t, timestep):
    ...         return np.ones_like(x_t)
    ...     def sample(self, noise, steps=4):
    ...         x_t, dt = noise, -1.0 / steps
    ...         for step in range(steps):
    ...             x_t = x_t + dt * self.denoise_step(x_t=x_t, timestep=1.0 + step * dt)
    ...         return x_t
    >>> flow = Flow()
    >>> with record_velocities(flow, "denoise_step") as rec:
    ...     chunk = flow.sample(np.zeros((3, 2)))
    >>> rec.prediction(actions=chunk).times.tolist(), "denoise_step" in vars(flow)
    ([1.0, 0.75, 0.5, 0.25], False)
    """
    if not isinstance(method_name, str) or not method_name:
        raise ValueError(f"method_name must be a method's name, got {method_name!r}")
    original = getattr(obj, method_name, None)
    if original is None or not callable(original):
        raise ValueError(f"{type(obj).__name__} has no method {method_name!r} to record")
    # An instance attribute of that name (e.g. an earlier patch) is put back; otherwise the
    # patch is deleted so that the class's method shows through again.
    instance_dict = getattr(obj, "__dict__", {})
    had_own = method_name in instance_dict
    own = instance_dict.get(method_name)
    recorder = VelocityRecorder(original, x_arg=x_arg, time_arg=time_arg, output=output)
    setattr(obj, method_name, compile_disabled(recorder))
    try:
        yield recorder
    finally:
        if had_own:
            setattr(obj, method_name, own)
        else:
            delattr(obj, method_name)
