"""The motion primitive of a decision, for the mean horizon per task phase (paper Fig. 4).

A decision is labelled from the first :data:`WINDOW` actions of the chunk the wrapper
executes (``info["executed_chunk"]``), the same window whatever horizon is then picked, so the
labels of different methods compare. ``grasp/release`` when the gripper command changes by
more than :data:`GRIP_CHANGE` within the window; else *holding* (the mean gripper command
differs by more than :data:`GRIP_CHANGE` from the episode's first window: every episode starts
with an open hand) and *fast* (mean translation per step at least :data:`SLOW_SPEED` of the
action bound) give:

============  ========  =========
holding       fast      slow
============  ========  =========
no            reach     align
yes           transport place
============  ========  =========

Tasks whose layout has no gripper or no translation dims get no labels.

>>> import numpy as np
>>> from geoaac_gym.types import ActionLayout
>>> layout = ActionLayout(translation=(0, 1, 2), gripper=3)
>>> chunk = np.array([[1.0, 0, 0, -1]] * 16)   # fast, gripper as at the start (open)
>>> motion_primitive(chunk, layout, start_gripper=-1.0)
'reach'
>>> chunk[:, :3] *= 0.1; chunk[:, 3] = 1.0        # slow, gripper closed
>>> motion_primitive(chunk, layout, start_gripper=-1.0)
'place'
>>> chunk[2:, 3] = -1.0                            # the gripper opens within the window
>>> motion_primitive(chunk, layout, start_gripper=-1.0)
'grasp/release'
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from geoaac_gym.types import ActionLayout

__all__ = [
    "PRIMITIVES",
    "SLOW_SPEED",
    "WINDOW",
    "GRIP_CHANGE",
    "has_primitives",
    "mean_gripper",
    "motion_primitive",
]

#: The labels, in the order reports list them.
PRIMITIVES = ("reach", "align", "grasp/release", "transport", "place")
#: Actions of the chunk that define a decision's primitive.
WINDOW = 4
#: Mean translation per step, as a fraction of the action bound, below which the hand is slow.
#: MetaWorld's scripted experts move at the bound (1) in free space and slow down near targets.
SLOW_SPEED = 0.25
#: A change of the gripper command (action units, range 2) that counts as closing or opening.
#: The experts command 0 / -1 (open) and 0.6 / 1 (closed) in MetaWorld, ±1 in Fetch: which
#: value is "open" differs, so only the change counts.
GRIP_CHANGE = 0.3


def has_primitives(layout: ActionLayout | None) -> bool:
    """Whether decisions of a task with this layout can be labelled (translation and gripper)."""
    return layout is not None and layout.gripper is not None and len(layout.translation) > 0


def mean_gripper(actions: npt.ArrayLike, layout: ActionLayout, window: int = WINDOW) -> float:
    """The mean gripper command over the first ``window`` actions of a chunk (H, D)."""
    return float(np.mean(np.asarray(actions, dtype=np.float64)[:window, layout.gripper]))


def motion_primitive(
    actions: npt.ArrayLike,
    layout: ActionLayout,
    start_gripper: float,
    *,
    window: int = WINDOW,
    slow_speed: float = SLOW_SPEED,
    grip_change: float = GRIP_CHANGE,
) -> str:
    """The primitive (one of :data:`PRIMITIVES`) of a chunk ``actions`` (H, D).

    ``start_gripper``: :func:`mean_gripper` of the episode's first chunk (the open hand).
    """
    if not has_primitives(layout):
        raise ValueError(f"layout {layout!r} has no gripper or no translation dims to label")
    chunk = np.asarray(actions, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] <= layout.gripper:
        raise ValueError(
            f"actions must be (H, D) with D > {layout.gripper} (the gripper index), "
            f"got shape {chunk.shape}"
        )
    head = chunk[:window]
    grip = head[:, layout.gripper]
    if float(grip.max() - grip.min()) > grip_change:
        return "grasp/release"
    holding = abs(float(grip.mean()) - start_gripper) > grip_change
    speed = float(np.mean(np.linalg.norm(head[:, list(layout.translation)], axis=1)))
    fast = speed >= slow_speed
    if holding:
        return "transport" if fast else "place"
    return "reach" if fast else "align"
