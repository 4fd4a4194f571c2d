"""Null controls: rules that keep a method's horizons but throw away its timing
(``docs/method.md``, Controls).

>>> import numpy as np
>>> from geoaac_gym import ChunkPrediction
>>> from geoaac_gym.execution import DecisionStep
>>> control = Shuffled(of="geoaac", horizons="4:3/12:1")   # 4 three times, 12 once
>>> control.label, control.spec.kind.value, control.spec.control_of
('shuffled[of=geoaac]', 'control', 'geoaac')
>>> control.reset(seed=0)
>>> pred = ChunkPrediction(np.zeros((16, 4)))
>>> [control.select(pred, step=DecisionStep(decision=i)).horizon for i in range(6)]
[4, 4, 4, 4, 4, 12]
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from geoaac_gym.execution import DecisionStep
from geoaac_gym.seeding import decision_rng
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.methods import MethodKind, MethodSpec
from geoaac_gym.selectors.names import parse_selector_name
from geoaac_gym.types import ActionLayout, ChunkPrediction, Decision

__all__ = ["Shuffled", "format_horizon_counts", "parse_horizon_counts"]


def parse_horizon_counts(horizons: str | Mapping[int, int]) -> dict[int, int]:
    """``"4:3/12:1"`` (or ``{4: 3, 12: 1}``) -> ``{4: 3, 12: 1}``: horizons >= 1 with counts
    >= 0, at least one count > 0.

    >>> parse_horizon_counts("5:2/8:0/12:1")
    {5: 2, 8: 0, 12: 1}
    """
    try:
        if isinstance(horizons, str):
            pairs = [item.split(":") for item in horizons.split("/") if item.strip()]
            counts = {int(h): int(c) for h, c in pairs}
        else:
            counts = {int(h): int(c) for h, c in dict(horizons).items()}
    except (TypeError, ValueError):
        counts = {}
    if not counts or min(counts) < 1 or min(counts.values()) < 0 or sum(counts.values()) == 0:
        raise ValueError(
            f"horizons must be counts per horizon, 'h:count/h:count/...' (h >= 1, counts >= 0, "
            f"not all 0), got {horizons!r}"
        )
    return dict(sorted(counts.items()))


def format_horizon_counts(horizons: Iterable[int]) -> str:
    """The ``horizons=`` option of a sequence of observed horizons.

    >>> format_horizon_counts([5, 12, 5, 8])
    '5:2/8:1/12:1'
    """
    values, counts = np.unique(np.asarray(list(horizons), dtype=np.int64), return_counts=True)
    return "/".join(f"{h}:{c}" for h, c in zip(values.tolist(), counts.tolist(), strict=True))


class Shuffled(HorizonSelector):
    """The null control of method ``of``: horizons drawn from its distribution, at random times.

    It never reads the chunk. With ``u = decision_rng(seed, decision).random()``
    (:func:`~geoaac_gym.seeding.decision_rng`: the episode's seed and the decision's index
    alone), the horizon is the smallest h of ``horizons`` whose cumulative share exceeds u:
    the inverse CDF of the counts, so episodes are paired across methods and controls.

    Args:
        of: the label of the method whose horizons it draws (part of the label).
        horizons: that method's horizon counts, ``"h:count/..."`` or a mapping (not part of
            the label: within a regime the control of ``of`` is one rule). Sweeps and the
            study fill it per task from ``of``'s episodes in the same run directory.

    The seed is the one :meth:`reset` gets (without one, the selector's own episode count
    from 0); the decision's index is ``step.decision``. Diagnostics: ``draw``, u.
    """

    name = "shuffled"
    kind = MethodKind.CONTROL
    stateful = True  # the episode's seed

    def __init__(self, of: str, horizons: str | Mapping[int, int] | None = None) -> None:
        if not isinstance(of, str) or not of.strip():
            raise ValueError(
                f"of must be the label of a method (e.g. 'geoaac' or 'geoaac[alpha=16.0]'), "
                f"got {of!r}"
            )
        parse_selector_name(of)  # a label that does not parse (unmatched brackets) fails here
        self.of = of.strip()
        self.horizons = None if horizons is None else parse_horizon_counts(horizons)
        if self.horizons is not None:
            counts = np.array(list(self.horizons.values()), dtype=np.float64)
            self._values = np.array(list(self.horizons), dtype=np.int64)
            self._cdf = np.cumsum(counts) / counts.sum()
        self._episodes = -1  # episodes started without a seed
        self._seed = 0

    @classmethod
    def describe(cls, options: Mapping[str, Any]) -> MethodSpec:
        """``shuffled[of=<method>]``, however it was named: the counts are not part of it.
        Its family is its method's base name (:func:`~geoaac_gym.selectors.method_spec`
        refines it to the method's own family)."""
        of = str(options.get("of", "")).strip()
        spec = super().describe({"of": of})
        family = parse_selector_name(of)[0] if of else cls.name
        return dataclasses.replace(spec, family=family, control_of=of)

    def reset(self, seed: int | None = None) -> None:
        if seed is None:
            self._episodes += 1
            seed = self._episodes
        self._seed = int(seed)

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        if self.horizons is None:
            raise ValueError(
                f"shuffled[of={self.of}] has no horizon distribution: pass horizons='h:count/...' "
                f"(geoaac-gym sweep and study fill it from {self.of}'s episodes in the run)"
            )
        if self._values[-1] > pred.horizon:
            raise ValueError(
                f"shuffled[of={self.of}] draws horizons up to {int(self._values[-1])}, but the "
                f"chunk holds {pred.horizon} actions"
            )
        draw = float(decision_rng(self._seed, step.decision).random())
        index = min(int(np.searchsorted(self._cdf, draw, side="right")), len(self._values) - 1)
        return Decision(int(self._values[index]), {"draw": draw})

    def _repr_args(self) -> str:
        return f"of={self.of!r}, horizons={self.horizons!r}"
