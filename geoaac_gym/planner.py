"""What one chunked step runs, on the latency timeline — pure, testable without an env.

A step of :class:`~geoaac_gym.wrappers.ChunkedExecutionWrapper` executes a *lead* (what runs
while the chunk is being computed) and then the chunk's *own* actions. With an inference
delay of d control steps:

* ``mode="hold"``: the lead is d hold actions, then actions ``0 .. h-1`` of the chunk run;
* ``mode="async"`` (real-time chunking): the lead is the d actions the previous chunk queued
  (d hold actions before the first chunk of an episode); the chunk's first d actions belong
  to time already spent, so its own actions are ``d .. h-1``, and ``h .. h+d-1`` are queued
  for the next step. The horizon is clamped to ``d + 1 <= h <= H - d``.
* ``mode="rtc"`` (real-time chunking with guidance): the timeline of ``"async"``; the plan
  also keeps the chunk's *tail* ``h .. H-1`` (clipped), which the next chunk is generated
  towards (:class:`~geoaac_gym.types.ActionPrefix`; its first d actions are the queued ones).

With d = 0 both modes run actions ``0 .. h-1`` and nothing else. Actions are clipped to the
action bounds here, once, so what is queued is what will run.

>>> import numpy as np
>>> chunk = np.arange(8.0)[:, None]            # H = 8 actions of one dim
>>> plan = plan_step(chunk, 4, delay=2, mode="async", pending=None,
...                  hold=np.zeros((2, 1)), low=np.array([-9.0]), high=np.array([9.0]))
>>> plan.lead.ravel().tolist(), plan.own.ravel().tolist(), plan.queued.ravel().tolist()
([0.0, 0.0], [2.0, 3.0], [4.0, 5.0])
>>> plan.horizon, plan.clamped, plan.tail.ravel().tolist()
(4, False, [4.0, 5.0, 6.0, 7.0])
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["DELAY_MODES", "StepPlan", "clamp_horizon", "plan_step"]

DELAY_MODES = ("hold", "async", "rtc")


@dataclasses.dataclass(frozen=True)
class StepPlan:
    """The actions of one chunked step, in the order they run."""

    lead: np.ndarray | None  #: (d, D) hold or queued actions before the chunk's own; None if d = 0
    own: np.ndarray  #: (h - start, D) the chunk's actions that run now
    queued: np.ndarray | None  #: (d, D) async: the actions the next step starts with
    horizon: int  #: the horizon after the async clamp
    requested: int  #: the selector's horizon
    start: int  #: index of the first own action in the chunk (d for async, else 0)
    tail: np.ndarray | None = None  #: (H - h, D) async / rtc: the chunk after the horizon

    @property
    def clamped(self) -> bool:
        return self.horizon != self.requested


def clamp_horizon(horizon: int, *, size: int, delay: int, mode: str) -> int:
    """The horizon a step runs: ``horizon`` itself, except on an async timeline with a delay,
    where it is clamped to ``d + 1 <= h <= H - d`` (one new action at least, and d left for
    the next inference to overlap).

    >>> [clamp_horizon(h, size=16, delay=4, mode="async") for h in (1, 8, 16)]
    [5, 8, 12]
    >>> clamp_horizon(16, size=16, delay=4, mode="hold")
    16
    """
    if not delay or mode == "hold":
        return int(horizon)
    return min(max(int(horizon), delay + 1), size - delay)


def _clip(
    actions: np.ndarray, low: np.ndarray, high: np.ndarray, dtype: np.dtype | type
) -> np.ndarray:
    # Two ufuncs: np.clip's Python layer costs more than both on 16 x D values.
    return np.minimum(np.maximum(actions, low), high).astype(dtype, copy=False)


def plan_step(
    chunk: np.ndarray,
    horizon: int,
    *,
    delay: int,
    mode: str,
    pending: np.ndarray | None,
    hold: np.ndarray | None,
    low: np.ndarray,
    high: np.ndarray,
    dtype: np.dtype | type = np.float64,
) -> StepPlan:
    """The :class:`StepPlan` of executing ``chunk`` (H, D) with the selector's ``horizon``.

    ``pending`` is what the previous async step queued (``None`` at an episode's start);
    ``hold`` the (d, D) hold actions; ``low``/``high`` the action bounds.
    """
    if mode not in DELAY_MODES:
        raise ValueError(f"mode must be one of {DELAY_MODES}, got {mode!r}")
    size = len(chunk)
    requested = int(horizon)
    if not delay:
        return StepPlan(
            None, _clip(chunk[:requested], low, high, dtype), None, requested, requested, 0
        )
    if mode == "hold":
        own = _clip(chunk[:requested], low, high, dtype)
        return StepPlan(hold, own, None, requested, requested, 0)
    clamped = clamp_horizon(requested, size=size, delay=delay, mode=mode)
    lead = hold if pending is None else pending
    own = _clip(chunk[delay:clamped], low, high, dtype)
    tail = _clip(chunk[clamped:], low, high, dtype)
    return StepPlan(lead, own, tail[:delay], clamped, requested, delay, tail)
