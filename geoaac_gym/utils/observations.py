"""Batches of observations, arrays or (nested) dicts of arrays, one row per env.

An observation is a state vector or a dict such as ``{"agent_pos": state, "pixels": {camera:
image}}`` (:mod:`geoaac_gym.envs.pixels`, LeRobot's convention). A *batch* is an array with
one row per env, or a dict of batches with the observations' keys. Floating-point leaves are
float64; every other leaf keeps its dtype (camera images stay ``uint8``).

>>> rows = [{"agent_pos": np.zeros(2), "pixels": {"cam": np.ones((2, 2, 3), np.uint8)}}] * 3
>>> batch = stack_observations(rows)
>>> batch["agent_pos"].shape, batch["pixels"]["cam"].shape, batch["pixels"]["cam"].dtype
((3, 2), (3, 2, 2, 3), dtype('uint8'))
>>> observation_row(batch, 1)["pixels"]["cam"].shape
(2, 2, 3)
>>> state_vector(observation_row(batch, 1))
array([0., 0.])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "assign_rows",
    "observation_row",
    "select_rows",
    "stack_observations",
    "state_vector",
]

#: The key of a dict observation's state vector (LeRobot's gym-env convention).
STATE_KEY = "agent_pos"


def stack_observations(observations: Sequence[Any]) -> Any:
    """One batch of the observations of several envs, row ``i`` the ``i``-th observation.

    Arrays (and lists of numbers) stack as ``float64``, exactly ``np.stack([np.asarray(o,
    dtype=np.float64) ...])``; dicts stack key by key (recursively), their floating-point leaves
    as ``float64`` and the others (``uint8`` images) in their own dtype.

    Raises:
        ValueError: no observations, or observations whose keys differ.
    """
    if len(observations) == 0:
        raise ValueError("stack_observations needs at least one observation, got none")
    first = observations[0]
    if not isinstance(first, Mapping):
        return np.stack([np.asarray(o, dtype=np.float64) for o in observations])
    keys = list(first.keys())
    for other in observations[1:]:
        if not isinstance(other, Mapping) or list(other.keys()) != keys:
            found = list(other.keys()) if isinstance(other, Mapping) else type(other).__name__
            raise ValueError(f"observations must share their keys {keys}, got {found}")
    return {key: _stack_leaves([o[key] for o in observations]) for key in keys}


def _stack_leaves(values: list[Any]) -> Any:
    if isinstance(values[0], Mapping):
        return stack_observations(values)
    arrays = [np.asarray(v) for v in values]
    floating = any(a.dtype.kind not in "biu" for a in arrays)
    return np.stack([a.astype(np.float64) if floating else a for a in arrays])


def observation_row(batch: Any, index: int) -> Any:
    """Row ``index`` of a batch: one env's observation (a dict of arrays for dict batches)."""
    if isinstance(batch, Mapping):
        return {key: observation_row(value, index) for key, value in batch.items()}
    return batch[index]


def select_rows(batch: Any, rows: Any) -> Any:
    """The rows ``rows`` (indices, a boolean mask or a slice) of a batch, as a batch: arrays
    (and dict leaves) indexed alike, floating-point ones as ``float64``.

    For an array batch this is ``np.asarray(batch[rows], dtype=np.float64)``."""
    if not isinstance(batch, Mapping):
        return np.asarray(np.asarray(batch)[rows], dtype=np.float64)
    return {key: _select_leaves(value, rows) for key, value in batch.items()}


def _select_leaves(value: Any, rows: Any) -> Any:
    if isinstance(value, Mapping):
        return {key: _select_leaves(v, rows) for key, v in value.items()}
    selected = np.asarray(value)[rows]
    return selected if selected.dtype.kind in "biu" else selected.astype(np.float64, copy=False)


def assign_rows(batch: Any, mask: Any, fresh: Any) -> Any:
    """``batch[mask] = fresh[mask]`` on every leaf, in place (``mask`` a boolean row mask or
    indices; ``fresh`` a batch of the same structure); returns ``batch``.

    Raises:
        ValueError: ``fresh`` lacks a key of ``batch`` (or is no dict where ``batch`` is).
    """
    if isinstance(batch, Mapping):
        if not isinstance(fresh, Mapping) or set(fresh.keys()) != set(batch.keys()):
            found = list(fresh.keys()) if isinstance(fresh, Mapping) else type(fresh).__name__
            raise ValueError(f"fresh must have the keys {list(batch.keys())}, got {found}")
        for key, value in batch.items():
            assign_rows(value, mask, fresh[key])
        return batch
    batch[mask] = np.asarray(fresh)[mask]
    return batch


def state_vector(observation: Any) -> Any:
    """The state of one observation (or batch): ``observation["agent_pos"]`` of a dict, the
    observation itself otherwise (what phase labelling and observers read)."""
    if isinstance(observation, Mapping):
        if STATE_KEY not in observation:
            raise ValueError(
                f"a dict observation needs its state under {STATE_KEY!r}, got the keys "
                f"{list(observation.keys())}"
            )
        return observation[STATE_KEY]
    return observation
