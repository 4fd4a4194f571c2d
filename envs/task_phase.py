"""The privileged phase reference: a horizon keyed on the simulator's task phase.

Not a deployable rule: :class:`PhaseReference` reads the simulator's ground truth (where the
gripper, the object and the goal are), which no policy-side rule can see, and runs ``near``
actions while the gripper is within ``radius`` of the task's object (the goal for reach
tasks) and ``far`` otherwise. It bounds what any phase-aware timing could gain. Registered
as ``phase-reference`` in the ``geoaac_gym.selectors`` entry-point group, so
``make_selector("phase-reference[near=4,far=12]")`` builds it; its label always names both
horizons.

>>> import geoaac_gym
>>> from geoaac_gym.selectors import make_selector
>>> make_selector("phase-reference").label, make_selector("phase-reference[near=4]").label
('phase-reference[far=4,near=12]', 'phase-reference[far=4,near=4]')
>>> env = geoaac_gym.make("metaworld/reach-v3", selector="phase-reference[near=4,far=12]")
>>> _ = env.reset(seed=0)
>>> round(contact_distance(env), 3) > 0.06     # the hand starts away from the goal
True
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np

from geoaac_gym.execution import DecisionStep
from geoaac_gym.selectors.base import PrivilegedSelector
from geoaac_gym.types import ActionLayout, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int, check_number

__all__ = ["DEFAULT_FAR", "DEFAULT_NEAR", "PhaseReference", "contact_distance", "simulator_kind"]

#: The horizons of the contact and the free phase by default: the study's tuned choice
#: (``docs/results.md``, tuned on the ``tuning-async-4`` seeds).
DEFAULT_NEAR, DEFAULT_FAR = 12, 4


def simulator_kind(env: gym.Env) -> str:
    """``"metaworld"`` or ``"fetch"``: the simulators :func:`contact_distance` reads."""
    sim: Any = env.unwrapped  # a MetaWorld or Fetch env, read by duck typing
    if hasattr(sim, "tcp_center") and hasattr(sim, "_get_pos_objects"):
        return "metaworld"
    if hasattr(sim, "_utils") and hasattr(sim, "goal"):  # Gymnasium-Robotics Fetch
        return "fetch"
    raise ValueError(
        f"phase-reference reads the gripper and the object from a MetaWorld or Fetch "
        f"simulator; {type(sim).__name__} is neither"
    )


def contact_distance(env: gym.Env) -> float:
    """Metres from the gripper to the task's object (the goal for reach tasks), read from the
    simulator of ``env`` (any wrapper of a MetaWorld or Gymnasium-Robotics Fetch env) after
    its ``reset``: MetaWorld's first object (``_get_pos_objects()[:3]``), Fetch's
    ``object0``."""
    sim: Any = env.unwrapped  # a MetaWorld or Fetch env, read by duck typing
    if simulator_kind(env) == "metaworld":
        gripper = np.asarray(sim.tcp_center, dtype=np.float64)
        if "Reach" in type(sim).__name__:
            target = sim._target_pos
        else:
            target = sim._get_pos_objects()[:3]
    else:
        gripper = sim._utils.get_site_xpos(sim.model, sim.data, "robot0:grip")
        if getattr(sim, "has_object", False):
            target = sim._utils.get_site_xpos(sim.model, sim.data, "object0")
        else:
            target = sim.goal
    return float(np.linalg.norm(np.asarray(target, dtype=np.float64)[:3] - gripper[:3]))


class PhaseReference(PrivilegedSelector):
    """Privileged reference: ``near`` actions while the gripper is within ``radius`` of the
    object (:func:`contact_distance`, read at decision time), ``far`` otherwise.

    Args:
        near: the horizon in the contact phase (default: the study's tuned 12).
        far: the horizon in the free phase (approach, retreat, free-space motion; default:
            the study's tuned 4).
        radius: the contact range in metres.

    Diagnostics: ``contact_distance`` (m) and ``contact`` (0/1).
    """

    name = "phase-reference"

    def __init__(
        self, near: int = DEFAULT_NEAR, far: int = DEFAULT_FAR, radius: float = 0.06
    ) -> None:
        # radius is fixed a priori, not tuned; the study tunes near and far on tuning seeds.
        self.near = check_int(near, "near", low=1)
        self.far = check_int(far, "far", low=1)
        self.radius = check_number(radius, "radius", 0.0, strict=True)

    @classmethod
    def _label_options(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        """``near`` and ``far`` always: the label says which horizons ran."""
        return {"near": DEFAULT_NEAR, "far": DEFAULT_FAR, **options}

    def probe(self, env: gym.Env) -> Callable[[], float]:
        simulator_kind(env)  # a clear error now for an env without the simulator it reads
        return functools.partial(contact_distance, env)

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        if step.privileged is None:
            raise ValueError(
                "phase-reference needs its env: use it through a ChunkedExecutionWrapper "
                "(geoaac_gym.make(task, selector='phase-reference'))"
            )
        distance = float(step.privileged)
        contact = distance < self.radius
        horizon = self.near if contact else self.far
        return Decision(
            min(horizon, pred.horizon), {"contact_distance": distance, "contact": int(contact)}
        )

    def _repr_args(self) -> str:
        return f"near={self.near}, far={self.far}, radius={self.radius}"
