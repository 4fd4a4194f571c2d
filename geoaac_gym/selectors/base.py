"""The shape every horizon selector shares."""

from __future__ import annotations

import abc
import dataclasses
import functools
import inspect
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym

from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors.methods import MethodKind, MethodSpec
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision

if TYPE_CHECKING:
    from geoaac_gym.tasks import Latency

__all__ = [
    "HorizonSelector",
    "PrivilegedSelector",
    "as_batch",
    "constructor_parameters",
    "decisions",
    "format_options",
    "shown_options",
]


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
    return inspect.signature(_init_of(cls))


def _init_of(cls: type) -> Any:
    """``cls.__init__``, read from the class (the one its instances run)."""
    return getattr(cls, "__init__")  # noqa: B009 - mypy refuses cls.__init__ on a type


def constructor_parameters(cls: type) -> dict[str, inspect.Parameter]:
    """The parameters of ``cls.__init__`` without ``self``, by name (none without one)."""
    if _init_of(cls) is object.__init__:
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


def shown_options(cls: type, options: Mapping[str, Any]) -> dict[str, Any]:
    """The ``options`` of a constructor call of ``cls`` that differ from its defaults.

    >>> from geoaac_gym.selectors import GeoAAC
    >>> shown_options(GeoAAC, {"k_min": 4, "alpha": 1.5})
    {'alpha': 1.5}
    """
    parameters = _signature(cls).parameters
    shown = {}
    for key in sorted(options):
        parameter = parameters.get(key)
        default = inspect.Parameter.empty if parameter is None else parameter.default
        if not _is_default(options[key], default):
            shown[key] = options[key]
    return shown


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
    horizons (Python ints in [1, H]), built without the dataclass's validating ``__init__``."""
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
    """Picks how many actions of a predicted chunk to execute before replanning (and, if it
    wants, which actions: :attr:`Decision.actions`).

    Writing one: subclass it, and

    * set :attr:`name`, the base of the label of its runs in records and reports, and
      :attr:`kind` (:class:`~geoaac_gym.selectors.methods.MethodKind`: a user's rule is
      ``ADAPTIVE`` by default);
    * declare :attr:`required_fields`, the :class:`~geoaac_gym.types.ChunkPrediction`
      fields it reads besides ``actions`` (``"velocities"``, ``"samples"``, ``"attention"``):
      the wrapper's action space asks the policy for exactly these, and :meth:`select`
      refuses a prediction without them;
    * implement :meth:`_select` ``(pred, layout, step) -> Decision``: ``pred`` a validated
      :class:`~geoaac_gym.types.ChunkPrediction` (float64 arrays), ``layout`` the env's
      :class:`~geoaac_gym.types.ActionLayout`, ``step`` the wrapper's
      :class:`~geoaac_gym.execution.DecisionStep`; return a
      :class:`~geoaac_gym.types.Decision`: the horizon, in ``[1, pred.horizon]``, and a dict
      of diagnostics (scalars are recorded per episode).

    Optional: :meth:`bind` to check or keep the wrapper's
    :class:`~geoaac_gym.execution.ExecutionContext` (stored as :attr:`context`),
    :meth:`reset` ``(seed)`` to start an episode, :meth:`_select_batch` for a vectorised path
    (it must give what :meth:`_select` gives one by one, bit for bit), and :attr:`stateful` =
    ``True`` when a decision depends on state kept between decisions of an episode: such a
    selector is one instance per env, and callers never decide for several envs with one
    :meth:`select_batch` (its :meth:`_select_batch` should refuse), and :meth:`same_rule_as`
    for a variant that is another rule under some latency. Constructor options are
    keyword arguments with defaults; the ones a call sets to another value are part of the
    :attr:`label` (``"halfway[fraction=0.25]"``), so that two configurations never share one.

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
        ...     def _select(self, pred, layout, step):
        ...         horizon = max(1, round(self.fraction * pred.horizon))
        ...         return Decision(horizon, {"fraction": self.fraction})
        >>> Halfway().select(ChunkPrediction(np.zeros((16, 4)))).horizon
        8
        >>> Halfway().label, Halfway(fraction=0.25).label
        ('halfway', 'halfway[fraction=0.25]')
        >>> Halfway(fraction=0.25).spec.kind
        <MethodKind.ADAPTIVE: 'adaptive'>

    Saved in an importable module (``mypkg/rules.py``), ``"mypkg.rules:Halfway[fraction=0.25]"``
    is a selector name wherever one is taken (:func:`~geoaac_gym.selectors.make_selector`).
    """

    #: The base of the label, and the name :func:`~geoaac_gym.selectors.make_selector` takes.
    name: ClassVar[str] = "selector"
    #: What kind of rule this is (reports group and test methods by it).
    kind: ClassVar[MethodKind] = MethodKind.ADAPTIVE
    #: The rule it is a configuration or variant of; ``None``: its own :attr:`name`.
    family: ClassVar[str | None] = None
    #: Prediction fields, besides ``actions``, that must be present (an instance may narrow
    #: it: a learned rule without geometry reads no velocities).
    required_fields: tuple[str, ...] = ()
    #: Prediction fields that are used when present (defaults otherwise).
    optional_fields: ClassVar[tuple[str, ...]] = ()
    #: Constructor options the base label already shows (Fixed's ``h`` in ``"fixed-8"``),
    #: left out of the label's ``[...]``.
    base_label_options: ClassVar[tuple[str, ...]] = ()
    #: Policy inferences per decision.
    inferences_per_decision: ClassVar[int] = 1
    #: ``True`` when a decision depends on state kept between the decisions of an episode
    #: (set at :meth:`reset`): one instance per env, and no batched decision across envs.
    stateful: ClassVar[bool] = False

    #: The wrapper's :class:`~geoaac_gym.execution.ExecutionContext` once :meth:`bind` ran.
    context: ExecutionContext | None = None
    #: The arguments of the constructor call, by parameter name (set by ``__new__``).
    _constructor_options: dict[str, Any]

    def __new__(cls, *args: Any, **kwargs: Any) -> HorizonSelector:
        # The constructor's arguments, for the label (whatever __init__ stores them as).
        self = super().__new__(cls)
        self._constructor_options = _given_options(cls, args, kwargs)
        return self

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        _adapt_old_hooks(cls)

    # --- identity -------------------------------------------------------------------------

    @classmethod
    def describe(cls, options: Mapping[str, Any]) -> MethodSpec:
        """The :class:`~geoaac_gym.selectors.methods.MethodSpec` of this class configured
        with the label's ``options`` (the constructor options a name or call sets, presets
        included), without building it.

        >>> from geoaac_gym.selectors import GeoAAC
        >>> GeoAAC.describe({"temporal_correction": False, "k_min": 2}).label
        'geoaac-uncorrected[k_min=2]'
        """
        shown = cls._label_options(options)
        rest = {k: v for k, v in shown.items() if k not in cls.base_label_options}
        return MethodSpec(
            label=cls._base_label(shown) + format_options(rest),
            base=cls.name,
            options=MethodSpec.sorted_options(shown),
            kind=cls.kind,
            family=cls.family or cls.name,
            samples_per_decision=cls._samples(shown),
            inferences_per_decision=cls.inferences_per_decision,
        )

    @classmethod
    def _label_options(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        """The options the label and the spec show (all of them by default)."""
        return dict(options)

    @classmethod
    def _base_label(cls, options: Mapping[str, Any]) -> str:
        """The label before its ``[...]``: :attr:`name` by default."""
        return cls.name

    @classmethod
    def _samples(cls, options: Mapping[str, Any]) -> int:
        """Stochastic chunks per decision the policy must draw with these options (MS: N);
        none by default. Override it in a strategy that reads ``samples``."""
        return 0

    @property
    def samples_per_decision(self) -> int:
        """Stochastic chunks per decision the policy must draw (:attr:`spec`'s)."""
        return self.spec.samples_per_decision

    @samples_per_decision.setter
    def samples_per_decision(self, value: int) -> None:
        warnings.warn(
            "setting samples_per_decision on a selector is deprecated: override the "
            "classmethod _samples(options)",
            DeprecationWarning,
            stacklevel=2,
        )
        self.__dict__["_spec"] = dataclasses.replace(self.spec, samples_per_decision=int(value))

    @property
    def label_options(self) -> dict[str, Any]:
        """The constructor's options that differ from their defaults, by key, less
        :attr:`base_label_options`.

        >>> from geoaac_gym.selectors import GeoAAC
        >>> GeoAAC(k_min=8, alpha=1.5, temporal_correction=False).label_options
        {'alpha': 1.5, 'k_min': 8}
        """
        shown = shown_options(type(self), getattr(self, "_constructor_options", {}))
        return {k: v for k, v in shown.items() if k not in self.base_label_options}

    @property
    def spec(self) -> MethodSpec:
        """This configuration as a :class:`~geoaac_gym.selectors.methods.MethodSpec`: the
        one :func:`~geoaac_gym.selectors.make_selector` parsed, or, for an instance built
        directly, its constructor's options that are not defaults."""
        spec = self.__dict__.get("_spec")
        if spec is None:  # the constructor's options do not change: once
            options = shown_options(type(self), getattr(self, "_constructor_options", {}))
            spec = self.__dict__["_spec"] = type(self).describe(options)
        return spec

    @property
    def label(self) -> str:
        """A name that identifies this configuration: ``"fixed-8"``, ``"geoaac"``,
        ``"geoaac[alpha=1.5,k_min=8]"`` (:attr:`spec`'s label)."""
        return self.spec.label

    @classmethod
    def from_spec(cls, spec: MethodSpec, arguments: Mapping[str, Any]) -> HorizonSelector:
        """An instance built with ``arguments`` whose identity is ``spec`` (what
        :func:`~geoaac_gym.selectors.make_selector` returns)."""
        selector = cls(**arguments)
        selector.__dict__["_spec"] = spec
        return selector

    # --- execution ------------------------------------------------------------------------

    def bind(self, context: ExecutionContext) -> None:
        """Take the wrapper's execution context (once per wrapper; stored as :attr:`context`).

        A stateful selector serves one env: binding it to a second wrapper is an error.
        Override to check the context (call ``super().bind(context)``)."""
        if self.stateful and self.context is not None and self.context is not context:
            raise ValueError(
                f"{self.label} keeps per-episode state for one env: give each "
                "ChunkedExecutionWrapper its own selector (a name or a factory, not one instance)"
            )
        self.context = context

    def same_rule_as(self, latency: Latency | None) -> str | None:
        """The label of another rule that decides exactly as this configuration, chunk for
        chunk, when its chunks run under ``latency`` (a task's ``@delay-<d>``/``@async-<d>``;
        ``None``: no latency); ``None`` when there is none (the default). A sweep that runs
        both runs that rule once."""
        return None

    def reset(self, seed: int | None = None) -> None:  # noqa: B027 - optional hook
        """Start an episode: ``seed`` is the env's reset seed (``None`` without one).
        Forgets any per-episode state (none by default)."""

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

    def select(
        self,
        pred: ChunkPrediction,
        layout: ActionLayout | None = None,
        step: DecisionStep | None = None,
    ) -> Decision:
        """The horizon for one prediction; ``1 <= horizon <= pred.horizon``. ``step``: what
        the wrapper knows of the episode so far (a first decision without one)."""
        if not isinstance(pred, ChunkPrediction):
            pred = ChunkPrediction.from_dict(pred)
        layout = ActionLayout() if layout is None else layout
        layout.check(pred.action_dim)
        self.check(pred)
        decision = self._select(pred, layout, _FIRST if step is None else step)
        if not 1 <= decision.horizon <= pred.horizon:  # a bug in the selector, never the caller's
            raise AssertionError(
                f"{self.label} chose {decision.horizon} outside [1, {pred.horizon}]"
            )
        return decision

    def select_batch(
        self,
        batch: ChunkBatch | Sequence[ChunkPrediction] | Mapping[str, Any],
        layout: ActionLayout | None = None,
        steps: Sequence[DecisionStep] | None = None,
    ) -> list[Decision]:
        """The horizons for B predictions at once (e.g. one per sub-env of a vector env),
        ``steps`` being each env's :class:`~geoaac_gym.execution.DecisionStep` (first
        decisions without them).

        Gives exactly what :meth:`select` gives one by one.
        """
        batch = as_batch(batch)
        layout = ActionLayout() if layout is None else layout
        layout.check(batch.actions.shape[-1])
        self.check(batch)
        if steps is None:
            steps = [_FIRST] * len(batch)
        elif len(steps) != len(batch):
            raise ValueError(
                f"steps must have one DecisionStep per row ({len(batch)}), got {len(steps)}"
            )
        return self._select_batch(batch, layout, steps)

    @abc.abstractmethod
    def _select(
        self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep
    ) -> Decision: ...

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        return [self._select(batch[i], layout, steps[i]) for i in range(len(batch))]

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._repr_args()})"

    def _repr_args(self) -> str:
        return ""


#: The step of a decision made without a wrapper: the first of an episode.
_FIRST = DecisionStep()


#: The hooks of selectors written before the execution context, by name: the positional
#: parameters the old form took, and what the warning tells the author to write.
_OLD_HOOKS = {
    "_select": (2, "_select(pred, layout) is deprecated: take a third argument, step"),
    "_select_batch": (
        2,
        "_select_batch(batch, layout) is deprecated: take a third argument, steps",
    ),
    "reset": (0, "reset() is deprecated: take seed=None (the episode's reset seed)"),
}


def _deprecated(cls: type, message: str) -> None:
    warnings.warn(f"{cls.__name__}.{message}", DeprecationWarning, stacklevel=5)


def _adapt_old_hooks(cls: type) -> None:
    """Accept the deprecated hooks (``samples_per_decision = N``, ``keeps_state``,
    ``_select(pred, layout)``, ``_select_batch(batch, layout)``, ``reset()``), each with a
    :class:`DeprecationWarning`."""
    samples = cls.__dict__.get("samples_per_decision")
    if isinstance(samples, int):
        _deprecated(
            cls,
            f"samples_per_decision = {samples} is deprecated: override the classmethod _samples",
        )
        delattr(cls, "samples_per_decision")
        setattr(cls, "_samples", classmethod(lambda c, options: samples))  # noqa: B010 - a hook
    if "keeps_state" in cls.__dict__:
        _deprecated(cls, "keeps_state is deprecated: declare stateful = True")
        cls.stateful = bool(cls.__dict__["keeps_state"])  # type: ignore[attr-defined]
    for name, (count, message) in _OLD_HOOKS.items():
        hook = cls.__dict__.get(name)
        if hook is not None and _positional_count(hook) == count:
            _deprecated(cls, message)
            setattr(cls, name, _dropping_last_argument(hook))


def _dropping_last_argument(hook: Callable[..., Any]) -> Callable[..., Any]:
    """``hook`` called without the argument the new form adds (``step``, ``steps``, ``seed``)."""

    count = _positional_count(hook)

    @functools.wraps(hook)
    def adapted(self: Any, *args: Any, **kwargs: Any) -> Any:
        return hook(self, *args[:count])  # drops step / steps / seed

    return adapted


def _positional_count(function: Any) -> int:
    """Parameters of ``function`` besides ``self``; -1 with ``*args``."""
    parameters = list(inspect.signature(function).parameters.values())[1:]
    if any(p.kind is inspect.Parameter.VAR_POSITIONAL for p in parameters):
        return -1
    return len(parameters)


class PrivilegedSelector(HorizonSelector):
    """A reference that reads the simulator: the one way a strategy sees more than the chunk.

    The wrapper calls :meth:`probe` once with its inner env and, before every decision,
    calls what it returned; the reading arrives as ``step.privileged``. The selector holds
    neither the env nor the probe (the wrapper does), and is stateful: one instance per env.
    """

    kind = MethodKind.PRIVILEGED
    stateful = True

    @abc.abstractmethod
    def probe(self, env: gym.Env) -> Callable[[], Any]:
        """A function of no arguments that reads what this reference needs from ``env``;
        raise a :class:`ValueError` for an env without it."""
