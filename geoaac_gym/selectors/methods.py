"""What a method is, as a typed value: :class:`MethodSpec` (kind, family, options, cost).

A selector name is parsed once, at the edge (:func:`geoaac_gym.selectors.method_spec`), into
a frozen :class:`MethodSpec`; each selector instance carries its own (``selector.spec``);
records, sweeps and reports read its fields, never the label's text.

>>> spec = MethodSpec(label="fixed-8", base="fixed", options=(("h", 8),),
...                   kind=MethodKind.FIXED, family="fixed")
>>> spec.kind.is_fixed, spec.option("h"), spec.fixed_horizon
(True, 8, 8)
>>> record = {"method": "fixed-8", **spec.record_fields()}
>>> sorted(spec.record_fields())
['method_base', 'method_control_of', 'method_family', 'method_kind', 'method_options', 'samples_per_decision']
>>> MethodSpec.from_record(record) == spec
True
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from typing import Any

__all__ = ["RECORD_FIELDS", "MethodKind", "MethodSpec"]

#: The keys :meth:`MethodSpec.record_fields` adds to an episode record (whose ``method`` is
#: the label).
RECORD_FIELDS = (
    "method_base",
    "method_kind",
    "method_family",
    "method_options",
    "method_control_of",
    "samples_per_decision",
)


class MethodKind(str, enum.Enum):
    """What kind of rule a method is, for reports and tests.

    * ``fixed`` — a constant horizon (``fixed-<h>``);
    * ``adaptive`` — a published adaptive rule (GeoAAC, MS, SA) or a user's own;
    * ``ours`` — this project's variants of a published rule, labelled as ours;
    * ``learned`` — a rule trained here (``learned[path=...]``), ours too;
    * ``control`` — a null control of another method (``shuffled[of=<method>]``);
    * ``privileged`` — reads the simulator (a reference, not a deployable rule).
    """

    FIXED = "fixed"
    ADAPTIVE = "adaptive"
    OURS = "ours"
    LEARNED = "learned"
    CONTROL = "control"
    PRIVILEGED = "privileged"

    @property
    def is_fixed(self) -> bool:
        return self is MethodKind.FIXED

    @property
    def is_ours(self) -> bool:
        """This project's rules: shown as "(ours)" in reports."""
        return self in (MethodKind.OURS, MethodKind.LEARNED)

    @property
    def is_adaptive(self) -> bool:
        """A deployable rule that reads the chunk: published, ours or learned."""
        return self in (MethodKind.ADAPTIVE, MethodKind.OURS, MethodKind.LEARNED)


@dataclasses.dataclass(frozen=True)
class MethodSpec:
    """One configured method: what its label means, without building it.

    Args:
        label: the name of its runs in records and reports (``"geoaac[alpha=16.0,k_min=4]"``).
        base: the selector class's name (``"geoaac"`` for ``geoaac-uncorrected`` too).
        options: the options the label shows, ``(key, value)`` sorted by key.
        kind: the :class:`MethodKind`.
        family: the rule it is a configuration, variant or control of (``"geoaac"`` for
            ``geoaac-latency`` and ``shuffled[of=geoaac]``).
        samples_per_decision: stochastic chunks the policy draws per decision (MS: N).
        inferences_per_decision: policy inferences per decision.
        control_of: for a control, the label of the method whose horizons it draws.
    """

    label: str
    base: str
    options: tuple[tuple[str, Any], ...] = ()
    kind: MethodKind = MethodKind.ADAPTIVE
    family: str = ""
    samples_per_decision: int = 0
    inferences_per_decision: int = 1
    control_of: str | None = None

    def __post_init__(self) -> None:
        if not self.family:
            object.__setattr__(self, "family", self.base)

    @property
    def option_dict(self) -> dict[str, Any]:
        return dict(self.options)

    def option(self, key: str, default: Any = None) -> Any:
        """The value of one of the label's options (``default`` if it shows none)."""
        return self.option_dict.get(key, default)

    @property
    def fixed_horizon(self) -> int | None:
        """h of a fixed-horizon method, else ``None``."""
        return int(self.option("h")) if self.kind.is_fixed else None

    def record_fields(self) -> dict[str, Any]:
        """The fields an episode record carries about its method (:data:`RECORD_FIELDS`)."""
        return {
            "method_base": self.base,
            "method_kind": self.kind.value,
            "method_family": self.family,
            "method_options": self.option_dict,
            "method_control_of": self.control_of,
            "samples_per_decision": self.samples_per_decision,
        }

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> MethodSpec:
        """The spec an episode record carries (its ``method`` and :data:`RECORD_FIELDS`)."""
        missing = [key for key in ("method", *RECORD_FIELDS) if key not in record]
        if missing:
            raise ValueError(f"an episode record without its method's fields {missing}")
        return cls(
            label=record["method"],
            base=record["method_base"],
            options=cls.sorted_options(record["method_options"]),
            kind=MethodKind(record["method_kind"]),
            family=record["method_family"],
            samples_per_decision=int(record["samples_per_decision"]),
            control_of=record["method_control_of"],
        )

    @staticmethod
    def sorted_options(options: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
        return tuple(sorted(options.items()))
