"""Selector names: ``"<name>"`` or ``"<name>[key=value,...]"`` (:func:`parse_selector_name`).

One owner of the name grammar, imported by :mod:`geoaac_gym.selectors` (which builds the
selectors) and by the selectors that take another method's label as an option
(:class:`~geoaac_gym.selectors.controls.Shuffled`).
"""

from __future__ import annotations

import re
from typing import Any

__all__ = ["fixed_horizon", "parse_selector_name"]


def fixed_horizon(base: str) -> int | None:
    """h of a fixed-horizon base name ``"fixed-<h>"`` (any case), else ``None``.

    >>> fixed_horizon("fixed-8"), fixed_horizon("Fixed-12"), fixed_horizon("geoaac")
    (8, 12, None)
    """
    match = re.fullmatch(r"fixed-(\d+)", base.strip().lower())
    return None if match is None else int(match.group(1))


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


def _split_options(name: str, body: str) -> list[str]:
    """The ``key=value`` items of a name's option body: split at the commas outside brackets,
    so that a value may itself be a configured name (``of=geoaac[alpha=8.0,k_min=6]``)."""
    items: list[str] = []
    depth, item = 0, ""
    for char in body:
        if char == "," and depth == 0:
            items.append(item)
            item = ""
            continue
        depth += {"[": 1, "]": -1}.get(char, 0)
        if depth < 0:
            break
        item += char
    if depth != 0:
        raise ValueError(f"selector name {name!r}: its brackets do not match")
    return [*items, item]


def parse_selector_name(name: str) -> tuple[str, dict[str, Any]]:
    """``"ms[move_threshold=2]"`` -> ``("ms", {"move_threshold": 2})``; no brackets: no options.
    A value may be a configured name itself: commas inside its brackets do not split.

    >>> parse_selector_name("sa[attention_step=5]")
    ('sa', {'attention_step': 5})
    >>> parse_selector_name("shuffled[of=geoaac[alpha=8.0,k_min=6],horizons=4:3]")
    ('shuffled', {'of': 'geoaac[alpha=8.0,k_min=6]', 'horizons': '4:3'})
    """
    match = re.fullmatch(r"\s*([^\[\]]+?)\s*(?:\[(.*)\])?\s*", name)
    if match is None:
        raise ValueError(f"selector name {name!r} is not '<name>' or '<name>[key=value,...]'")
    base, body = match.group(1), match.group(2)
    options: dict[str, Any] = {}
    items = _split_options(name, body) if body is not None and body.strip() else []
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip().isidentifier() or not value.strip():
            raise ValueError(f"selector name {name!r}: option {item.strip()!r} is not 'key=value'")
        if key.strip() in options:
            raise ValueError(f"selector name {name!r}: option {key.strip()!r} given twice")
        options[key.strip()] = _option_value(value.strip())
    return base, options
