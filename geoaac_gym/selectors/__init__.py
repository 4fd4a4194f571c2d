"""Horizon selectors: each decides how many actions of a predicted chunk to execute.

One file per selector, all of the same shape (:class:`HorizonSelector`): :class:`Fixed`,
:class:`GeoAAC` (the paper), :class:`MultiSample` (MS), :class:`SelfAttention` (SA),
:class:`Pace`, :class:`TemporalEnsemble` (ACT); :class:`GeoAACLatency` and
:class:`GeoAACScaled` (variants of ours); :class:`Shuffled` (the null control) and
:class:`LearnedHorizon` (a rule trained with ``geoaac-gym train-horizon``). The privileged
``phase-reference`` lives in :mod:`geoaac_gym.envs.task_phase`, registered as an entry point.
``docs/method.md`` states every rule.

>>> make_selector("fixed-8")
Fixed(h=8)
>>> make_selector("geoaac-uncorrected").label
'geoaac-uncorrected'

Constructor options can be part of the name, so that a sweep or a command line can name a
tuned configuration: ``"<name>[key=value,...]"``.

>>> make_selector("geoaac[k_min=2, alpha=1.5]")
GeoAAC(k_min=2, alpha=1.5, temporal_correction=True, motion_bound=True, eps=1e-08)
>>> make_selector("geoaac[k_min=2, alpha=1.5]").label
'geoaac[alpha=1.5,k_min=2]'
>>> GeoAAC(k_min=2, alpha=1.5).label   # an instance: the options that are not defaults
'geoaac[alpha=1.5,k_min=2]'

Your own selector (a :class:`HorizonSelector` subclass) is named ``"package.module:Class"``
(with options: ``"mypkg.rules:Halfway[fraction=0.25]"``), or by the name an installed
package gives it in the ``geoaac_gym.selectors`` entry-point group::

    # pyproject.toml of the package that holds the selector
    [project.entry-points."geoaac_gym.selectors"]
    halfway = "mypkg.rules:Halfway"
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.metadata
import inspect
from pathlib import Path
from typing import Any

from geoaac_gym.selectors.base import (
    HorizonSelector,
    PrivilegedSelector,
    constructor_parameters,
    shown_options,
)
from geoaac_gym.selectors.controls import Shuffled
from geoaac_gym.selectors.fixed import Fixed
from geoaac_gym.selectors.geoaac import GeoAAC, GeoAACLatency, GeoAACScaled
from geoaac_gym.selectors.learned import LearnedHorizon
from geoaac_gym.selectors.methods import MethodKind, MethodSpec
from geoaac_gym.selectors.multisample import MultiSample
from geoaac_gym.selectors.names import fixed_horizon, parse_selector_name
from geoaac_gym.selectors.pace import Pace
from geoaac_gym.selectors.self_attention import SelfAttention
from geoaac_gym.selectors.temporal_ensemble import TemporalEnsemble

__all__ = [
    "ENTRY_POINT_GROUP",
    "SELECTOR_NAMES",
    "Fixed",
    "GeoAAC",
    "GeoAACLatency",
    "GeoAACScaled",
    "HorizonSelector",
    "LearnedHorizon",
    "MethodKind",
    "MethodSpec",
    "MultiSample",
    "Pace",
    "PrivilegedSelector",
    "SelfAttention",
    "Shuffled",
    "TemporalEnsemble",
    "describe_label",
    "make_selector",
    "method_spec",
    "parse_selector_name",
    "plugin_selectors",
]

#: Names :func:`make_selector` understands ("fixed-<h>" for any h >= 1), besides
#: ``"package.module:Class"`` and the installed plugins (:func:`plugin_selectors`).
SELECTOR_NAMES = (
    "fixed-<h>",
    "geoaac",
    "geoaac-uncorrected",
    "geoaac-nomotion",
    "ms",
    "sa",
    "geoaac-latency",
    "geoaac-scaled[alpha=<M scale>]",
    "shuffled[of=<method>]",
    "learned[path=<export dir>]",
    "temporal-ensemble",
    "pace[threshold=<task threshold>]",
)

_NAME_LIST = ", ".join(SELECTOR_NAMES)

#: The entry-point group in which installed packages declare selectors (name -> class).
ENTRY_POINT_GROUP = "geoaac_gym.selectors"

_NAMED: dict[str, tuple[type[HorizonSelector], dict[str, Any]]] = {
    "geoaac": (GeoAAC, {}),
    "geoaac-uncorrected": (GeoAAC, {"temporal_correction": False}),
    "geoaac-nomotion": (GeoAAC, {"motion_bound": False}),
    "ms": (MultiSample, {}),
    "sa": (SelfAttention, {}),
    "geoaac-latency": (GeoAACLatency, {}),
    "geoaac-scaled": (GeoAACScaled, {}),
    "shuffled": (Shuffled, {}),
    "learned": (LearnedHorizon, {}),
    "temporal-ensemble": (TemporalEnsemble, {}),
    "pace": (Pace, {}),
}


def plugin_selectors() -> dict[str, importlib.metadata.EntryPoint]:
    """The selectors installed packages declare in the ``geoaac_gym.selectors`` entry-point
    group, by name (loaded only when :func:`make_selector` is given the name)."""
    points = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    return {point.name: point for point in points}


def _importable_hint(module: str, exc: ImportError) -> str:
    top = module.split(".")[0]
    if getattr(exc, "name", None) == top and (
        (Path.cwd() / f"{top}.py").is_file() or (Path.cwd() / top).is_dir()
    ):
        return (
            f"; {top!r} is in the current directory, which is not on sys.path: run with "
            "PYTHONPATH=. (or install the package that holds it)"
        )
    return ": install the package that holds it, or put its folder on PYTHONPATH"


def _import_class(target: str, name: str) -> type[HorizonSelector]:
    """The :class:`HorizonSelector` subclass ``"package.module:Class"`` names."""
    module_name, _, qualname = (part.strip() for part in target.partition(":"))
    if not module_name or not qualname:
        raise ValueError(
            f"selector {name!r}: a selector class is named 'package.module:Class', got {target!r}"
        )
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(
            f"selector {name!r}: cannot import module {module_name!r} ({exc}). A selector given "
            f"as 'package.module:Class' must be importable by that name, in this process and in "
            f"every worker of the process/Ray backends{_importable_hint(module_name, exc)}"
        ) from None
    for part in qualname.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"selector {name!r}: module {module_name!r} has no {qualname!r}")
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, HorizonSelector)):
        raise ValueError(
            f"selector {name!r}: {module_name}:{qualname} is not a HorizonSelector subclass "
            f"(got {obj!r}); see 'Writing a horizon selector' in the README"
        )
    if inspect.isabstract(obj):
        missing = ", ".join(sorted(obj.__abstractmethods__))
        raise ValueError(
            f"selector {name!r}: {module_name}:{qualname} does not implement {missing}"
        )
    return obj


class _UnknownSelector(ValueError):
    """A name whose base is no selector; ``hint``: the closest known names, as a sentence."""

    def __init__(self, message: str, hint: str) -> None:
        super().__init__(message)
        self.hint = hint


def _unknown_selector(name: str, base: str, plugins: dict[str, Any]) -> _UnknownSelector:
    known = [
        *_NAMED,
        *(f"fixed-{h}" for h in (1, 2, 4, 8, 12, 16)),
        *plugins,
    ]
    close = difflib.get_close_matches(base.lower(), known, n=3)
    hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    installed = ", ".join(sorted(plugins)) if plugins else "none installed"
    return _UnknownSelector(
        f"unknown selector {name!r}; expected one of {_NAME_LIST}, a plugin of "
        f"the entry-point group {ENTRY_POINT_GROUP!r} ({installed}) or your own HorizonSelector "
        f"subclass as 'package.module:Class', each optionally with '[key=value,...]'.{hint}",
        hint,
    )


def _control_family(name: str, of: str) -> str:
    """The family of the method ``of`` whose horizons the control ``name`` draws; a
    ``ValueError`` naming ``of`` when it is no selector (with the closest names)."""
    try:
        return method_spec(of).family
    except _UnknownSelector as exc:
        raise ValueError(
            f"selector {name!r}: of={of!r} names no known selector (of takes the label of the "
            f"method whose horizons it draws).{exc.hint or f' Selectors: {_NAME_LIST}.'}"
        ) from None
    except ValueError as exc:
        raise ValueError(f"selector {name!r}: of={of!r}: {exc}") from None


def _resolve(name: str, base: str) -> tuple[type[HorizonSelector], dict[str, Any]]:
    """The class and preset options a name's base means."""
    if ":" in base:
        return _import_class(base, name), {}
    key = base.lower()
    fixed = fixed_horizon(key)
    if fixed is not None:
        return Fixed, {"h": fixed}
    if key == "fixed":
        return Fixed, {}
    if key in _NAMED:
        return _NAMED[key]
    plugins = plugin_selectors()
    point = plugins.get(base) or next((p for n, p in plugins.items() if n.lower() == key), None)
    if point is None:
        raise _unknown_selector(name, base, plugins)
    try:
        return _import_class(point.value.split("[")[0].strip(), name), {}
    except ValueError as exc:  # a broken plugin: say which package declares it
        dist = getattr(point, "dist", None)
        where = f" of the package {dist.name!r}" if dist is not None else ""
        raise ValueError(
            f"{exc} (the {ENTRY_POINT_GROUP!r} entry point {point.name!r} = {point.value!r}{where})"
        ) from None


def method_spec(name: str | HorizonSelector, **kwargs: Any) -> MethodSpec:
    """The :class:`~geoaac_gym.selectors.methods.MethodSpec` a selector name means (kind,
    family, options, cost), without building the selector (no weights are loaded).

    >>> spec = method_spec("shuffled[of=geoaac-latency]")
    >>> spec.kind.value, spec.family, spec.control_of
    ('control', 'geoaac', 'geoaac-latency')
    >>> method_spec("ms").samples_per_decision, method_spec("fixed-8").fixed_horizon
    (20, 8)
    """
    return _parse(name, kwargs)[0]


def describe_label(label: str) -> MethodSpec:
    """The spec of a label read back from records that carry no method fields: as
    :func:`method_spec` where this process knows the method, else an adaptive rule named by
    the label's base (a user's selector that is not installed here). Its label stays the
    one read back, which named those runs.

    >>> describe_label("mypkg.rules:Halfway[fraction=0.25]").kind.value
    'adaptive'
    """
    try:
        return dataclasses.replace(_parse(label, {}, strict=False)[0], label=label)
    except ValueError:
        base, options = parse_selector_name(label)
        return MethodSpec(label=label, base=base, options=MethodSpec.sorted_options(options))


def make_selector(name: str | HorizonSelector, **kwargs: Any) -> HorizonSelector:
    """A selector by name; ``kwargs`` go to its constructor. A selector instance passes through.

    ``name`` is a built-in name (:data:`SELECTOR_NAMES`), an installed plugin's name (the
    ``geoaac_gym.selectors`` entry points, :func:`plugin_selectors`), or
    ``"package.module:Class"`` for any importable :class:`HorizonSelector` subclass. It may
    carry constructor options, ``"geoaac[k_min=2,alpha=1.5]"``: the selector's
    :attr:`~HorizonSelector.label` then ends in the options (and the ``kwargs`` that are not
    defaults), sorted by key, so that runs of different configurations are told apart in
    records and reports. Without options in the name the label shows the constructor's
    options that are not defaults, as for an instance built directly. The name is parsed
    once, into the selector's :attr:`~HorizonSelector.spec`.
    """
    spec, cls, arguments = _parse(name, kwargs)  # an instance with kwargs is refused here
    if isinstance(name, HorizonSelector):
        return name
    try:
        return cls.from_spec(spec, arguments)
    except ValueError as exc:  # a bad option value: "k_min must be an integer >= 1, got 'abc'"
        raise ValueError(f"selector {name!r}: {exc}") from None


def _parse(
    name: str | HorizonSelector, kwargs: dict[str, Any], *, strict: bool = True
) -> tuple[MethodSpec, type[HorizonSelector], dict[str, Any]]:
    """A name's spec, class and constructor arguments: the one parse of a selector name.
    ``strict=False`` (a label read back from records): a control of a method this process
    cannot resolve keeps that method's base name as its family."""
    if isinstance(name, HorizonSelector):
        if kwargs:
            raise ValueError(
                f"selector kwargs {sorted(kwargs)} given with a selector instance {name!r}"
            )
        return name.spec, type(name), {}
    if not isinstance(name, str):
        raise ValueError(f"selector must be a name or a HorizonSelector, got {type(name).__name__}")
    base, options = parse_selector_name(name)
    clash = sorted(set(options) & set(kwargs))
    if clash:
        raise ValueError(f"selector options {clash} given both in the name {name!r} and as kwargs")
    cls, preset = _resolve(name, base)
    parameters = constructor_parameters(cls)
    accepted = [p for p, v in parameters.items() if p not in preset and v.kind not in _VARIADIC]
    takes_any = any(v.kind is inspect.Parameter.VAR_KEYWORD for v in parameters.values())
    unknown = sorted(set(options) - set(accepted))
    if unknown and not takes_any:
        raise ValueError(
            f"selector name {name!r}: unknown option(s) {unknown}; {base} takes {accepted}"
        )
    arguments = {**preset, **options, **kwargs}
    try:
        inspect.signature(cls.__init__).bind(None, **arguments)
    except TypeError as exc:
        raise ValueError(f"selector {name!r}: {exc} (options: {accepted})") from None
    # The label shows the preset, the name's options as given (defaults too) and the kwargs
    # that are not defaults.
    spec = cls.describe({**preset, **options, **shown_options(cls, kwargs)})
    if spec.control_of is not None:  # a control belongs to its method's family
        try:
            spec = dataclasses.replace(spec, family=_control_family(name, spec.control_of))
        except ValueError:
            if strict:
                raise
    return spec, cls, arguments


_VARIADIC = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
