"""Perturbation wrappers and the spec strings that name them.

* :class:`PositionShift` (``shift-<level>``): the object and goal start outside the training
  range;
* :class:`ObjectDisturbance` (``disturb-<prob>-<magnitude>``): the task object jumps
  mid-episode;
* :class:`ObservationNoise` (``obsnoise-<std>``): Gaussian noise on what the agent observes;
* :class:`ActionNoise` (``actnoise-<std>``): Gaussian noise on the executed action.

The first two need a supported base env
(:data:`~geoaac_gym.envs.perturbation_common.SUPPORTED_FAMILIES`, recognised by the type of
``env.unwrapped``); the noise wrappers work on any env with a Box observation (or a dict one
with an ``"observation"`` key) and a Box action space. No wrapper draws from the base env's
generator: each derives its own at every reset from that generator's state and the reset's
``seed``, so whatever seeds the base env also fixes the perturbation.

:func:`parse_perturbation` turns one spec into a callable ``env -> wrapped env``; task names
join specs with ``@`` (``metaworld/push-v3@shift-0.3``), :func:`apply_perturbations` takes a
list or a ``+``-joined string.

>>> import gymnasium as gym
>>> import numpy as np
>>> env = parse_perturbation("shift-0.3")(gym.make("Reacher-v5"))
>>> obs, _ = env.reset(seed=0)
>>> bool(np.linalg.norm(env.unwrapped.data.qpos[2:4]) > 0.2)  # target outside the r=0.2 disk
True
>>> parse_perturbation("shift-x")
Traceback (most recent call last):
...
ValueError: invalid perturbation spec 'shift-x'. Valid forms: ...
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from geoaac_gym.envs.noise_wrappers import ActionNoise, ObservationNoise
from geoaac_gym.envs.object_disturbance import OBJECT_DISTURBANCE_METAWORLD_TASKS, ObjectDisturbance
from geoaac_gym.envs.perturbation_common import env_family
from geoaac_gym.envs.position_shift import PositionShift
from geoaac_gym.tasks import LATENCY_FORMS, LATENCY_SPEC, latency_error
from geoaac_gym.utils.validation import check_number

__all__ = [
    "ActionNoise",
    "OBJECT_DISTURBANCE_METAWORLD_TASKS",
    "ObjectDisturbance",
    "ObservationNoise",
    "Perturbation",
    "PositionShift",
    "VALID_FORMS",
    "apply_perturbations",
    "env_family",
    "parse_perturbation",
    "parse_perturbations",
]

#: The spec forms :func:`parse_perturbation` accepts (quoted in its error messages).
VALID_FORMS: tuple[str, ...] = (
    "'shift-<level>' (level >= 0, e.g. 'shift-0.3')",
    "'disturb-<prob>-<magnitude>' (0 <= prob <= 1, magnitude >= 0 metres, e.g. 'disturb-0.02-0.05')",
    "'obsnoise-<std>' (std >= 0, e.g. 'obsnoise-0.01')",
    "'actnoise-<std>' (std >= 0, e.g. 'actnoise-0.1')",
)


# --- spec strings --------------------------------------------------------------------------

_NUM = r"((?:\d+(?:\.\d*)?|\.\d+)(?:e[+-]?\d+)?)"
_SPECS: tuple[tuple[re.Pattern[str], type[gym.Wrapper], tuple[str, ...]], ...] = (
    (re.compile(rf"shift-{_NUM}"), PositionShift, ("level",)),
    (re.compile(rf"disturb-{_NUM}-{_NUM}"), ObjectDisturbance, ("prob", "magnitude")),
    (re.compile(rf"obsnoise-{_NUM}"), ObservationNoise, ("std",)),
    (re.compile(rf"actnoise-{_NUM}"), ActionNoise, ("std",)),
)
#: The upper bound of each number (``None``: none; every lower bound is 0), as messages show it.
_CHECKS: dict[type, dict[str, float | None]] = {
    PositionShift: {"level": None},
    ObjectDisturbance: {"prob": 1, "magnitude": None},
    ObservationNoise: {"std": None},
    ActionNoise: {"std": None},
}


@dataclass(frozen=True)
class Perturbation:
    """A parsed spec: ``wrapper(env, **kwargs)`` when called on an env."""

    spec: str
    wrapper: type[gym.Wrapper]
    kwargs: dict[str, float]

    def __call__(self, env: gym.Env) -> gym.Env:
        return self.wrapper(env, **self.kwargs)


def _invalid(spec: Any, reason: str = "") -> ValueError:
    latency = latency_error(spec)
    if latency is not None:  # "delay--1": the latency forms are what is wanted
        return ValueError(f"{latency}. Perturbations: {'; '.join(VALID_FORMS)}")
    if not reason and isinstance(spec, str) and LATENCY_SPEC.match(spec.strip()):
        reason = "that is a latency suffix, which geoaac_gym.make applies, not an env perturbation"
    reason = f": {reason}" if reason else ""
    return ValueError(
        f"invalid perturbation spec {spec!r}{reason}. Valid forms: {'; '.join(VALID_FORMS)}; "
        f"in a task name also one latency suffix: {'; '.join(LATENCY_FORMS)}"
    )


def parse_perturbation(spec: str) -> Perturbation:
    """Parse one spec (``"shift-0.3"``, ``"disturb-0.02-0.05"``, ``"obsnoise-0.01"``,
    ``"actnoise-0.1"``) into a callable ``env -> wrapped env``.

    Numbers are plain non-negative decimals (``0.3``, ``.3``, ``3e-2``); surrounding spaces and
    upper case are accepted. Anything else, or a value out of range, raises a ValueError that
    lists the valid forms.

    >>> parse_perturbation("disturb-0.02-0.05").kwargs
    {'prob': 0.02, 'magnitude': 0.05}
    """
    if not isinstance(spec, str):
        raise _invalid(spec, "a perturbation spec is a string")
    text = spec.strip().lower()
    for pattern, wrapper, names in _SPECS:
        match = pattern.fullmatch(text)
        if match is None:
            continue
        kwargs = {}
        for name, value in zip(names, match.groups(), strict=True):
            try:
                kwargs[name] = check_number(
                    value, f"{wrapper.__name__}: {name}", 0, _CHECKS[wrapper][name], coerce=True
                )
            except ValueError as exc:
                raise _invalid(spec, str(exc)) from None
        return Perturbation(spec=text, wrapper=wrapper, kwargs=kwargs)
    raise _invalid(spec)


def parse_perturbations(specs: str | Iterable[str] | None) -> list[Perturbation]:
    """Parse several specs: a list of spec strings, one ``+``-joined string, or ``None``/``""``
    (no perturbation)."""
    if specs is None:
        return []
    if isinstance(specs, str):
        specs = [] if not specs.strip() else specs.split("+")
    return [parse_perturbation(s) for s in specs]


def apply_perturbations(env: gym.Env, specs: str | Iterable[str] | None) -> gym.Env:
    """Wrap ``env`` in the perturbations of ``specs`` (see :func:`parse_perturbations`), the
    first innermost."""
    for perturbation in parse_perturbations(specs):
        env = perturbation(env)
    return env
