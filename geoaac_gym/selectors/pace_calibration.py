"""PACE's threshold, calibrated once per task from the task's demonstrations (the official rule).

For each demonstration of at least :data:`MIN_DEMONSTRATION_STEPS` steps: the unsmoothed speed
of each arm, computed as :class:`~geoaac_gym.selectors.pace.Pace` computes it; the more active
arm (the larger mean speed, the first on a tie); that arm's smoothed speed and its valleys;
and the contrast of each segment between consecutive boundaries ``[0, valley_1, ...,
valley_m, end]`` (how far the speed rises above both ends). The threshold is the 5th
percentile of the positive contrasts of all demonstrations together.

A demonstration is a (T, C) array of what the policy predicts: absolute joint positions in
position mode, the actions (end-effector deltas) in delta mode, in its own dtype.

>>> import numpy as np
>>> speed = 0.05 + np.sin(np.pi * np.arange(49) / 24) ** 2   # two motions, one slow point
>>> demo = np.zeros((50, 14)); demo[1:, 0] = np.cumsum(speed) / 50; demo[:, 7] = demo[:, 0] / 2
>>> calibration = pace_threshold([demo], mode="position")    # 50 Hz, the ALOHA arms
>>> round(calibration.threshold, 6), len(calibration.contrasts), calibration.arm_channels
(0.986894, 2, ((0, 1, 2, 3, 4, 5), (7, 8, 9, 10, 11, 12)))
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.selectors.pace import (
    PACE_MODES,
    THRESHOLDS_COMMAND,
    ArmChannels,
    PaceConfig,
    arm_speeds,
    find_valleys,
    pace_mode,
    parse_arms,
    resolve_arms,
    segment_contrast,
    smooth_speed,
)
from geoaac_gym.types import ActionLayout
from geoaac_gym.utils.validation import check_choice, check_number

__all__ = [
    "DEFAULT_PERCENTILE",
    "MIN_DEMONSTRATION_STEPS",
    "THRESHOLDS_FORMAT",
    "PaceCalibration",
    "load_pace_thresholds",
    "pace_threshold",
    "segment_contrasts",
    "thresholds_document",
]

#: Demonstrations shorter than this (in rows) are skipped.
MIN_DEMONSTRATION_STEPS = 20
#: The percentile of the pooled contrasts that is the threshold.
DEFAULT_PERCENTILE = 5.0
#: The ``format`` of a thresholds file (``geoaac-gym pace-thresholds --out FILE``).
THRESHOLDS_FORMAT = "geoaac-gym-pace-thresholds"
#: The percentiles of the pool a calibration reports besides the threshold.
_REPORTED = (5, 10, 25, 50, 75, 90)
_DELTA_NOTE = (
    "delta mode: speeds are the norms of the translation deltas, the project's own reading of "
    "PACE for delta actions, not the paper's"
)


@dataclasses.dataclass(frozen=True, eq=False)
class PaceCalibration:
    """One task's calibrated threshold and what it came from.

    Attributes:
        threshold: δ, the ``percentile`` of ``contrasts``.
        percentile: the percentile taken.
        contrasts: the pooled positive segment contrasts.
        demonstrations: the demonstrations analysed.
        skipped_short: those skipped for having fewer than :data:`MIN_DEMONSTRATION_STEPS` rows.
        config: the settings (fps included) the speeds were computed with.
        mode: ``"position"`` or ``"delta"`` (ours).
        arm_channels: the channels of each arm.
    """

    threshold: float
    percentile: float
    contrasts: np.ndarray
    demonstrations: int
    skipped_short: int
    config: PaceConfig
    mode: str
    arm_channels: ArmChannels

    def to_dict(self) -> dict[str, Any]:
        """The JSON entry of the task: the threshold, the settings, and the statistics of the
        pool under the official calibration files' names."""
        values = self.contrasts
        entry: dict[str, Any] = {
            "threshold": self.threshold,
            "percentile": self.percentile,
            "mode": self.mode,
            "arms": [list(arm) for arm in self.arm_channels],
            "selector": dataclasses.asdict(self.config),
            "num_episodes_analyzed": self.demonstrations,
            "num_episodes_skipped_short": self.skipped_short,
            "num_segments_analyzed": len(values),
            "peak_height_mean": float(np.mean(values)),
            "peak_height_std": float(np.std(values)),
            "peak_height_min": float(np.min(values)),
            "peak_height_max": float(np.max(values)),
            **{f"peak_height_p{p}": float(np.percentile(values, p)) for p in _REPORTED},
        }
        if self.mode == "delta":
            entry["note"] = _DELTA_NOTE
        return entry


def segment_contrasts(smoothed: np.ndarray, valleys: Iterable[int]) -> list[float]:
    """The positive contrasts of the segments between consecutive boundaries
    ``[0, *valleys, len(smoothed) - 1]``.

    >>> segment_contrasts(np.array([1.0, 3.0, 0.5, 2.0, 1.0]), [2])
    [2.0, 1.0]
    """
    boundaries = [0, *valleys, len(smoothed) - 1]
    out = []
    for start, end in zip(boundaries[:-1], boundaries[1:], strict=True):
        if end > start:
            contrast = segment_contrast(smoothed, int(start), int(end))
            if contrast > 0:
                out.append(contrast)
    return out


def _demonstration(states: Any, index: int) -> np.ndarray:
    array = np.asarray(states)
    if array.ndim != 2 or not np.issubdtype(array.dtype, np.number):
        raise ValueError(
            f"demonstration {index} must be a numeric (time, channels) array, got shape "
            f"{array.shape}"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"demonstration {index} must be finite")
    return array


def pace_threshold(
    demonstrations: Iterable[Any],
    *,
    config: PaceConfig | None = None,
    mode: str | None = None,
    arms: str | Sequence[Sequence[int]] | None = None,
    layout: ActionLayout | None = None,
    percentile: float = DEFAULT_PERCENTILE,
) -> PaceCalibration:
    """A task's threshold from its demonstrations, by the official percentile rule.

    Args:
        demonstrations: (T, C) arrays, one per demonstration: joint positions in position
            mode, the actions in delta mode.
        config: the settings the selector will run with (:class:`PaceConfig`; its ``fps``
            is the env's control rate); default the official ones.
        mode, arms, layout: as :class:`~geoaac_gym.selectors.pace.Pace` reads them (``mode``
            ``None``: delta when ``layout`` has translation dims; ``layout`` ``None``: the
            default :class:`~geoaac_gym.types.ActionLayout`, which has).
        percentile: the percentile of the pooled contrasts, in [0, 100].

    Raises:
        ValueError: a demonstration is not a finite 2-D array, the arms do not fit it, or no
            demonstration has a positive contrast.
    """
    config = PaceConfig() if config is None else config
    layout = ActionLayout() if layout is None else layout
    percentile = check_number(percentile, "percentile", 0.0, 100.0)
    if mode is not None:
        check_choice(mode, "mode", PACE_MODES)
    mode = pace_mode(mode, layout)
    ranges = parse_arms(arms)
    pool: list[float] = []
    analysed = skipped = 0
    channels: ArmChannels = ()
    for index, states in enumerate(demonstrations):
        array = _demonstration(states, index)
        channels = resolve_arms(ranges, layout, array.shape[1], mode)
        if len(array) < MIN_DEMONSTRATION_STEPS:
            skipped += 1
            continue
        speeds = arm_speeds(array, channels, config.fps, mode)
        active = speeds[int(np.argmax([np.mean(speed) for speed in speeds]))]
        smoothed = smooth_speed(active, config)
        pool.extend(segment_contrasts(smoothed, find_valleys(smoothed, config.min_distance)))
        analysed += 1
    if not pool:
        raise ValueError(
            f"the demonstrations have no positive segment contrast ({analysed} analysed, "
            f"{skipped} shorter than {MIN_DEMONSTRATION_STEPS} steps skipped): no threshold"
        )
    values = np.asarray(pool)
    return PaceCalibration(
        threshold=float(np.percentile(values, percentile)),
        percentile=percentile,
        contrasts=values,
        demonstrations=analysed,
        skipped_short=skipped,
        config=config,
        mode=mode,
        arm_channels=channels,
    )


def thresholds_document(
    calibrations: Mapping[str, PaceCalibration],
    *,
    source: str,
    command: Sequence[str],
    source_command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The JSON of a thresholds file: each task's calibration (:meth:`PaceCalibration.to_dict`),
    with the demonstrations' ``source``, the command that collected them (``source_command``,
    when known) and the ``command`` that wrote the file."""
    return {
        "format": THRESHOLDS_FORMAT,
        "format_version": 1,
        "source": source,
        "source_command": None if source_command is None else list(source_command),
        "command": list(command),
        "tasks": {task: calibration.to_dict() for task, calibration in calibrations.items()},
    }


def load_pace_thresholds(path: str | os.PathLike) -> dict[str, float]:
    """Each task's threshold in a thresholds file, by task name: give the task's to
    ``pace[threshold=...]``."""
    try:
        document = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read the PACE thresholds file {path}: {exc}") from None
    if not isinstance(document, dict) or document.get("format") != THRESHOLDS_FORMAT:
        raise ValueError(
            f"{path} is not a PACE thresholds file (format {THRESHOLDS_FORMAT!r}); write one "
            f"with {THRESHOLDS_COMMAND}"
        )
    return {task: float(entry["threshold"]) for task, entry in document["tasks"].items()}
