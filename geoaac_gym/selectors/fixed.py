"""Fixed-h: execute h actions of every chunk."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.methods import MethodKind
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int

__all__ = ["Fixed"]


class Fixed(HorizonSelector):
    """Execute ``h`` actions of every chunk (the usual ``n_action_steps``).

    A wrapper whose chunks hold fewer than ``h`` actions refuses it (:meth:`bind`): its runs
    would execute H and be labelled ``fixed-<h>``. Outside a wrapper a shorter chunk is run
    whole (``min(h, H)``).

    >>> import numpy as np
    >>> from geoaac_gym import ChunkPrediction
    >>> Fixed(8).select(ChunkPrediction(np.zeros((16, 4)))).horizon
    8
    >>> Fixed(20).bind(ExecutionContext(chunk_size=16))
    Traceback (most recent call last):
    ...
    ValueError: fixed-20 executes h = 20 actions of each chunk, but these chunks hold H = 16: write fixed-16 (the whole chunk) or a shorter fixed-<h>
    """

    name = "fixed"
    kind = MethodKind.FIXED
    base_label_options = ("h",)  # "fixed-8"

    def __init__(self, h: int = 8) -> None:
        self.h = check_int(h, "h", low=1)

    @classmethod
    def _label_options(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        return {"h": 8, **options}

    @classmethod
    def _base_label(cls, options: Mapping[str, Any]) -> str:
        return f"fixed-{options['h']}"

    def bind(self, context: ExecutionContext) -> None:
        if self.h > context.chunk_size:
            raise ValueError(
                f"{self.label} executes h = {self.h} actions of each chunk, but these chunks "
                f"hold H = {context.chunk_size}: write fixed-{context.chunk_size} (the whole "
                "chunk) or a shorter fixed-<h>"
            )
        super().bind(context)

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        return Decision(min(self.h, pred.horizon), {})

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        horizon = min(self.h, batch.horizon)
        return [Decision(horizon, {}) for _ in range(len(batch))]

    def _repr_args(self) -> str:
        return f"h={self.h}"
