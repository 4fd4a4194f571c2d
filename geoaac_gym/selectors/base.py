"""The shape every horizon selector shares."""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision

__all__ = ["HorizonSelector", "as_batch"]


def as_batch(batch: ChunkBatch | Sequence[ChunkPrediction] | Mapping[str, Any]) -> ChunkBatch:
    """A :class:`ChunkBatch` from a batch, a list of predictions or a dict of stacked arrays."""
    if isinstance(batch, ChunkBatch):
        return batch
    if isinstance(batch, Mapping):
        return ChunkBatch.from_dict(batch)
    return ChunkBatch.from_predictions(list(batch))


class HorizonSelector(abc.ABC):
    """Picks how many actions of a predicted chunk to execute before replanning.

    Subclasses set :attr:`name`, declare :attr:`required_fields` (the
    :class:`~geoaac_gym.types.ChunkPrediction` fields they read besides ``actions``) and
    implement :meth:`_select`. They may override :meth:`_select_batch` with a vectorised path.
    """

    #: Short name used in reports and by :func:`~geoaac_gym.selectors.make_selector`.
    name: ClassVar[str] = "selector"
    #: Prediction fields, besides ``actions``, that must be present.
    required_fields: ClassVar[tuple[str, ...]] = ()
    #: Prediction fields that are used when present (defaults otherwise).
    optional_fields: ClassVar[tuple[str, ...]] = ()
    #: Stochastic chunks per decision the policy must draw (MS: N; others: none).
    samples_per_decision: int = 0

    #: Options given in the name, e.g. ``"[alpha=1.5,k_min=2]"`` (set by ``make_selector``).
    options_suffix: str = ""

    @property
    def label(self) -> str:
        """A name that identifies this configuration, e.g. ``"fixed-8"``, ``"ms[move_threshold=2]"``."""
        return self._base_label() + self.options_suffix

    def _base_label(self) -> str:
        return self.name

    def reset(self) -> None:  # noqa: B027 - optional hook, a no-op for stateless selectors
        """Forget any per-episode state (none by default)."""

    def check(self, pred: ChunkPrediction | ChunkBatch) -> None:
        """Raise a :class:`ValueError` naming what is missing for this selector."""
        missing = [f for f in self.required_fields if getattr(pred, f) is None]
        if missing:
            raise ValueError(
                f"{type(self).__name__} needs ChunkPrediction field(s) {missing}, which this "
                f"prediction does not have: {self._missing_hint(missing)}"
            )

    def _missing_hint(self, missing: list[str]) -> str:
        return "pass them when building the ChunkPrediction"

    def select(self, pred: ChunkPrediction, layout: ActionLayout | None = None) -> Decision:
        """The horizon for one prediction; ``1 <= horizon <= pred.horizon``."""
        if not isinstance(pred, ChunkPrediction):
            pred = ChunkPrediction.from_dict(pred)
        layout = ActionLayout() if layout is None else layout
        layout.check(pred.action_dim)
        self.check(pred)
        decision = self._select(pred, layout)
        if not 1 <= decision.horizon <= pred.horizon:  # a bug in the selector, never the caller's
            raise AssertionError(
                f"{self.label} chose {decision.horizon} outside [1, {pred.horizon}]"
            )
        return decision

    def select_batch(
        self,
        batch: ChunkBatch | Sequence[ChunkPrediction] | Mapping[str, Any],
        layout: ActionLayout | None = None,
    ) -> list[Decision]:
        """The horizons for B predictions at once (e.g. one per sub-env of a vector env).

        Gives exactly what :meth:`select` gives one by one.
        """
        batch = as_batch(batch)
        layout = ActionLayout() if layout is None else layout
        layout.check(batch.actions.shape[-1])
        self.check(batch)
        return self._select_batch(batch, layout)

    @abc.abstractmethod
    def _select(self, pred: ChunkPrediction, layout: ActionLayout) -> Decision: ...

    def _select_batch(self, batch: ChunkBatch, layout: ActionLayout) -> list[Decision]:
        return [self._select(batch[i], layout) for i in range(len(batch))]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._repr_args()})"

    def _repr_args(self) -> str:
        return ""
