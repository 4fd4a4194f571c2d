"""Flow-matching chunk policies for geoaac-gym (installed as ``geoaac_gym.policies``).

* The policy protocol (:class:`ChunkPolicy`): ``predict(obs, ...) -> ChunkPrediction``,
  ``predict_batch(obs_batch, ...) -> ChunkBatch``, ``reset(seed)``.
* The reference policy: :class:`FlowMatchingPolicy` (a small DiT-style action transformer,
  rectified flow, T Euler steps), configured by :class:`FlowPolicyConfig`, trained by
  ``geoaac-gym train`` (:mod:`geoaac_gym.policies.train`), saved as safetensors + JSON
  (:mod:`geoaac_gym.policies.checkpoint`; the resumable training state:
  :mod:`geoaac_gym.policies.training_state`).
* Bundled checkpoints: :func:`load` (``load("metaworld-mt10")``), :func:`available`.
* Adapters for third-party flow policies: :func:`trace_euler`, :class:`VelocityRecorder`,
  :func:`record_velocities`, :func:`reintegrate`, :func:`unnormalize`
  (:mod:`geoaac_gym.policies.adapters`; how-to: ``policies/ADAPTERS.md``).

Names load lazily: ``import geoaac_gym.policies`` does not import torch; the first use of a
torch-backed name does.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "ChunkPolicy",
    "FlowMatchingPolicy",
    "FlowPolicyConfig",
    "VelocityRecorder",
    "available",
    "load",
    "load_policy",
    "record_velocities",
    "reintegrate",
    "save_policy",
    "trace_euler",
    "unnormalize",
]

_WHERE = {
    "ChunkPolicy": "base",
    "FlowMatchingPolicy": "modeling_flow",
    "FlowPolicyConfig": "configuration_flow",
    "VelocityRecorder": "adapters",
    "record_velocities": "adapters",
    "reintegrate": "adapters",
    "trace_euler": "adapters",
    "unnormalize": "adapters",
    "available": "pretrained",
    "load": "pretrained",
    "load_policy": "pretrained",
    "save_policy": "pretrained",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        module = importlib.import_module(f"{__name__}.{_WHERE[name]}")
        return getattr(module, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
