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
"""

from __future__ import annotations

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


def make_selector(name: str | HorizonSelector, **kwargs: Any) -> HorizonSelector:
    """A selector by name; ``kwargs`` go to its constructor. A selector instance passes through."""
    if isinstance(name, HorizonSelector):
        if kwargs:
            raise ValueError(
                f"selector kwargs {sorted(kwargs)} given with a selector instance {name!r}"
            )
        return name
    if not isinstance(name, str):
        raise ValueError(f"selector must be a name or a HorizonSelector, got {type(name).__name__}")
    key = name.strip().lower()
    fixed = re.fullmatch(r"fixed-(\d+)", key)
    if fixed:
        return Fixed(int(fixed.group(1)), **kwargs)
    if key == "fixed":
        return Fixed(**kwargs)
    if key not in _NAMED:
        raise ValueError(f"unknown selector {name!r}; expected one of {', '.join(SELECTOR_NAMES)}")
    cls, preset = _NAMED[key]
    return cls(**{**preset, **kwargs})
