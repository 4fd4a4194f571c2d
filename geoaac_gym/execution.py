"""What a strategy may know about how its chunks are executed: typed values, never the env.

A :class:`~geoaac_gym.ChunkedExecutionWrapper` gives its strategy an
:class:`ExecutionContext` once (:meth:`~geoaac_gym.selectors.HorizonSelector.bind`), the
episode's seed at every ``reset(seed=...)``, and with every decision a :class:`DecisionStep`:
the facts the wrapper owns about the episode so far.

>>> import numpy as np
>>> from geoaac_gym.types import ActionLayout
>>> context = ExecutionContext(chunk_size=16, layout=ActionLayout(), inference_delay=4,
...                            delay_mode="async")
>>> context.execution_start, context.env_steps(8), context.env_steps(16)
(4, 8, 12)
>>> DecisionStep(decision=2, env_steps=24).tail is None
True
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from geoaac_gym.planner import DELAY_MODES, clamp_horizon
from geoaac_gym.types import ActionLayout

__all__ = ["DecisionStep", "ExecutionContext"]


@dataclasses.dataclass(frozen=True)
class ExecutionContext:
    """How a wrapper executes chunks: fixed for the wrapper's lifetime.

    Args:
        chunk_size: H, the actions per predicted chunk.
        layout: the env's :class:`~geoaac_gym.types.ActionLayout` (bounds included).
        inference_delay: d, control steps one inference takes (0: none).
        delay_mode: ``"hold"``, ``"async"`` or ``"rtc"`` (see the wrapper).
        max_episode_steps: the env's episode limit in control steps, ``None`` if it has none.
        control_rate: control steps per second, ``None`` if the env does not say.
    """

    chunk_size: int
    layout: ActionLayout = dataclasses.field(default_factory=ActionLayout)
    inference_delay: int = 0
    delay_mode: str = "hold"
    max_episode_steps: int | None = None
    control_rate: float | None = None

    def __post_init__(self) -> None:
        if self.delay_mode not in DELAY_MODES:
            raise ValueError(
                f"delay_mode must be one of {list(DELAY_MODES)}, got {self.delay_mode!r}"
            )

    @property
    def execution_start(self) -> int:
        """The index of a chunk's first executed action: d under async timelines, else 0."""
        return self.inference_delay if self.delay_mode != "hold" else 0

    def env_steps(self, horizon: int) -> int:
        """The control steps a decision of ``horizon`` runs when the episode goes on: h
        without delay, d + h holding still, the async clamp ``min(max(h, d + 1), H - d)``
        otherwise (the d queued actions, then h - d new ones)."""
        delay, mode = self.inference_delay, self.delay_mode
        if mode == "hold":
            return delay + int(horizon)
        return clamp_horizon(horizon, size=self.chunk_size, delay=delay, mode=mode)


@dataclasses.dataclass(frozen=True, eq=False)
class DecisionStep:
    """What the wrapper knows at one decision of an episode.

    Args:
        decision: the decision's index in the episode (0 for the first chunk).
        env_steps: control steps the episode has run so far.
        tail: (L, D) the previous chunk's actions from its executed horizon on, as the strategy
            returned them (unclipped), aligned with the new chunk's indices; ``None`` at the
            episode's first decision.
        privileged: what a privileged strategy's probe read from the simulator for this
            decision (:class:`~geoaac_gym.selectors.PrivilegedSelector`); ``None`` otherwise.
    """

    decision: int = 0
    env_steps: int = 0
    tail: np.ndarray | None = None
    privileged: Any = None
