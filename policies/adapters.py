"""Turn a flow-matching policy's Euler sampler into a :class:`~geoaac_gym.ChunkPrediction`.

GeoAAC needs the velocity the sampler evaluated at every integration step, in evaluation
order, with the flow time of each evaluation. Four ways to record it (how-to:
``policies/ADAPTERS.md``):

* :func:`trace_euler`: you own the velocity function; it integrates and records.
* :class:`VelocityRecorder`: you own the loop; wrap the velocity call (or feed
  :meth:`VelocityRecorder.record`), then build the prediction.
* :func:`record_velocities`: you own neither; it patches a model's velocity method (openpi's
  or LeRobot's ``denoise_step``) for a ``with`` block.
* :func:`record_euler_integrate`: a LeRobot policy that samples with LeRobot's shared
  ``euler_integrate`` (π0, π0.5, SmolVLA, EO1), the guided velocity under RTC included.

:func:`reintegrate` is the fidelity check: re-run from the recorded trace, the Euler updates
must give back the chunk. :func:`unnormalize` and :func:`normalization_affine` put a trace
recorded in a policy's normalised action space into env units. Torch tensors work everywhere
and these modules never import torch. This module gathers their public names: import them
from here.

Example, a constant-velocity flow, where the recorded trace is known exactly:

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
