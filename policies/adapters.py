"""Turn a flow-matching policy's Euler sampler into a :class:`~geoaac_gym.ChunkPrediction`.

GeoAAC needs the velocity the sampler evaluated at every integration step, in evaluation
order, with the flow time of each evaluation. Four ways to get it:

* :func:`trace_euler` — you own the velocity function: integrate with it and record the trace
  (:mod:`geoaac_gym.policies.euler_trace`).
* :class:`VelocityRecorder` — you own the loop: wrap the velocity call, then build the
  prediction from what was recorded (or push points with :meth:`VelocityRecorder.record`).
* :func:`record_velocities` — you own neither: patch the velocity method of a policy's model
  (openpi's PyTorch ``denoise_step``, LeRobot's ``denoise_step`` without RTC) for the
  duration of a ``with`` block (both: :mod:`geoaac_gym.policies.velocity_recorder`).
* :func:`record_euler_integrate` — a LeRobot policy that samples with LeRobot's shared
  ``euler_integrate`` (π0, π0.5, SmolVLA, EO1): records the velocity each Euler update used,
  the guided one under real-time chunking (RTC) (:mod:`geoaac_gym.policies.lerobot_hooks`).

Both patches are excluded from ``torch.compile`` tracing (``torch.compiler.disable``), so a
compiled sampler records too: Dynamo breaks its graph at the recorder and runs it eagerly.

:func:`reintegrate` is the fidelity check: it re-runs the Euler updates from the recorded
``noise``, ``velocities`` and ``times`` and must give back the returned chunk. If it does not,
the trace is not the one that produced the actions (a guided or clamped sampler, a second
generation recorded into the same trace, velocities in other units than the actions).

Time conventions (``docs/method.md``): ``"gr00t"`` integrates τ from 0 (noise) to 1
(data), ``x ← x + (1/T)·v(x, t/T)``; ``"openpi"`` (alias ``"lerobot"``) from 1 (noise) to 0,
``x ← x + (−1/T)·v(x, 1 − t/T)``. The geometry uses ``|Δτ|`` only, so both give the same
horizon for the same velocities; the sign matters for :func:`reintegrate`.

:func:`unnormalize` and :func:`normalization_affine` put a trace recorded in a policy's
normalised action space into env units (:mod:`geoaac_gym.policies.normalization`).

Torch tensors work everywhere (detached, moved to the CPU and widened to float64 when
recorded); these modules never import torch (they use the one the policy has loaded). This
one gathers their public names: import them from here.

Example — a constant-velocity flow, where the recorded trace is known exactly:

>>> import numpy as np
>>> pred = trace_euler(lambda x, tau: np.ones_like(x), np.zeros((4, 2)), steps=5)
>>> pred.denoising_steps, pred.flow_times().tolist()
(5, [0.0, 0.2, 0.4, 0.6, 0.8])
>>> bool(np.allclose(pred.actions, 1.0)), bool(np.allclose(reintegrate(pred), pred.actions))
(True, True)
"""

from __future__ import annotations

from geoaac_gym.policies.euler_trace import CONVENTIONS, euler_steps, reintegrate, trace_euler
from geoaac_gym.policies.lerobot_hooks import record_euler_integrate
from geoaac_gym.policies.normalization import (
    NORMALIZATION_MODES,
    normalization_affine,
    unnormalize,
)
from geoaac_gym.policies.velocity_recorder import (
    VelocityRecord,
    VelocityRecorder,
    record_velocities,
)

__all__ = [
    "CONVENTIONS",
    "NORMALIZATION_MODES",
    "VelocityRecord",
    "VelocityRecorder",
    "euler_steps",
    "normalization_affine",
    "record_euler_integrate",
    "record_velocities",
    "reintegrate",
    "trace_euler",
    "unnormalize",
]
