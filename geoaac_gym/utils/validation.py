"""Argument checks with messages that name the argument, the expected value and the given one.

>>> check_int(3, "episodes", low=1)
3
>>> check_int(True, "episodes")
Traceback (most recent call last):
...
ValueError: episodes must be an integer >= 0, got True
>>> check_choice("hold", "delay_mode", ("hold", "async"))
'hold'
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["MissingExtraError", "check_choice", "check_int", "check_known_keys", "check_number"]


def check_int(value: Any, name: str, low: int = 0, high: int | None = None) -> int:
    """``value`` as an ``int`` if it is an integer (NumPy's included, ``bool`` not) in
    ``[low, high]``; otherwise a ``ValueError`` naming ``name``."""
    ok = (
        not isinstance(value, bool)
        and isinstance(value, (int, np.integer))
        and bool(value >= low and (high is None or value <= high))
    )
    if not ok:
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {bound}, got {value!r}")
    return int(value)


def check_number(
    value: Any,
    name: str,
    low: float | None = None,
    high: float | None = None,
    *,
    strict: bool = False,
    coerce: bool = False,
) -> float:
    """``value`` as a finite ``float`` in ``[low, high]`` (``low`` excluded when ``strict``).

    Numbers are Python's and NumPy's ints and floats, ``bool`` not. With ``coerce``, anything
    ``float()`` reads counts too (a numeric string, a one-element array), and a value it
    cannot read is reported as not a real number.

    >>> check_number(0.5, "alpha", 0.0, strict=True)
    0.5
    >>> check_number(float("nan"), "alpha")
    Traceback (most recent call last):
    ...
    ValueError: alpha must be a finite number, got nan
    >>> check_number("0.3", "prob", 0, 1, coerce=True)
    0.3
    >>> check_number("often", "prob", 0, 1, coerce=True)
    Traceback (most recent call last):
    ...
    ValueError: prob must be a real number in [0, 1], got 'often'
    """
    number = _real(value, coerce)
    if number is None or not (
        math.isfinite(number)
        and (low is None or (number > low if strict else number >= low))
        and (high is None or number <= high)
    ):
        kind = "real" if coerce and number is None else "finite"
        raise ValueError(
            f"{name} must be a {kind} number{_bounds(low, high, strict)}, got {value!r}"
        )
    return number


def _real(value: Any, coerce: bool) -> float | None:
    """``value`` as a float if it is a number (or, with ``coerce``, ``float()`` reads it)."""
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, (int, float, np.integer, np.floating)):
        return float(value)
    if not coerce:
        return None
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _bounds(low: float | None, high: float | None, strict: bool) -> str:
    """The range of :func:`check_number` as its messages write it (``""`` for none)."""
    if high is None:
        return "" if low is None else f" {'>' if strict else '>='} {low}"
    if low is None:
        return f" <= {high}"
    return f" in {'(' if strict else '['}{low}, {high}]"


def check_choice(value: Any, name: str, choices: Sequence[Any]) -> Any:
    """``value`` if it is one of ``choices``; otherwise a ``ValueError`` listing them."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
    return value


def check_known_keys(data: Mapping[str, Any], what: str, known: Iterable[str]) -> None:
    """Refuse keys of ``data`` (a saved config, a spec file) that ``what`` does not know.

    >>> check_known_keys({"seed": 0, "sed": 1}, "SweepSpec", ("seed", "episodes"))
    Traceback (most recent call last):
    ...
    ValueError: unknown SweepSpec field(s) ['sed']; known: ['episodes', 'seed']
    """
    known = tuple(known)
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"unknown {what} field(s) {unknown}; known: {sorted(known)}")


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message says how to install it (the
    command-line tools report it as a usage error, without a traceback)."""
