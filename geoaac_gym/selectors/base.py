"""The shape every horizon selector shares."""

from __future__ import annotations

import abc
import functools
import inspect
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision

__all__ = ["HorizonSelector", "as_batch", "constructor_parameters", "decisions", "format_options"]


def format_options(options: Mapping[str, Any]) -> str:
    """The ``[key=value,...]`` of a label, sorted by key; ``""`` without options.

    >>> format_options({"k_min": 2, "alpha": 1.5})
    '[alpha=1.5,k_min=2]'
    """
    if not options:
        return ""
    return "[" + ",".join(f"{key}={options[key]}" for key in sorted(options)) + "]"


@functools.cache
def _signature(cls: type) -> inspect.Signature:
    return inspect.signature(cls.__init__)


def constructor_parameters(cls: type) -> dict[str, inspect.Parameter]:
    """The parameters of ``cls.__init__`` without ``self``, by name (none without one)."""
    if cls.__init__ is object.__init__:
        return {}
    return dict(list(_signature(cls).parameters.items())[1:])


def _given_options(cls: type, args: tuple[Any, ...], kwargs: dict[str, Any]) -> dict[str, Any]:
    """The arguments a constructor call gave, by parameter name (``**kwargs`` spread out)."""
    try:
        bound = _signature(cls).bind(None, *args, **kwargs)
    except (TypeError, ValueError):  # __init__ raises the proper error
        return {}
    parameters = _signature(cls).parameters
    options: dict[str, Any] = {}
    for key, value in list(bound.arguments.items())[1:]:  # [0] is self
        kind = parameters[key].kind
        if kind is inspect.Parameter.VAR_KEYWORD:
            options.update(value)
        elif kind is not inspect.Parameter.VAR_POSITIONAL or value:
            options[key] = value
    return options


def _is_default(value: Any, default: Any) -> bool:
    if default is inspect.Parameter.empty:
        return False
    if isinstance(value, (list, tuple)) and isinstance(default, (list, tuple)):
        return len(value) == len(default) and all(map(_is_default, value, default))
    try:
        return bool(value == default)
    except (TypeError, ValueError):  # arrays and the like: shown
        return False


def as_batch(batch: ChunkBatch | Sequence[ChunkPrediction] | Mapping[str, Any]) -> ChunkBatch:
    """A :class:`ChunkBatch` from a batch, a list of predictions or a dict of stacked arrays."""
    if isinstance(batch, ChunkBatch):
        return batch
    if isinstance(batch, Mapping):
        return ChunkBatch.from_dict(batch)
    return ChunkBatch.from_predictions(list(batch))


def decisions(
    horizons: Sequence[int],
    diagnostics: Sequence[dict[str, Any]],
    actions: Sequence[Any] | None = None,
) -> list[Decision]:
    """One :class:`Decision` per env from a batched path that has already checked its
    horizons (Python ints in [1, H]): without the dataclass's ``__init__``, which would
    cost about a fifth of a vectorised selector's budget per env."""
    new = object.__new__
    out = []
    for i, (horizon, diag) in enumerate(zip(horizons, diagnostics, strict=True)):
        decision = new(Decision)
        fields = decision.__dict__
        fields["horizon"] = horizon
        fields["diagnostics"] = diag
        fields["actions"] = None if actions is None else actions[i]
        out.append(decision)
    return out


class HorizonSelector(abc.ABC):
    """Picks how many actions of a predicted chunk to execute before replanning.

    Writing one: subclass it, and

    * set :attr:`name`, the label of its runs in records and reports;
    * declare :attr:`required_fields`, the :class:`~geoaac_gym.types.ChunkPrediction`
      fields it reads besides ``actions`` (``"velocities"``, ``"samples"``, ``"attention"``):
      the wrapper's action space asks the policy for exactly these, and :meth:`select`
      refuses a prediction without them;
    * implement :meth:`_select` ``(pred, layout) -> Decision``: ``pred`` is a validated
      :class:`~geoaac_gym.types.ChunkPrediction` (float64 arrays: ``pred.actions`` (H, D),
      ``pred.velocities`` (T, H, D), ...), ``layout`` the env's
      :class:`~geoaac_gym.types.ActionLayout` (which dims are translation, rotation,
      gripper); return a :class:`~geoaac_gym.types.Decision`: the horizon, in
      ``[1, pred.horizon]``, and a dict of diagnostics (scalars are recorded per episode).

    Optional: :meth:`reset` to forget per-episode state, :meth:`_select_batch` for a
    vectorised path (it must give what :meth:`_select` gives one by one, bit for bit), and
    :attr:`keeps_state` = ``True`` when a decision depends on earlier decisions of the
    episode: such a selector is one instance per env, and callers never decide for several
    envs with one :meth:`select_batch` (its :meth:`_select_batch` should refuse). Constructor
    options are keyword arguments with defaults; the ones a call sets to another value are
    part of the :attr:`label` (``"halfway[fraction=0.25]"``), so that two configurations
    never share one.

    Example:
        >>> import numpy as np
        >>> from geoaac_gym import ChunkPrediction, Decision
        >>> class Halfway(HorizonSelector):
        ...     name = "halfway"
        ...     required_fields = ()  # reads pred.actions only
        ...
        ...     def __init__(self, fraction: float = 0.5):
        ...         self.fraction = fraction
        ...
        ...     def _select(self, pred, layout):
        ...         horizon = max(1, round(self.fraction * pred.horizon))
        ...         return Decision(horizon, {"fraction": self.fraction})
        >>> Halfway().select(ChunkPrediction(np.zeros((16, 4)))).horizon
        8
        >>> Halfway().label, Halfway(fraction=0.25).label
        ('halfway', 'halfway[fraction=0.25]')

    Saved in an importable module (``mypkg/rules.py``), it is a selector name everywhere one
    is taken: ``make_selector("mypkg.rules:Halfway[fraction=0.25]")``, ``geoaac_gym.make``,
    ``evaluate``, ``geoaac-gym eval/sweep/compare --selector 'mypkg.rules:Halfway[fraction=0.25]'``
    (see :func:`~geoaac_gym.selectors.make_selector`; installed packages can also declare it
    in the ``geoaac_gym.selectors`` entry-point group).
    """

    #: Short name used in reports and by :func:`~geoaac_gym.selectors.make_selector`.
    name: ClassVar[str] = "selector"
    #: Prediction fields, besides ``actions``, that must be present.
    required_fields: ClassVar[tuple[str, ...]] = ()
    #: Prediction fields that are used when present (defaults otherwise).
    optional_fields: ClassVar[tuple[str, ...]] = ()
    #: Constructor options the base label already shows (Fixed's ``h`` in ``"fixed-8"``),
    #: left out of the label's ``[...]``.
    base_label_options: ClassVar[tuple[str, ...]] = ()
    #: Stochastic chunks per decision the policy must draw (MS: N; others: none).
    samples_per_decision: int = 0
    #: ``True`` when a decision depends on earlier decisions of the episode (MS with
    #: ``executed_sample="backward"``) or on its own env (:meth:`attach`): one instance per
    #: env, and no batched decision across envs (an evaluation round then lets each env's own
    #: instance decide).
    keeps_state: bool = False

    #: The label's options as ``make_selector`` got them in a name, e.g.
    #: ``"[alpha=1.5,k_min=2]"``; ``""``: the constructor's options that are not defaults.
    options_suffix: str = ""

    def __new__(cls, *args: Any, **kwargs: Any) -> HorizonSelector:
        # The constructor's arguments, for the label (whatever __init__ stores them as).
        self = super().__new__(cls)
        self._constructor_options = _given_options(cls, args, kwargs)
        return self

    @property
    def label_options(self) -> dict[str, Any]:
        """The constructor's options that differ from their defaults, by key, less
        :attr:`base_label_options`.

        >>> from geoaac_gym.selectors import GeoAAC
        >>> GeoAAC(k_min=8, alpha=1.5, temporal_correction=False).label_options
        {'alpha': 1.5, 'k_min': 8}
        """
        given = getattr(self, "_constructor_options", {})
        parameters = _signature(type(self)).parameters
        options = {}
        for key in sorted(given):
            parameter = parameters.get(key)
            default = inspect.Parameter.empty if parameter is None else parameter.default
            if key not in self.base_label_options and not _is_default(given[key], default):
                options[key] = given[key]
        return options

    @property
    def label(self) -> str:
        """A name that identifies this configuration: ``"fixed-8"``, ``"geoaac"``,
        ``"geoaac[alpha=1.5,k_min=8]"``: the base label, then :attr:`options_suffix` if set
        (a name's options), else the :attr:`label_options` (``[key=value,...]``)."""
        suffix = self.options_suffix
        if not suffix:
            suffix = self.__dict__.get("_options_label")
            if suffix is None:  # the constructor's options do not change: once
                suffix = self.__dict__["_options_label"] = format_options(self.label_options)
        return self._base_label() + suffix

    def _base_label(self) -> str:
        return self.name

    def reset(self) -> None:  # noqa: B027 - optional hook, a no-op for stateless selectors
        """Forget any per-episode state (none by default)."""

    def attach(self, env: Any) -> None:  # noqa: B027 - optional hook
        """Called once by the :class:`~geoaac_gym.ChunkedExecutionWrapper` that takes this
        selector, with the wrapper itself, so that a rule may read how the chunk is executed
        (``env.inference_delay``, ``env.delay_mode``), the seed of the episode
        (``env.episode_seed``, set by each ``reset``) or, for a privileged reference, the
        simulator (``env.unwrapped``). Nothing by default."""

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
