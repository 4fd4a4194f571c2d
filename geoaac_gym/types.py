"""The data that flows from a policy to a horizon selector to the environment.

* :class:`ChunkPrediction` — one flow-matching generation: the chunk to execute and, as the
  selector needs them, the velocity trace, the flow times, extra samples and attention.
* :class:`ChunkBatch` — the same fields with a leading batch axis, for vector envs.
* :class:`ActionLayout` — which action dims are translation, rotation and gripper.
* :class:`Decision` — the horizon a selector chose and the quantities it computed on the way.
* :class:`ActionPrefix` — what the previous chunk still runs while the next one is generated
  (real-time chunking's guidance target).

Every array is validated once, on construction, so that selectors can trust their inputs:
a wrong shape or a NaN raises a :class:`ValueError` that names the field, the expected shape
and the received one. Torch tensors (any device, with or without grad) are accepted and
converted to float64 NumPy arrays without importing torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "ActionLayout",
    "ActionPrefix",
    "ChunkBatch",
    "ChunkPrediction",
    "Decision",
    "PREDICTION_FIELDS",
]

#: The field names of a prediction, in the order of the dict form.
PREDICTION_FIELDS = ("actions", "velocities", "times", "samples", "attention", "noise")


_FIELD_SET = frozenset(PREDICTION_FIELDS)


def _fields_of(data: Mapping[str, Any]) -> dict[str, Any]:
    """The prediction fields of a dict, ``None`` where absent; unknown keys are an error."""
    if not isinstance(data, Mapping):
        raise ValueError(f"expected a mapping of prediction fields, got {type(data).__name__}")
    if not _FIELD_SET.issuperset(data):
        unknown = sorted(set(data) - _FIELD_SET)
        raise ValueError(
            f"unknown prediction field(s) {unknown}; expected a subset of {list(PREDICTION_FIELDS)}"
        )
    return {k: data.get(k) for k in PREDICTION_FIELDS}


def _to_array(value: Any, name: str) -> np.ndarray:
    """Convert ``value`` (array-like or torch tensor) to a float64 array, naming ``name`` on failure."""
    if type(value) is np.ndarray and value.dtype.kind == "f":  # the hot path: one call per step
        return np.asarray(value, dtype=np.float64)
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # a torch tensor; no torch import
        value = value.detach().cpu()
        try:
            value = value.numpy()
        except TypeError:  # a dtype NumPy lacks (bfloat16, the usual VLA dtype): widen first
            value = value.double().numpy()
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{name} must be a numeric array, got {type(value).__name__}: {exc}"
        ) from exc
    return array


def _check_finite(array: np.ndarray, name: str) -> None:
    if not np.isfinite(array).all():
        bad = np.argwhere(~np.isfinite(array))[0]
        raise ValueError(
            f"{name} must be finite, but {name}[{', '.join(map(str, bad))}] = {array[tuple(bad)]}"
        )


def _shape_str(shape: Sequence[Any]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def _checked_field(
    value: Any,
    name: str,
    lead: tuple[str, ...],
    lead_shape: tuple[int, ...],
    symbolic: tuple[Any, ...],
    concrete: tuple[int | None, ...],
) -> np.ndarray:
    """One optional field as a finite float64 array of shape ``lead_shape + concrete``."""
    array = _to_array(value, name)
    expected = (*lead_shape, *concrete)
    ok = array.ndim == len(expected) and all(
        e is None or e == a for e, a in zip(expected, array.shape, strict=False)
    )
    if not ok:
        shown = (*lead, *symbolic)
        known = ", ".join(
            f"{s}={c}" for s, c in zip(shown, expected, strict=False) if c is not None
        )
        raise ValueError(
            f"{name} must have shape {_shape_str(shown)} ({known}), got {_shape_str(array.shape)}"
        )
    if 0 in array.shape[len(lead) :]:
        raise ValueError(f"{name} must not be empty, got shape {_shape_str(array.shape)}")
    _check_finite(array, name)
    return array


def _validate_fields(fields: dict[str, Any], lead: tuple[str, ...]) -> dict[str, np.ndarray | None]:
    """Validate prediction fields that carry the leading axes named in ``lead``.

    ``lead`` is ``()`` for one prediction and ``("B",)`` for a batch. Returns float64 arrays.
    """
    nlead = len(lead)
    out: dict[str, np.ndarray | None] = dict.fromkeys(PREDICTION_FIELDS)
    if fields.get("actions") is None:
        raise ValueError("actions is required: an array of shape " + _shape_str((*lead, "H", "D")))
    actions = _to_array(fields["actions"], "actions")
    if actions.ndim != nlead + 2:
        raise ValueError(
            f"actions must have shape {_shape_str((*lead, 'H', 'D'))}, got {_shape_str(actions.shape)}"
        )
    lead_shape = actions.shape[:nlead]
    horizon, dim = actions.shape[nlead:]
    if horizon < 1 or dim < 1:
        raise ValueError(
            f"actions must have H >= 1 and D >= 1, got shape {_shape_str(actions.shape)}"
        )
    _check_finite(actions, "actions")
    out["actions"] = actions

    def check(name: str, symbolic: tuple[Any, ...], concrete: tuple[int | None, ...]) -> None:
        if fields.get(name) is not None:
            out[name] = _checked_field(fields[name], name, lead, lead_shape, symbolic, concrete)

    check("velocities", ("T", "H", "D"), (None, horizon, dim))
    steps = None if out["velocities"] is None else out["velocities"].shape[nlead]
    check("times", ("T",), (steps,))
    if out["times"] is not None:
        if out["velocities"] is None:
            raise ValueError("times were given without velocities; times label the velocity trace")
        dtau = np.diff(out["times"], axis=-1)
        if dtau.size and not (np.all(dtau > 0, axis=-1) | np.all(dtau < 0, axis=-1)).all():
            raise ValueError(
                f"times must be strictly increasing (GR00T: 0 -> 1) or strictly decreasing "
                f"(openpi/LeRobot: 1 -> 0), got {out['times'].tolist()}"
            )
    check("samples", ("N", "H", "D"), (None, horizon, dim))
    check("attention", ("H", "H"), (horizon, horizon))
    check("noise", ("H", "D"), (horizon, dim))
    if out["noise"] is not None and out["velocities"] is None:
        raise ValueError("noise was given without velocities; noise is where the trace starts")
    if out["attention"] is not None and (out["attention"] < 0).any():
        raise ValueError("attention must be non-negative (post-softmax weights)")
    return out


class _Fields:
    """What a prediction and a batch share: reading a field that must be set."""

    def require(self, name: str) -> np.ndarray:
        """The field ``name`` (a strategy's ``required_fields`` made sure it is set).

        Raises:
            ValueError: the field is not set.
        """
        value = getattr(self, name)
        if value is None:
            raise ValueError(f"this {type(self).__name__} has no {name}")
        return value


@dataclasses.dataclass(frozen=True, eq=False)
class ChunkPrediction(_Fields):
    """One flow-matching generation for one observation.

    Args:
        actions: (H, D) the chunk that will be executed.
        velocities: (T, H, D) the velocity at each integration step, in evaluation order
            (index 0 is the first, noisiest evaluation).
        times: (T,) the flow time of each evaluation, ascending (GR00T) or descending
            (openpi/LeRobot); ``None`` means ``t / T``. Only ``|Δτ|`` is ever used.
        samples: (N, H, D) stochastic chunks for the same observation (for MS).
        attention: (H, H) post-softmax action-to-action self-attention (for SA).
        noise: (H, D) the point the integration started from, in the units of ``actions``
            (to check the trace: :func:`geoaac_gym.policies.reintegrate`). No selector reads it.

    Example:
        >>> import numpy as np
        >>> pred = ChunkPrediction(np.zeros((16, 4)), velocities=np.ones((8, 16, 4)))
        >>> pred.horizon, pred.action_dim, pred.denoising_steps
        (16, 4, 8)
        >>> ChunkPrediction(np.zeros((16, 4)), velocities=np.ones((8, 15, 4)))
        Traceback (most recent call last):
        ...
        ValueError: velocities must have shape (T, H, D) (H=16, D=4), got (8, 15, 4)
    """

    actions: np.ndarray
    velocities: np.ndarray | None = None
    times: np.ndarray | None = None
    samples: np.ndarray | None = None
    attention: np.ndarray | None = None
    noise: np.ndarray | None = None

    def __post_init__(self) -> None:
        checked = _validate_fields({f: getattr(self, f) for f in PREDICTION_FIELDS}, ())
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @property
    def horizon(self) -> int:
        """H, the number of actions in the chunk."""
        return self.actions.shape[0]

    @property
    def action_dim(self) -> int:
        """D, the action dimension."""
        return self.actions.shape[1]

    @property
    def denoising_steps(self) -> int | None:
        """T, the number of recorded integration steps (``None`` without a trace)."""
        return None if self.velocities is None else self.velocities.shape[0]

    @property
    def num_samples(self) -> int | None:
        """N, the number of stochastic samples (``None`` without samples)."""
        return None if self.samples is None else self.samples.shape[0]

    def flow_times(self) -> np.ndarray:
        """The flow times of the trace: ``times`` if given, else ``t / T`` (the spec's default)."""
        if self.velocities is None:
            raise ValueError("this prediction has no velocity trace, hence no flow times")
        if self.times is not None:
            return self.times
        steps = self.velocities.shape[0]
        return np.arange(steps, dtype=np.float64) / steps

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ChunkPrediction:
        """Build from ``{"actions": ..., "velocities": ..., ...}`` (e.g. a Gymnasium Dict action).

        Unknown keys raise a :class:`ValueError`; missing optional keys are ``None``.
        """
        return cls(**_fields_of(data))

    def to_dict(self, dtype: Any = None) -> dict[str, np.ndarray]:
        """The fields that are set, as a dict (cast to ``dtype`` if given, e.g. ``np.float32``)."""
        out = {}
        for name in PREDICTION_FIELDS:
            value = getattr(self, name)
            if value is not None:
                out[name] = value if dtype is None else value.astype(dtype)
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class ChunkBatch(_Fields):
    """B predictions stacked on a leading axis: actions (B, H, D), velocities (B, T, H, D), ...

    ``times`` may be (T,) shared by the batch or (B, T). Indexing gives a :class:`ChunkPrediction`.

    Example:
        >>> import numpy as np
        >>> batch = ChunkBatch(np.zeros((3, 16, 4)), velocities=np.ones((3, 8, 16, 4)))
        >>> len(batch), batch[0].horizon
        (3, 16)
    """

    actions: np.ndarray
    velocities: np.ndarray | None = None
    times: np.ndarray | None = None
    samples: np.ndarray | None = None
    attention: np.ndarray | None = None
    noise: np.ndarray | None = None

    def __post_init__(self) -> None:
        fields = {f: getattr(self, f) for f in PREDICTION_FIELDS}
        times = fields["times"]
        if times is not None and np.ndim(times) == 1 and np.ndim(fields["actions"]) == 3:
            # A schedule shared by the whole batch: broadcast it once here.
            fields["times"] = np.broadcast_to(
                _to_array(times, "times"), (np.shape(fields["actions"])[0], np.shape(times)[0])
            )
        checked = _validate_fields(fields, ("B",))
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return self.actions.shape[0]

    def __getitem__(self, index: int) -> ChunkPrediction:
        rows: dict[str, Any] = {
            f: None if (v := getattr(self, f)) is None else v[index] for f in PREDICTION_FIELDS
        }
        return ChunkPrediction(**rows)

    @property
    def horizon(self) -> int:
        return self.actions.shape[1]

    def flow_times(self) -> np.ndarray:
        """(B, T) flow times: ``times`` if given, else ``t / T``."""
        if self.velocities is None:
            raise ValueError("this batch has no velocity trace, hence no flow times")
        if self.times is not None:
            return self.times
        batch, steps = self.velocities.shape[:2]
        return np.broadcast_to(np.arange(steps, dtype=np.float64) / steps, (batch, steps))

    @classmethod
    def from_predictions(cls, predictions: Sequence[ChunkPrediction]) -> ChunkBatch:
        """Stack predictions that share H, D, T and N."""
        if len(predictions) == 0:
            raise ValueError("predictions must hold at least one ChunkPrediction, got none")
        fields = {}
        for name in PREDICTION_FIELDS:
            values = [getattr(p, name) for p in predictions]
            present = [v is not None for v in values]
            if any(present) and not all(present):
                raise ValueError(f"{name} is set on some predictions but not on others")
            if all(present):
                try:
                    fields[name] = np.stack(values)
                except ValueError as exc:
                    shapes = sorted({v.shape for v in values})
                    raise ValueError(f"{name} differs in shape across the batch: {shapes}") from exc
        return cls(**fields)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ChunkBatch:
        """Build from a dict of stacked arrays, e.g. a vector env's batched Dict action."""
        return cls(**_fields_of(data))


def _index_tuple(value: Any, name: str) -> tuple[int, ...]:
    try:
        indices = tuple(int(i) for i in value)
    except TypeError as exc:
        raise ValueError(f"{name} must be a sequence of action indices, got {value!r}") from exc
    if any(i != j for i, j in zip(indices, value, strict=True)) or any(i < 0 for i in indices):
        raise ValueError(f"{name} must hold non-negative integer indices, got {value!r}")
    if len(set(indices)) != len(indices):
        raise ValueError(f"{name} has repeated indices: {value!r}")
    return indices


@dataclasses.dataclass(frozen=True)
class ActionLayout:
    """Which action dims mean what, for the motion terms of GeoAAC and MS.

    Args:
        translation: indices of translational delta dims (may be empty).
        rotation: indices of axis-angle rotational delta dims: none or exactly three.
        gripper: index of the gripper dim, or ``None``. The gripper never counts as motion.
        low, high: (D,) action bounds, for MS's normalisation; infinite entries are left as is.

    Example:
        >>> layout = ActionLayout(translation=(0, 1, 2), gripper=3)   # MetaWorld / Fetch
        >>> layout.check(4)
        >>> ActionLayout(rotation=(3, 4))
        Traceback (most recent call last):
        ...
        ValueError: rotation must hold 0 or 3 axis-angle indices, got (3, 4)
    """

    translation: tuple[int, ...] = (0, 1, 2)
    rotation: tuple[int, ...] = ()
    gripper: int | None = None
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    _max_index: int = dataclasses.field(default=-1, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "translation", _index_tuple(self.translation, "translation"))
        set_(self, "rotation", _index_tuple(self.rotation, "rotation"))
        if len(self.rotation) not in (0, 3):
            raise ValueError(f"rotation must hold 0 or 3 axis-angle indices, got {self.rotation}")
        if self.gripper is not None:
            if int(self.gripper) != self.gripper or self.gripper < 0:
                raise ValueError(
                    f"gripper must be a non-negative index or None, got {self.gripper!r}"
                )
            set_(self, "gripper", int(self.gripper))
        used = (
            list(self.translation)
            + list(self.rotation)
            + ([self.gripper] if self.gripper is not None else [])
        )
        if len(set(used)) != len(used):
            raise ValueError(
                f"translation {self.translation}, rotation {self.rotation} and gripper {self.gripper} "
                "must not share indices"
            )
        set_(self, "_max_index", max(used, default=-1))  # checked on every decision: cache it
        for name in ("low", "high"):
            value = getattr(self, name)
            if value is not None:
                array = _to_array(value, name)
                if array.ndim != 1:
                    raise ValueError(f"{name} must have shape (D,), got {_shape_str(array.shape)}")
                if np.isnan(array).any():
                    raise ValueError(f"{name} must not contain NaN")
                array.setflags(write=False)
                set_(self, name, array)
        if (self.low is None) != (self.high is None):
            raise ValueError("low and high must be given together")
        if self.low is not None and self.high is not None:
            if self.low.shape != self.high.shape:
                raise ValueError(f"low {self.low.shape} and high {self.high.shape} differ in shape")
            if (self.low >= self.high).any():
                raise ValueError(
                    f"low must be below high in every dim, got low={self.low}, high={self.high}"
                )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ActionLayout):
            return NotImplemented
        same_bounds = all(
            (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in ((self.low, other.low), (self.high, other.high))
        )
        return (self.translation, self.rotation, self.gripper) == (
            other.translation,
            other.rotation,
            other.gripper,
        ) and same_bounds

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        """``(low, high)``, or ``None`` for a layout without bounds."""
        if self.low is None or self.high is None:
            return None
        return self.low, self.high

    @property
    def max_index(self) -> int:
        """The largest action index the layout names (-1 if none)."""
        return self._max_index

    def check(self, action_dim: int) -> None:
        """Raise a :class:`ValueError` unless this layout fits actions of dimension ``action_dim``."""
        if self.max_index >= action_dim:
            raise ValueError(
                f"layout index {self.max_index} is out of range for actions with D={action_dim} "
                f"(translation={self.translation}, rotation={self.rotation}, gripper={self.gripper})"
            )
        if self.low is not None and self.low.shape != (action_dim,):
            raise ValueError(f"layout bounds must have shape ({action_dim},), got {self.low.shape}")

    def with_bounds(self, low: Any, high: Any) -> ActionLayout:
        """This layout with the given action bounds (e.g. from a Box action space)."""
        return dataclasses.replace(self, low=low, high=high)

    @classmethod
    def for_box(cls, space: Any) -> ActionLayout:
        """The default layout for a Box action space of shape (D,).

        The first ``min(3, D)`` dims are translation, there is no rotation and no gripper, and
        the bounds are the space's. Pass an explicit layout for anything else (the env
        integrations in :mod:`geoaac_gym.envs` give one per task).
        """
        shape = getattr(space, "shape", None)
        if shape is None or len(shape) != 1:
            raise ValueError(f"expected a Box action space of shape (D,), got {space}")
        return cls(translation=tuple(range(min(3, shape[0]))), low=space.low, high=space.high)


@dataclasses.dataclass(frozen=True)
class Decision:
    """A selector's answer: run ``horizon`` actions; ``diagnostics`` shows why.

    ``actions`` is set only when the selector also chose *which* chunk to execute
    (MS with ``executed_sample="mean"``); ``None`` means the prediction's own ``actions``.
    """

    horizon: int
    diagnostics: dict[str, Any] = dataclasses.field(default_factory=dict)
    actions: np.ndarray | None = None

    def __post_init__(self) -> None:
        horizon = self.horizon
        if type(horizon) is int and horizon >= 1:  # the common case, cheaply
            return
        try:
            valid = not isinstance(horizon, bool) and int(horizon) == horizon and horizon >= 1
        except (TypeError, ValueError):
            valid = False
        if not valid:
            raise ValueError(f"horizon must be an integer >= 1, got {horizon!r}")
        object.__setattr__(self, "horizon", int(horizon))


@dataclasses.dataclass(frozen=True, eq=False)
class ActionPrefix:
    """What the previous chunk still runs when the next generation starts: real-time
    chunking's prefix (:mod:`geoaac_gym.guidance`).

    Args:
        actions: (L, D), in env units, the previous chunk's actions from the decision boundary
            on, aligned with the new chunk's indices 0 … L−1.
        committed: d, how many of them run while the new chunk is computed, whatever it says.

    A wrapper with ``delay_mode="rtc"`` offers it as :attr:`ChunkedExecutionWrapper.prefix`; a
    guided policy takes it as ``predict(..., prefix=...)``.

    >>> ActionPrefix(np.zeros((5, 4)), committed=2).actions.shape
    (5, 4)
    >>> ActionPrefix(np.zeros((1, 4)), committed=2)
    Traceback (most recent call last):
    ...
    ValueError: committed must be an integer in [0, 1] (the prefix's length), got 2
    """

    actions: np.ndarray
    committed: int

    def __post_init__(self) -> None:
        actions = _to_array(self.actions, "prefix actions")
        if actions.ndim != 2 or actions.shape[1] < 1:
            raise ValueError(
                f"prefix actions must have shape (L, D), got {_shape_str(actions.shape)}"
            )
        _check_finite(actions, "prefix actions")
        committed = self.committed
        if (
            isinstance(committed, bool)
            or not isinstance(committed, (int, np.integer))
            or not 0 <= committed <= len(actions)
        ):
            raise ValueError(
                f"committed must be an integer in [0, {len(actions)}] (the prefix's length), "
                f"got {committed!r}"
            )
        object.__setattr__(self, "actions", actions)
        object.__setattr__(self, "committed", int(committed))
