"""PACE, phase-aware chunk execution (Nie et al.): cut a chunk at its first slow point.

The task's threshold δ is calibrated from its demonstrations
(:func:`~geoaac_gym.selectors.pace_calibration.pace_threshold`, ``geoaac-gym
pace-thresholds``). Two readings of a chunk (``mode``):

* ``"position"``, the published rule: the actions are absolute joint positions; arm b's speed
  at k is ``‖(a[k+1] − a[k])[J_b] · fps‖`` (k = 0..H−2), and a valley at k runs k actions.
* ``"delta"``, ours (not the paper's): the actions are end-effector deltas (MetaWorld,
  Fetch); the speed of action j is ``‖a[j][J_b] · fps‖`` (j = 0..H−1, no differencing), and
  a valley at j runs j actions.

>>> import numpy as np
>>> from geoaac_gym import ActionLayout, ChunkPrediction
>>> positions = np.cumsum([0, 1, 3, 4, 1, 2, 5, 5], dtype=float)[:, None]  # speeds 1, 3, 4, 1, ...
>>> pace = Pace(2.0, fps=1, min_distance=1, smoothing_window=1, polynomial_order=0, mode="position")
>>> decision = pace.select(ChunkPrediction(positions), ActionLayout(translation=()))
>>> decision.horizon, decision.diagnostics["contrast"], decision.diagnostics["mode"]
(3, 3.0, 'position')
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors.base import HorizonSelector, decisions
from geoaac_gym.selectors.methods import MethodKind
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_choice, check_int, check_number

__all__ = [
    "ALOHA_ARMS",
    "DEFAULT_FPS",
    "PACE_MODES",
    "THRESHOLDS_COMMAND",
    "Pace",
    "PaceChoice",
    "PaceConfig",
    "arm_speeds",
    "choose_horizon",
    "find_valleys",
    "format_arms",
    "pace_fps",
    "pace_mode",
    "parse_arms",
    "resolve_arms",
    "segment_contrast",
    "smooth_speed",
]

#: The official arms of RoboTwin's 14-D ALOHA layout: the joints of each arm, grippers left out.
ALOHA_ARMS = ((0, 6), (7, 13))
#: The readings of a chunk: absolute joint positions (the published rule), or deltas (ours).
PACE_MODES = ("position", "delta")
#: The official sampling rate, used where the env reports no control rate.
DEFAULT_FPS = 50.0
#: The command that calibrates a task's threshold from its demonstrations.
THRESHOLDS_COMMAND = "geoaac-gym pace-thresholds"

#: Arms as channel ranges ``((start, stop), ...)``, and as the channels each arm reads.
ArmRanges = tuple[tuple[int, int], ...]
ArmChannels = tuple[tuple[int, ...], ...]


@dataclasses.dataclass(frozen=True)
class PaceConfig:
    """How PACE turns a chunk into speeds and valleys (the official defaults).

    Args:
        fps: the sampling rate of the actions in Hz; every speed is multiplied by it.
        min_distance: the least distance, in samples, between two valleys.
        smoothing_window: the Savitzky-Golay window, a positive odd integer.
        polynomial_order: the Savitzky-Golay order, below the window.
    """

    fps: float = DEFAULT_FPS
    min_distance: int = 10
    smoothing_window: int = 11
    polynomial_order: int = 3

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "fps", check_number(self.fps, "fps", 0.0, strict=True))
        set_(self, "min_distance", check_int(self.min_distance, "min_distance", 1))
        window = check_int(self.smoothing_window, "smoothing_window", 1)
        if window % 2 != 1:
            raise ValueError(f"smoothing_window must be a positive odd integer, got {window}")
        set_(self, "smoothing_window", window)
        order = check_int(self.polynomial_order, "polynomial_order", 0, window - 1)
        set_(self, "polynomial_order", order)


# --- the signal ------------------------------------------------------------------------------


def parse_arms(arms: str | Sequence[Sequence[int]] | None) -> ArmRanges | None:
    """One ``(start, stop)`` channel range per arm (``0 <= start < stop``), from
    ``"0:6/7:13"`` or ``((0, 6), (7, 13))``; ``None`` (the default arms) stays ``None``.

    >>> parse_arms("0:6/7:13")
    ((0, 6), (7, 13))
    >>> parse_arms([(0, 3)])
    ((0, 3),)
    """
    if arms is None:
        return None
    try:
        items = arms.split("/") if isinstance(arms, str) else list(arms)
        ranges = tuple(_arm_range(item) for item in items)
    except (TypeError, ValueError):
        ranges = ()
    if not ranges or any(not 0 <= start < stop for start, stop in ranges):
        raise ValueError(
            "arms must be one (start, stop) channel range per arm with 0 <= start < stop, "
            f"written '0:6/7:13' or ((0, 6), (7, 13)), got {arms!r}"
        )
    return ranges


def _arm_range(item: Any) -> tuple[int, int]:
    if isinstance(item, str):
        start, stop = item.split(":")
        return int(start), int(stop)
    start, stop = item
    return operator.index(start), operator.index(stop)


def format_arms(arms: ArmRanges) -> str:
    """The ``arms=`` option of channel ranges: ``((0, 6), (7, 13))`` -> ``"0:6/7:13"``."""
    return "/".join(f"{start}:{stop}" for start, stop in arms)


def pace_mode(mode: str | None, layout: ActionLayout) -> str:
    """``mode``, or without one the env's reading: ``"delta"`` when its action layout has
    translation dims (MetaWorld, Fetch), else ``"position"``."""
    if mode is not None:
        return mode
    return "delta" if layout.translation else "position"


def resolve_arms(arms: ArmRanges | None, layout: ActionLayout, dim: int, mode: str) -> ArmChannels:
    """The channels each arm reads in a chunk of ``dim`` action channels.

    Given ``arms`` must lie inside the channels. The default: in delta mode one arm, the
    layout's translation dims; in position mode the official two arms of a 14-D ALOHA layout,
    otherwise one arm of every channel but the gripper.

    >>> resolve_arms(None, ActionLayout(gripper=3), 4, "delta")
    ((0, 1, 2),)
    >>> resolve_arms(None, ActionLayout(translation=(), gripper=7), 8, "position")
    ((0, 1, 2, 3, 4, 5, 6),)
    """
    if arms is not None:
        for start, stop in arms:
            if stop > dim:
                raise ValueError(
                    f"arms: the range {start}:{stop} lies outside the chunk's {dim} channels"
                )
        return tuple(tuple(range(start, stop)) for start, stop in arms)
    if mode == "delta":
        if not layout.translation:
            raise ValueError(
                "pace's delta mode reads the translation dims of the action layout, which has "
                "none: give arms=... or mode='position'"
            )
        return (layout.translation,)
    if dim == 14:
        return tuple(tuple(range(start, stop)) for start, stop in ALOHA_ARMS)
    channels = tuple(c for c in range(dim) if c != layout.gripper)
    if not channels:
        raise ValueError("pace's position mode found no joint channel: give arms=...")
    return (channels,)


def arm_speeds(actions: np.ndarray, arms: ArmChannels, fps: float, mode: str) -> list[np.ndarray]:
    """Each arm's speed over a (T, C) array: position mode ``‖Δa[k][J_b] · fps‖`` (T − 1
    values), delta mode ``‖a[j][J_b] · fps‖`` (T values); the input's dtype is kept."""
    if mode == "delta":
        return [np.linalg.norm(actions[:, list(arm)] * fps, axis=1) for arm in arms]
    return [np.linalg.norm(np.diff(actions[:, list(arm)], axis=0) * fps, axis=1) for arm in arms]


def smooth_speed(speed: np.ndarray, config: PaceConfig) -> np.ndarray:
    """Savitzky-Golay smoothing (scipy's defaults: ``mode="interp"``) with the largest odd
    window up to ``config.smoothing_window``; a copy unsmoothed where that window is below
    ``max(5, polynomial_order + 1)``."""
    from scipy.signal import savgol_filter  # here, not at import: scipy.signal is slow to load

    window = min(config.smoothing_window, (len(speed) - 1) // 2 * 2 + 1)
    if window < max(5, config.polynomial_order + 1):
        return speed.copy()
    return savgol_filter(speed, window, config.polynomial_order)


def find_valleys(smoothed: np.ndarray, min_distance: int) -> np.ndarray:
    """The strict local minima of ``smoothed`` (``find_peaks`` of its negative), at least
    ``min_distance`` apart (the deepest kept first); none on a profile shorter than that."""
    from scipy.signal import find_peaks

    if len(smoothed) < min_distance:
        return np.empty(0, dtype=int)
    return find_peaks(-smoothed, distance=min_distance)[0]


def segment_contrast(speed: np.ndarray, start: int, end: int) -> float:
    """``min(P − v[start], P − v[end])`` with ``P = max(v[start..end])``: how far the speed
    rises above both ends of the segment."""
    peak = float(np.max(speed[start : end + 1]))
    return min(peak - float(speed[start]), peak - float(speed[end]))


def pace_fps(fps: float, control_rate: float | None) -> float:
    """The rate PACE reads a chunk at: the env's control rate when it reports one, else
    ``fps``. An ``fps`` set apart from :data:`DEFAULT_FPS` that disagrees with the env's
    rate is an error: the threshold is calibrated at the env's rate."""
    if control_rate is None:
        return float(fps)
    if fps != DEFAULT_FPS and fps != control_rate:
        raise ValueError(
            f"pace: fps={fps} disagrees with the env's control rate {control_rate} Hz, at which "
            "its chunks are sampled and its threshold is calibrated; leave fps out"
        )
    return float(control_rate)


class PaceChoice(NamedTuple):
    """What one PACE decision found."""

    horizon: int  #: the actions to run
    arm: int  #: the arm whose valley set the horizon; -1: none (the whole allowed prefix)
    contrast: float  #: that valley's contrast (NaN without one)
    speeds: np.ndarray  #: (arms, L) the smoothed speeds


def choose_horizon(
    actions: np.ndarray,
    threshold: float,
    limit: int,
    config: PaceConfig,
    arms: ArmChannels,
    mode: str,
) -> PaceChoice:
    """The earliest accepted valley across arms, at most ``limit`` (>= 1), else ``limit``.

    An arm's valleys are walked in order: one beyond the current horizon ends the arm, the
    first whose contrast from the chunk's start reaches ``threshold`` lowers the horizon to
    its index and ends the arm. ``actions`` (H, C) float64 and the arms are already checked.
    """
    horizon, arm_found, contrast = limit, -1, math.nan
    smoothed_all = []
    for arm, speed in enumerate(arm_speeds(actions, arms, config.fps, mode)):
        smoothed = smooth_speed(speed, config)
        smoothed_all.append(smoothed)
        for valley in find_valleys(smoothed, config.min_distance).tolist():
            if valley > horizon:
                break
            score = segment_contrast(smoothed, 0, valley)
            if score >= threshold:
                if arm_found < 0 or valley < horizon:
                    arm_found, contrast = arm, score
                horizon = min(horizon, valley)
                break
    return PaceChoice(int(horizon), arm_found, contrast, np.stack(smoothed_all))


# --- the selector ----------------------------------------------------------------------------


class Pace(HorizonSelector):
    """PACE (Nie et al.): run the chunk up to its first slow point.

    Each arm's speed (the module's ``mode``) is smoothed (:func:`smooth_speed`) and its valleys
    found (:func:`find_valleys`); a valley k is accepted when ``segment_contrast(speed, 0, k)
    >= threshold``. The horizon is the earliest accepted valley over all arms, walking each
    arm's valleys in order until one is accepted or passes the current horizon; with none,
    ``min(max_horizon, H)``. No state is kept between decisions. Position mode is the
    published rule; delta mode is ours (the diagnostic ``mode`` says which ran).

    Args:
        threshold: δ, the task's contrast threshold in action units per second, calibrated
            from the task's demonstrations (``geoaac-gym pace-thresholds``); a decision
            without one is an error.
        fps: the rate of the actions where the env reports no control rate (default 50, the
            official rate); an env that reports one sets it, and another fps set here that
            disagrees with it is an error.
        min_distance, smoothing_window, polynomial_order: as :class:`PaceConfig`.
        max_horizon: the most actions to run; ``None``: the chunk's H.
        arms: one ``(start, stop)`` channel range per arm (``"0:6/7:13"``); ``None``: the
            translation dims in delta mode, the ALOHA arms of a 14-D chunk or every channel
            but the gripper in position mode.
        mode: ``"position"`` (absolute joint positions, speeds by finite differences),
            ``"delta"`` (speeds are norms of the deltas), or ``None``: delta when the env's
            action layout has translation dims, else position.

    Diagnostics: ``mode``, ``delta_mode`` (1 for delta), ``fps``, ``valley_arm`` (the arm
    whose valley set the horizon, -1 for none), ``contrast`` (its contrast, NaN for none) and
    ``speed`` ((arms, L), the smoothed speeds).

    Example:
        >>> import numpy as np
        >>> from geoaac_gym import ChunkPrediction
        >>> deltas = np.zeros((16, 4)); deltas[:, 0] = [1, 2, 3, 3, 2, 1, 0.2, 1, 2, 3, 3, 3, 2, 1, 1, 1]
        >>> decision = Pace(threshold=50.0).select(ChunkPrediction(deltas))
        >>> decision.horizon, decision.diagnostics["mode"], round(decision.diagnostics["contrast"], 1)
        (6, 'delta', 55.3)
        >>> Pace(threshold=60.0).select(ChunkPrediction(deltas)).horizon   # too shallow
        16
    """

    name = "pace"
    kind = MethodKind.ADAPTIVE  # a published rule, its delta mode included

    def __init__(
        self,
        threshold: float | None = None,
        fps: float = DEFAULT_FPS,
        min_distance: int = 10,
        smoothing_window: int = 11,
        polynomial_order: int = 3,
        max_horizon: int | None = None,
        arms: str | Sequence[Sequence[int]] | None = None,
        mode: str | None = None,
    ) -> None:
        if threshold is not None:
            threshold = check_number(threshold, "threshold", 0.0, strict=True)
        self.threshold = threshold
        #: The settings of the decisions: ``fps`` becomes the env's control rate at bind.
        self.config = PaceConfig(fps, min_distance, smoothing_window, polynomial_order)
        self.fps = self.config.fps
        self.max_horizon = None if max_horizon is None else check_int(max_horizon, "max_horizon", 1)
        self.arms = parse_arms(arms)
        self.mode = None if mode is None else check_choice(mode, "mode", PACE_MODES)

    @classmethod
    def _label_options(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        shown = dict(options)
        if shown.get("arms") is not None:  # one spelling in labels: "0:6/7:13"
            try:
                shown["arms"] = format_arms(parse_arms(shown["arms"]) or ())
            except ValueError:  # __init__ raises the proper error
                pass
        return shown

    def bind(self, context: ExecutionContext) -> None:
        fps = pace_fps(self.fps, context.control_rate)
        if self.context is not None and self.config.fps != fps:
            raise ValueError(
                f"{self.label} is bound to wrappers of envs at {self.config.fps} and {fps} Hz; "
                "give each wrapper its own selector"
            )
        super().bind(context)
        self.config = dataclasses.replace(self.config, fps=fps)

    def _setup(self, layout: ActionLayout, dim: int) -> tuple[float, str, ArmChannels]:
        """The threshold, mode and arms of a decision in ``layout`` on ``dim`` channels."""
        if self.threshold is None:
            raise ValueError(
                "pace needs the task's threshold, calibrated from its demonstrations: run "
                f"`{THRESHOLDS_COMMAND} --dataset DIR --out FILE` and give "
                "pace[threshold=<the task's threshold>]"
            )
        mode = pace_mode(self.mode, layout)
        return self.threshold, mode, resolve_arms(self.arms, layout, dim, mode)

    def _limit(self, horizon: int) -> int:
        return horizon if self.max_horizon is None else min(self.max_horizon, horizon)

    def _diagnostics(self, choice: PaceChoice, mode: str) -> dict[str, Any]:
        return {
            "mode": mode,
            "delta_mode": int(mode == "delta"),
            "fps": self.config.fps,
            "valley_arm": choice.arm,
            "contrast": choice.contrast,
            "speed": choice.speeds,
        }

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        threshold, mode, arms = self._setup(layout, pred.action_dim)
        limit = self._limit(pred.horizon)
        choice = choose_horizon(pred.actions, threshold, limit, self.config, arms, mode)
        return Decision(choice.horizon, self._diagnostics(choice, mode))

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        # The valleys are found row by row: _select's arithmetic on each row of the batch,
        # with the setup once and without a ChunkPrediction per row.
        threshold, mode, arms = self._setup(layout, batch.actions.shape[-1])
        limit = self._limit(batch.horizon)
        choices = [
            choose_horizon(actions, threshold, limit, self.config, arms, mode)
            for actions in batch.actions
        ]
        return decisions(
            [c.horizon for c in choices], [self._diagnostics(c, mode) for c in choices]
        )

    def _repr_args(self) -> str:
        arms = None if self.arms is None else format_arms(self.arms)
        return (
            f"threshold={self.threshold}, fps={self.config.fps}, "
            f"min_distance={self.config.min_distance}, "
            f"smoothing_window={self.config.smoothing_window}, "
            f"polynomial_order={self.config.polynomial_order}, max_horizon={self.max_horizon}, "
            f"arms={arms!r}, mode={self.mode!r}"
        )
