"""What an evaluation returns: an :class:`EpisodeRecord` per episode and the run's
:class:`EvaluationResult`, with its summary.

>>> record = EpisodeRecord(episode=0, seed=5, success=True, episode_return=1.5, length=16,
...                        inferences=2, horizons=[8, 8], seconds=0.5)
>>> summary = EvaluationResult("metaworld/reach-v3", "fixed-8", [record]).summary()
>>> summary["success_rate"], summary["mean_horizon"], summary["env_steps_per_second"]
(1.0, 8.0, 32.0)
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from geoaac_gym.harness.stats import wilson_interval

__all__ = ["TIMING_FIELDS", "EpisodeRecord", "EvaluationResult"]

#: The fields of an :class:`EpisodeRecord` that are measured times, not functions of the
#: seeds: the only ones two runs of the same episode may disagree on.
TIMING_FIELDS = ("seconds", "policy_seconds")


@dataclasses.dataclass
class EpisodeRecord:
    """What happened in one episode."""

    episode: int
    seed: int
    success: bool
    episode_return: float
    length: int
    inferences: int
    horizons: list[int]
    seconds: float
    #: The selector's scalar diagnostics at every decision, e.g. GeoAAC's ``k50``,
    #: ``k_motion``, ``k_hat``; MS's ``k_ent``, ``k_move``; SA's ``N_f``, ``N_b`` (4 decimals).
    diagnostics: dict[str, list[float | int]] = dataclasses.field(default_factory=dict)
    #: The motion primitive at every decision (:mod:`geoaac_gym.harness.phases`); empty for tasks
    #: whose actions have no gripper or no translation (torque control).
    phases: list[str] = dataclasses.field(default_factory=list)
    #: Wall seconds of the policy's inference for this episode: each batched
    #: ``predict_batch`` call's time shared equally among the episodes in its batch.
    policy_seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """The record as a JSON-serialisable dict (a line of ``episodes.jsonl``)."""
        return dataclasses.asdict(self)


@dataclasses.dataclass
class EvaluationResult:
    """Per-episode records and their summary."""

    task: str
    selector: str
    records: list[EpisodeRecord]

    @property
    def success_rate(self) -> float:
        return float(np.mean([r.success for r in self.records])) if self.records else float("nan")

    def summary(self) -> dict[str, Any]:
        """Success (with its Wilson 95 % interval), means of return, length and horizon,
        inferences per episode and env steps per second (NaN where there are no records)."""
        n = len(self.records)
        successes = sum(r.success for r in self.records)
        horizons = [h for r in self.records for h in r.horizons]
        steps = sum(r.length for r in self.records)
        seconds = sum(r.seconds for r in self.records)
        return {
            "task": self.task,
            "selector": self.selector,
            "episodes": n,
            "successes": successes,
            "success_rate": successes / n if n else float("nan"),
            "success_ci95": list(wilson_interval(successes, n)),
            "mean_return": _mean([r.episode_return for r in self.records]),
            "mean_length": steps / n if n else float("nan"),
            "mean_horizon": _mean(horizons),
            "median_horizon": float(np.median(horizons)) if horizons else float("nan"),
            "inferences_per_episode": _mean([r.inferences for r in self.records]),
            "env_steps_per_second": steps / seconds if seconds > 0 else float("nan"),
        }


def _mean(values: list[Any]) -> float:
    return float(np.mean(values)) if values else float("nan")
