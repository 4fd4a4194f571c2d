"""Null controls: rules that keep a method's horizons but throw away its timing.

:class:`Shuffled` (``shuffled[of=<method>]``) ignores the chunk and draws each horizon from
``<method>``'s empirical horizon distribution (its counts per horizon in the same regime and
task, ``horizons=``). If a method's gain over it is nil, the method's *timing* carried no
information: any rule with the same mix of horizons would do as well. Each draw is seeded by
the episode's reset seed and the decision's index alone (``SeedSequence([seed, decision,
0x5EED])``), so a control's episode i is paired with every method's episode i, two controls
draw the same uniform numbers (comonotone), and a rerun gives the same horizons.

>>> import numpy as np
>>> from geoaac_gym import ChunkPrediction
>>> control = Shuffled(of="geoaac", horizons="4:3/12:1")   # 4 three times, 12 once
>>> control.label
'shuffled[of=geoaac]'
>>> control.reset()
>>> [control.select(ChunkPrediction(np.zeros((16, 4)))).horizon for _ in range(6)]
[4, 4, 4, 4, 4, 12]
"""

from __future__ import annotations

import weakref
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.names import parse_selector_name
from geoaac_gym.types import ActionLayout, ChunkPrediction, Decision

__all__ = ["Shuffled", "format_horizon_counts", "parse_horizon_counts"]

#: Mixed into every draw's seed, so that a control's numbers differ from the policy noise's.
_SALT = 0x5EED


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

    Args:
        of: the label of the method whose horizons it draws (part of the label).
        horizons: that method's horizon counts, ``"h:count/..."`` or a mapping (not part of
            the label: within a regime the control of ``of`` is one rule). Sweeps and the
            study fill it per task from ``of``'s episodes in the same run directory.

    The episode's seed comes from the wrapper (``env.episode_seed``, see
    :meth:`~HorizonSelector.attach`); without one (a ``reset()`` with no seed, or no wrapper)
    the selector counts its own episodes from 0. Diagnostics: ``draw``, the uniform number.
    """

    name = "shuffled"
    keeps_state = True  # counts its decisions within the episode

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
        self._env: weakref.ref[Any] | None = None  # weak: no wrapper <-> selector cycle
        self._episodes = -1  # episodes started without a seed
        self._seed = 0
        self._decision = 0

    @property
    def label(self) -> str:
        """``shuffled[of=<method>]``, however it was named: the counts are not part of it."""
        return f"{self.name}[of={self.of}]"

    def attach(self, env: Any) -> None:
        self._env = weakref.ref(env)

    def reset(self) -> None:
        env = None if self._env is None else self._env()
        seed = None if env is None else getattr(env, "episode_seed", None)
        if seed is None:
            self._episodes += 1
            seed = self._episodes
        self._seed, self._decision = int(seed), 0

    def _select(self, pred: ChunkPrediction, layout: ActionLayout) -> Decision:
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
        sequence = np.random.SeedSequence([self._seed, self._decision, _SALT])
        draw = float(np.random.Generator(np.random.PCG64(sequence)).random())
        self._decision += 1
        index = min(int(np.searchsorted(self._cdf, draw, side="right")), len(self._values) - 1)
        return Decision(int(self._values[index]), {"draw": draw})

    def _repr_args(self) -> str:
        return f"of={self.of!r}, horizons={self.horizons!r}"
