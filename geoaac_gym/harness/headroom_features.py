"""What the strategies see at a branched decision: the features of a headroom record
(:mod:`geoaac_gym.harness.headroom`).

Each strategy's own reading of the decision, from its selector's diagnostics on the same
prediction and :class:`~geoaac_gym.execution.DecisionStep` the wrapper gives:

* ``geoaac``: GeoAAC's prefix profile, ``k_hat``, ``k50``, the motion bound's ``k_motion``,
  ``motion`` and ``q``, and its horizon (from the prediction's velocity trace);
* ``ms``: MS's per-step entropy curve, ``k_ent``, ``k_move`` and its horizon, from N samples
  of the features' own generation (its first sample has the executed chunk's noise);
* ``sa``: SA's forward and backward soft pointers ``mu_f``, ``mu_b``, ``N_f``, ``N_b`` and its
  horizon, from the attention map of that generation;

and the decision's place: ``t`` (control steps so far over the episode limit), ``env_steps``,
``limit``, the latency (``delay``, ``mode``) and the motion primitive ``phase`` of the chunk
(:mod:`geoaac_gym.harness.phases`; ``None`` for tasks without a gripper). A strategy whose
input is missing has no key. Numbers are rounded to 6 decimals; non-finite ones are ``None``.

>>> json_number(np.float64(0.1234567)), json_number(float("-inf")), json_number(np.int64(3))
(0.123457, None, 3)
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from geoaac_gym.harness import phases
from geoaac_gym.selectors import GeoAAC, MultiSample, SelfAttention
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.types import ChunkPrediction

__all__ = ["FEATURE_KEYS", "decision_features", "json_number", "json_value"]

#: The diagnostics each strategy's features keep.
FEATURE_KEYS = {
    "geoaac": ("profile", "k_hat", "k50", "k_motion", "motion", "q"),
    "ms": ("entropy", "k_ent", "k_move"),
    "sa": ("mu_f", "mu_b", "N_f", "N_b"),
}


def json_number(value: Any) -> int | float | None:
    """A number as JSON holds it: ints as ints, floats rounded to 6 decimals, non-finite
    ones as ``None``."""
    if isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    number = float(value)
    return round(number, 6) if math.isfinite(number) else None


def json_value(value: Any) -> Any:
    """Arrays and sequences as lists of :func:`json_number`, numbers as one; strings as is."""
    if isinstance(value, str) or value is None:
        return value
    if isinstance(value, (np.ndarray, list, tuple)):
        return [json_value(v) for v in value]
    return json_number(value)


def _diagnostics(
    selector: HorizonSelector, env: Any, pred: ChunkPrediction, key: str
) -> dict[str, Any]:
    """``selector``'s kept diagnostics and horizon on ``pred``, as the env would ask it."""
    selector.bind(env.context)
    decision = selector.select(pred, env.layout, env.decision_step())
    found = {name: json_value(decision.diagnostics.get(name)) for name in FEATURE_KEYS[key]}
    return {**found, "horizon": int(decision.horizon)}


def decision_features(
    env: Any, pred: ChunkPrediction, extra: ChunkPrediction | None, first_chunk: np.ndarray
) -> dict[str, Any]:
    """The features of the decision ``env`` (a ChunkedExecutionWrapper) is about to make on
    ``pred``; ``extra``: the features' own generation (samples, attention) or ``None``;
    ``first_chunk``: the episode's first predicted chunk (the open hand of the phases)."""
    context = env.context
    step = env.decision_step()
    limit = context.max_episode_steps
    features: dict[str, Any] = {
        "t": json_number(step.env_steps / limit) if limit else None,
        "env_steps": int(step.env_steps),
        "limit": limit,
        "delay": int(context.inference_delay),
        "mode": context.delay_mode,
        "phase": None,
    }
    layout = env.layout
    if phases.has_primitives(layout):
        start = phases.mean_gripper(first_chunk, layout)
        features["phase"] = phases.motion_primitive(pred.actions, layout, start)
    if pred.velocities is not None:
        features["geoaac"] = _diagnostics(GeoAAC(), env, pred, "geoaac")
    if extra is not None and extra.samples is not None and len(extra.samples) >= 2:
        ms = MultiSample(num_samples=len(extra.samples))
        features["ms"] = _diagnostics(ms, env, extra, "ms")
    if extra is not None and extra.attention is not None:
        features["sa"] = _diagnostics(SelfAttention(), env, extra, "sa")
    return features
