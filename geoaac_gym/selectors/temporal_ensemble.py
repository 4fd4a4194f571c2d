"""ACT's temporal ensembling (Zhao et al., RSS 2023, arXiv 2304.13705, Algorithm 2), in the
online form of LeRobot's ``ACTTemporalEnsembler``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.methods import MethodKind
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_number

__all__ = ["TemporalEnsemble"]


class TemporalEnsemble(HorizonSelector):
    """ACT's temporal ensembling: query the policy at every control step and execute, for
    each time, the weighted average of every prediction made for it.

    The action run at time t averages the predictions x_0 (oldest) … x_{n-1} (newest) of the
    chunks that cover t, with weights ``w_i = exp(-coeff · i)``: ``Σ w_i x_i / Σ w_i``. With
    ``coeff > 0`` the oldest prediction weighs most, ``0`` is the plain mean, ``coeff < 0``
    favours the newest. The average is kept online, one running mean and count per future
    time, as LeRobot updates it; every prediction counts, all-zero ones included. Each
    decision runs one action (``Decision.actions``, shape (1, D)). The running averages are
    per episode (:meth:`reset`) and per env (``stateful``).

    Latency: under ``delay_mode="hold"`` the ensemble is the one without latency. Under
    ``"async"`` (ours, not ACT's) the action at time t averages only the predictions made at
    least d steps before t: each decision runs horizon d + 1 and returns the ensembled
    actions d … 2d (the one that runs now and the d it queues). ``"rtc"`` with a delay is
    refused.

    Args:
        coeff: k in ``w_i = exp(-k · i)``, any finite number (ACT's value, 0.01, by default).

    Diagnostics: ``averaged``, how many predictions the decision's first action from its
    chunk (index 0; d under async) averages; ``shift``, the L2 distance between that action
    and the newest chunk's own action for the same time.

    Example (1-D actions, H = 3, k = ln 2: weights 1, ½, ¼):
        >>> import math
        >>> import numpy as np
        >>> from geoaac_gym import ActionLayout, ChunkPrediction
        >>> ensemble, layout = TemporalEnsemble(coeff=math.log(2)), ActionLayout(translation=(0,))
        >>> chunks = [[0.5, 10, 20], [1, 11, 21], [2, 12, 22]]
        >>> decisions = [ensemble.select(ChunkPrediction(np.array(c)[:, None]), layout)
        ...              for c in chunks]
        >>> [round(float(d.actions[0, 0]), 6) for d in decisions]   # a_2 = (20 + 11/2 + 2/4)/1.75
        [0.5, 7.0, 14.857143]
        >>> decisions[2].horizon, decisions[2].diagnostics["averaged"]
        (1, 3)
    """

    name = "temporal-ensemble"
    kind = MethodKind.ADAPTIVE
    stateful = True  # the running averages of the episode

    def __init__(self, coeff: float = 0.01) -> None:
        self.coeff = check_number(coeff, "coeff")
        self._mean: np.ndarray | None = None  # (H, D) running averages, index i = time q + i
        self._count: np.ndarray | None = None  # (H,) predictions each average holds
        self._weights: tuple[np.ndarray, np.ndarray] | None = None  # w, and Σ_{i<n} w_i by n

    def bind(self, context: ExecutionContext) -> None:
        """Refuse a timeline the rule is not defined on (``"rtc"`` with a delay) and a
        ``coeff`` whose weights overflow on the context's chunks."""
        if context.inference_delay and context.delay_mode not in ("hold", "async"):
            raise ValueError(
                f"{self.label} runs with delay_mode 'hold' or 'async' (or no delay), got "
                f"delay_mode={context.delay_mode!r} with inference_delay="
                f"{context.inference_delay}: temporal ensembling is not defined on guided "
                "generation"
            )
        self._weights_for(context.chunk_size)  # a coeff that overflows fails here
        super().bind(context)

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: forget every running average."""
        self._mean = self._count = None

    def _timeline(self) -> tuple[int, int]:
        """(start, horizon): the chunk's first executed index and the actions a decision
        runs; (0, 1) without a delay or under hold, (d, d + 1) under async."""
        context = self.context
        if context is None or not context.inference_delay or context.delay_mode == "hold":
            return 0, 1
        return context.inference_delay, context.inference_delay + 1

    def _weights_for(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """``w_i = exp(-coeff · i)`` for i < ``size`` and the totals ``Σ_{i<n} w_i`` for
        n = 0 … ``size``."""
        if self._weights is None or len(self._weights[0]) != size:
            with np.errstate(over="ignore"):
                weights = np.exp(-self.coeff * np.arange(size))
                totals = np.concatenate([[0.0], np.cumsum(weights)])
            if not np.isfinite(totals).all():
                raise ValueError(
                    f"coeff={self.coeff} overflows the weights exp(-coeff · i) of a chunk of "
                    f"{size} actions: take a coeff nearer 0"
                )
            self._weights = weights, totals
        return self._weights

    def _state(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The episode's running averages and counts (empty at its first decision)."""
        if self._mean is None or self._count is None:
            self._mean, self._count = np.zeros(shape), np.zeros(shape[0], dtype=np.int64)
        elif self._mean.shape != shape:
            raise ValueError(
                f"{self.label}: chunks of one episode must keep their shape (H, D) = "
                f"{self._mean.shape}, got {shape}"
            )
        return self._mean, self._count

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        start, horizon = self._timeline()
        used = horizon + start  # the run action(s) and the ones queued (async)
        chunk = pred.actions
        if used > len(chunk):
            raise ValueError(
                f"{self.label} under async latency d={start} needs chunks of at least "
                f"{used} actions, got {len(chunk)}"
            )
        weights, totals = self._weights_for(len(chunk))
        mean, count = self._state(chunk.shape)
        # LeRobot's update: E <- (E · Σ_{i<n} w_i + x · w_n) / Σ_{i<=n} w_i; an empty E (n = 0)
        # holds zeros, so it becomes x itself.
        n = count[start:]
        mean[start:] = (
            mean[start:] * totals[n][:, None] + chunk[start:] * weights[n][:, None]
        ) / totals[n + 1][:, None]
        count[start:] = n + 1
        actions = chunk[:used].copy()
        actions[start:] = mean[start:used]
        diagnostics = {
            "averaged": int(count[start]),
            "shift": float(np.linalg.norm(mean[start] - chunk[start])),
        }
        _advance(mean, count, horizon, start)
        return Decision(horizon, diagnostics, actions)

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        if len(batch) != 1:
            raise ValueError(
                f"{self.label} keeps one running average per env: decide each env through "
                f"its own wrapper's step, not {len(batch)} envs in one select_batch"
            )
        return [self._select(batch[0], layout, steps[0])]

    def _repr_args(self) -> str:
        return f"coeff={self.coeff}"


def _advance(mean: np.ndarray, count: np.ndarray, horizon: int, start: int) -> None:
    """Move the running averages, in place, on to the next decision's query time,
    ``horizon`` steps later; its first ``start`` times are already queued: dropped too."""
    mean[:-horizon], count[:-horizon] = mean[horizon:], count[horizon:]
    mean[-horizon:], count[-horizon:] = 0.0, 0
    mean[:start], count[:start] = 0.0, 0
