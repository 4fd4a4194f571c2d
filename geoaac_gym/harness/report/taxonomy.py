"""What the report says about each method, read from its
:class:`~geoaac_gym.selectors.MethodSpec`: its kind and mark, the order methods are listed
in, the control of each method, the samples one decision draws.

Each function takes a method as its spec or its label
(:func:`~geoaac_gym.harness.report.records.label_spec`); functions of many methods take the
run's ``{label: spec}`` map as ``specs``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from geoaac_gym.harness.report.records import label_spec, label_specs
from geoaac_gym.selectors import MethodKind, MethodSpec

__all__ = [
    "FIXED_8",
    "KINDS",
    "control_of",
    "display_name",
    "is_adaptive",
    "is_fixed",
    "method_kind",
    "method_order",
    "own_controls",
    "run_tasks",
    "samples_per_decision",
    "spec_of",
]

#: Adaptive selectors in the order the paper lists them (their default configurations);
#: others follow alphabetically.
_NAMED_ORDER = ("ms", "sa", "geoaac")
#: The fixed horizon of the paper's comparisons, tested against beside the best one.
FIXED_8 = "fixed-8"
#: Method kinds (:func:`method_kind`) and the mark tables put after their labels.
KINDS = {
    "fixed": "",
    "adaptive": "",
    "ours": "(ours)",
    "control": "(control)",
    "privileged": "(privileged)",
}


def spec_of(method: str | MethodSpec) -> MethodSpec:
    """A method's spec: itself, or its label's."""
    return method if isinstance(method, MethodSpec) else label_spec(method)


def method_kind(method: str | MethodSpec) -> str:
    """What a method is, as the report groups it (one of :data:`KINDS`): its
    :class:`~geoaac_gym.selectors.MethodKind`, the learned rules counted as ``"ours"``.

    >>> [method_kind(m) for m in ("fixed-8", "shuffled[of=ms]", "phase-reference[near=4]",
    ...                           "geoaac-scaled[alpha=15.0]", "learned[path=mt10]",
    ...                           "geoaac[k_min=6]")]
    ['fixed', 'control', 'privileged', 'ours', 'ours', 'adaptive']
    """
    kind = spec_of(method).kind
    return "ours" if kind.is_ours else kind.value


def is_fixed(method: str | MethodSpec) -> bool:
    return spec_of(method).kind.is_fixed


def is_adaptive(method: str | MethodSpec) -> bool:
    """A horizon rule under test: not a fixed horizon, a control or the privileged reference."""
    return spec_of(method).kind.is_adaptive


def display_name(method: str | MethodSpec) -> str:
    """The label as tables print it: with its kind's mark (:data:`KINDS`).

    >>> display_name("geoaac-latency"), display_name("shuffled[of=sa]"), display_name("sa")
    ('geoaac-latency (ours)', 'shuffled[of=sa] (control)', 'sa')
    """
    spec = spec_of(method)
    mark = KINDS[method_kind(spec)]
    return f"{spec.label} {mark}" if mark else spec.label


def control_of(method: str | MethodSpec) -> str | None:
    """The label of the method a control draws its horizons from; ``None`` for any other.

    >>> control_of("shuffled[of=geoaac[alpha=8.0,k_min=6]]"), control_of("ms")
    ('geoaac[alpha=8.0,k_min=6]', None)
    """
    return spec_of(method).control_of


def samples_per_decision(method: str | MethodSpec) -> int:
    """Policy samples (chunks) one decision of ``method`` draws, at least 1 (MS: its N).

    >>> samples_per_decision("ms"), samples_per_decision("fixed-8"), samples_per_decision("nope")
    (20, 1, 1)
    """
    return max(1, spec_of(method).samples_per_decision)


def own_controls(
    methods: Sequence[str], *, specs: Mapping[str, MethodSpec] | None = None
) -> dict[str, str]:
    """``{method: its control}`` among ``methods``: the control whose ``control_of`` is the
    method's label (the first in ``methods`` where several are).

    >>> own_controls(["geoaac", "shuffled[of=geoaac]", "shuffled[of=sa]"])
    {'geoaac': 'shuffled[of=geoaac]', 'sa': 'shuffled[of=sa]'}
    """
    out: dict[str, str] = {}
    for m, spec in label_specs(methods, specs).items():
        if spec.kind is MethodKind.CONTROL and spec.control_of is not None:
            out.setdefault(spec.control_of, m)
    return out


def method_order(
    methods: Iterable[str], *, specs: Mapping[str, MethodSpec] | None = None
) -> list[str]:
    """Methods in report order: fixed horizons by ``h``, then ms, sa, geoaac, then the rest A–Z.

    >>> method_order(["zeta", "geoaac-uncorrected", "fixed-8", "geoaac", "fixed-2"])
    ['fixed-2', 'fixed-8', 'geoaac', 'geoaac-uncorrected', 'zeta']
    """
    unique = label_specs(dict.fromkeys(methods), specs)

    def key(method: str) -> tuple[int, int, str]:
        spec = unique[method]
        if spec.fixed_horizon is not None:
            return (0, spec.fixed_horizon, method)
        if spec.base in _NAMED_ORDER and not spec.options:
            return (1, _NAMED_ORDER.index(spec.base), method)
        return (2, 0, method)

    return sorted(unique, key=key)


def run_tasks(episodes: Sequence[Mapping[str, Any]]) -> list[str]:
    """Tasks in order of first appearance (the order the run evaluated them)."""
    return list(dict.fromkeys(e["task"] for e in episodes))
