"""Fixed-h: execute min(h, H) actions, every time."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from geoaac_gym.execution import DecisionStep
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.methods import MethodKind
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int

__all__ = ["Fixed"]


class Fixed(HorizonSelector):
    """Execute ``min(h, H)`` actions of every chunk (the usual ``n_action_steps``).

    >>> import numpy as np
    >>> from geoaac_gym import ChunkPrediction
    >>> Fixed(8).select(ChunkPrediction(np.zeros((16, 4)))).horizon
    8
    >>> Fixed(32).select(ChunkPrediction(np.zeros((16, 4)))).horizon
    16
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

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        return Decision(min(self.h, pred.horizon), {})

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        horizon = min(self.h, batch.horizon)
        return [Decision(horizon, {}) for _ in range(len(batch))]

    def _repr_args(self) -> str:
        return f"h={self.h}"
