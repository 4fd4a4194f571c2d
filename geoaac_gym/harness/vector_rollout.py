"""The vector stepping path of :func:`geoaac_gym.harness.evaluation.rollout`: a Gymnasium
``SyncVectorEnv`` or ``AsyncVectorEnv`` of :class:`~geoaac_gym.ChunkedExecutionWrapper`
sub-envs, giving the records of the in-process path.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from geoaac_gym.harness.env_factory import SelectorSource, vector_env
from geoaac_gym.harness.episode_bookkeeping import EpisodeBook, Slot
from geoaac_gym.types import ChunkBatch
from geoaac_gym.utils.observations import assign_rows, observation_row, select_rows

if TYPE_CHECKING:
    from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

__all__ = ["run_vector"]


def run_vector(
    run: EpisodeBook,
    mode: str,
    task: str,
    selector: SelectorSource,
    make_kwargs: dict[str, Any],
    num_slots: int,
) -> None:
    """Step a vector env of ``num_slots`` sub-envs (``mode`` ``"sync"`` or ``"async"``) until
    the episode queue is empty."""
    # Autoreset is off: each sub-env is reset by hand (a masked reset) with its episode's
    # seed. A sub-env without an episode is still stepped (with a copy of an active row's
    # chunk); its results are dropped and, its env and selector its own, change nothing.
    vec = vector_env(mode, task, selector, make_kwargs, num_slots)
    policy = run.policy
    slots = [Slot() for _ in range(num_slots)]
    try:
        for slot in slots:  # num_slots <= episodes: every sub-env starts with one
            run.next_episode(slot)
        obs, _ = vec.reset(seed=[s.seed for s in slots])
        for slot in slots:  # the reset itself is part of the episode's time, as in-process
            slot.started = time.perf_counter()
        if num_slots == 1 and hasattr(policy, "reset"):
            policy.reset()
        active = list(range(num_slots))
        while active:
            obs, active = _step_round(run, vec, slots, obs, active)
    finally:
        vec.close()


def _step_round(
    run: EpisodeBook,
    vec: SyncVectorEnv | AsyncVectorEnv,
    slots: list[Slot],
    obs: Any,
    active: list[int],
) -> tuple[Any, list[int]]:
    """One round: inference for the ``active`` sub-envs, one vector step, each ended episode
    accounted and its sub-env reset for the next one; (the observations, the still active)."""
    num_slots = len(slots)
    rows = select_rows(obs, active)
    prefixes = None
    if run.guided:  # one call: with AsyncVectorEnv each get_attr is a round trip
        every = vec.get_attr("prefix")
        prefixes = [every[i] for i in active]
    batch = run.predict(rows, [slots[i] for i in active], prefixes)
    obs, rewards, terms, truncs, infos = vec.step(
        _batched_action(batch, active, num_slots, run.fields)
    )
    reset_mask = np.zeros(num_slots, dtype=np.bool_)
    seeds: list[int | None] = [None] * num_slots  # None: an idle env's draw is unused
    still = []
    for i in range(num_slots):
        if i not in active:  # idle: only keep it steppable
            reset_mask[i] = bool(terms[i] or truncs[i])
            continue
        info = _info_row(infos, i)
        row = observation_row(rows, active.index(i))
        if not run.add_step(slots[i], row, rewards[i], bool(terms[i]), bool(truncs[i]), info):
            still.append(i)
        elif run.next_episode(slots[i]):
            reset_mask[i], seeds[i] = True, slots[i].seed
            still.append(i)
        else:  # no episode left for it: idle from now on
            reset_mask[i] = bool(terms[i] or truncs[i])
    if reset_mask.any():
        fresh, _ = vec.reset(seed=seeds, options={"reset_mask": reset_mask})
        assign_rows(obs, reset_mask, fresh)
        now = time.perf_counter()
        for fresh_slot in np.flatnonzero(reset_mask):
            slots[fresh_slot].started = now
        if num_slots == 1 and still and hasattr(run.policy, "reset"):
            run.policy.reset()
    return obs, still


def _info_row(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env ``i``'s info from a vector env's batched ``infos`` (the ``_key`` masks left out;
    nested dicts, such as the diagnostics, row by row too)."""
    return {
        key: _info_row(value, i) if isinstance(value, dict) else value[i]
        for key, value in infos.items()
        if not key.startswith("_")
    }


def _batched_action(
    batch: ChunkBatch, active: list[int], num_slots: int, fields: tuple[str, ...]
) -> dict[str, np.ndarray]:
    """The vector env's Dict action: ``fields`` of ``batch`` (rows of the ``active`` sub-envs)
    stacked to ``num_slots`` rows, an idle sub-env getting a copy of the first active row."""
    # float64, as in-process: the spaces' float32 would round the velocity trace and could
    # move a GeoAAC boundary.
    out = {}
    for name in fields:
        values = np.asarray(getattr(batch, name))
        if len(active) == num_slots:
            out[name] = values
            continue
        full = np.empty((num_slots, *values.shape[1:]), dtype=values.dtype)
        full[:] = values[0]
        full[active] = values
        out[name] = full
    return out
