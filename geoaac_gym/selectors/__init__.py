"""Horizon selectors: each decides how many actions of a predicted chunk to execute.

One file per selector, all of the same shape (:class:`HorizonSelector`):

* :class:`Fixed` — ``min(h, H)``, the usual fixed ``n_action_steps``;
* :class:`GeoAAC` — the geometry of the denoising trajectory (the paper);
* :class:`MultiSample` — MS, entropy of N stochastic chunks;
* :class:`SelfAttention` — SA, the action self-attention soft pointer.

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
"""

from __future__ import annotations

import inspect
import re
from typing import Any

from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.fixed import Fixed
from geoaac_gym.selectors.geoaac import GeoAAC
from geoaac_gym.selectors.multisample import MultiSample
from geoaac_gym.selectors.self_attention import SelfAttention

__all__ = [
    "SELECTOR_NAMES",
    "Fixed",
    "GeoAAC",
    "HorizonSelector",
    "MultiSample",
    "SelfAttention",
    "make_selector",
    "parse_selector_name",
]

#: Names :func:`make_selector` understands ("fixed-<h>" for any h >= 1).
SELECTOR_NAMES = ("fixed-<h>", "geoaac", "geoaac-uncorrected", "geoaac-nomotion", "ms", "sa")

_NAMED: dict[str, tuple[type[HorizonSelector], dict[str, Any]]] = {
    "geoaac": (GeoAAC, {}),
    "geoaac-uncorrected": (GeoAAC, {"temporal_correction": False}),
    "geoaac-nomotion": (GeoAAC, {"motion_bound": False}),
    "ms": (MultiSample, {}),
    "sa": (SelfAttention, {}),
}


def _option_value(text: str) -> bool | int | float | str:
    """``"2"`` -> 2, ``"1.5"`` -> 1.5, ``"true"`` -> True; anything else stays a string."""
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_selector_name(name: str) -> tuple[str, dict[str, Any]]:
    """``"ms[move_threshold=2]"`` -> ``("ms", {"move_threshold": 2})``; no brackets: no options.

    >>> parse_selector_name("sa[attention_step=5]")
    ('sa', {'attention_step': 5})
    """
    match = re.fullmatch(r"\s*([^\[\]]+?)\s*(?:\[(.*)\])?\s*", name)
    if match is None:
        raise ValueError(f"selector name {name!r} is not '<name>' or '<name>[key=value,...]'")
    base, body = match.group(1), match.group(2)
    options: dict[str, Any] = {}
    items = body.split(",") if body is not None and body.strip() else []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip().isidentifier() or not value.strip():
            raise ValueError(f"selector name {name!r}: option {item.strip()!r} is not 'key=value'")
        if key.strip() in options:
            raise ValueError(f"selector name {name!r}: option {key.strip()!r} given twice")
        options[key.strip()] = _option_value(value.strip())
    return base, options


def make_selector(name: str | HorizonSelector, **kwargs: Any) -> HorizonSelector:
    """A selector by name; ``kwargs`` go to its constructor. A selector instance passes through.

    ``name`` may carry constructor options, ``"geoaac[k_min=2,alpha=1.5]"``: the selector's
    :attr:`~HorizonSelector.label` then ends in the options, sorted by key, so that runs of
    different configurations are told apart in records and reports.
    """
    if isinstance(name, HorizonSelector):
        if kwargs:
            raise ValueError(
                f"selector kwargs {sorted(kwargs)} given with a selector instance {name!r}"
            )
        return name
    if not isinstance(name, str):
        raise ValueError(f"selector must be a name or a HorizonSelector, got {type(name).__name__}")
    base, options = parse_selector_name(name)
    clash = sorted(set(options) & set(kwargs))
    if clash:
        raise ValueError(f"selector options {clash} given both in the name {name!r} and as kwargs")
    key = base.lower()
    fixed = re.fullmatch(r"fixed-(\d+)", key)
    if fixed:
        cls, preset = Fixed, {"h": int(fixed.group(1))}
    elif key == "fixed":
        cls, preset = Fixed, {}
    elif key in _NAMED:
        cls, preset = _NAMED[key]
    else:
        raise ValueError(f"unknown selector {name!r}; expected one of {', '.join(SELECTOR_NAMES)}")
    accepted = [p for p in inspect.signature(cls).parameters if p not in preset]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(
            f"selector name {name!r}: unknown option(s) {unknown}; {base} takes {accepted}"
        )
    selector = cls(**{**preset, **options, **kwargs})
    if options:
        selector.options_suffix = "[" + ",".join(f"{k}={options[k]}" for k in sorted(options)) + "]"
    return selector
