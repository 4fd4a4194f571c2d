"""The task catalogue and the one parser of task names (core: no MuJoCo is imported here).

A task is ``<family>/<env>``: ``metaworld/push-v3``, ``robotics/FetchPush-v4``,
``mujoco/Pusher-v5``. A name may append ``@`` specs: env perturbations
(``@shift-0.3``, built by :mod:`geoaac_gym.envs.perturbations`) and at most one latency
suffix (``@delay-4`` / ``@async-4``), which is execution semantics of the chunked wrapper,
not of the env. Suites name lists of tasks (``metaworld-mt10``) and take the same suffixes.

This module owns the *names*: what tasks and suites exist, their episode limits and action
layouts, and how a name splits. :mod:`geoaac_gym.envs.registry` builds the envs. The task ids
are registered with Gymnasium by string entry point, so ``import geoaac_gym`` followed by
``gym.make("metaworld/push-v3")`` imports MetaWorld only when the env is made.

>>> name = TaskName.parse("metaworld/push-v3@shift-0.3@async-4")
>>> name.base, name.perturbations, name.latency
('metaworld/push-v3', ('shift-0.3',), Latency(delay=4, mode='async'))
>>> name.latency.suffix, str(name)
('async-4', 'metaworld/push-v3@shift-0.3@async-4')
>>> task_spec("robotics/FetchPush-v4@shift-0.2").max_episode_steps
50
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from typing import Any

import gymnasium as gym

from geoaac_gym.types import ActionLayout

__all__ = [
    "FAMILIES",
    "FETCH_TASKS",
    "LATENCY_FORMS",
    "LATENCY_SPEC",
    "Latency",
    "TaskName",
    "METAWORLD_MT10",
    "METAWORLD_MT50",
    "METAWORLD_DESCRIPTIONS",
    "MUJOCO_TASKS",
    "SUITES",
    "TASKS",
    "TaskSpec",
    "latency_error",
    "register_tasks",
    "split_latency",
    "split_name",
    "task_description",
    "task_layout",
    "task_spec",
]

#: The ten MT10 tasks, in MetaWorld's order.
METAWORLD_MT10 = (
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
)  # fmt: skip  # a table of task names, several a line

#: All fifty MetaWorld v3 tasks (MT50), as in ``metaworld.MT50().train_classes``.
METAWORLD_MT50 = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3",
    "door-lock-v3", "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3",
    "drawer-open-v3", "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3",
    "handle-press-v3", "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3",
    "pick-place-wall-v3", "pick-out-of-hole-v3", "pick-place-v3", "plate-slide-v3",
    "plate-slide-side-v3", "plate-slide-back-v3", "plate-slide-back-side-v3", "peg-insert-side-v3",
    "peg-unplug-side-v3", "soccer-v3", "stick-push-v3", "stick-pull-v3", "push-v3",
    "push-wall-v3", "push-back-v3", "reach-v3", "reach-wall-v3", "shelf-place-v3",
    "sweep-into-v3", "sweep-v3", "window-open-v3", "window-close-v3",
)  # fmt: skip  # a table of task names, several a line

FETCH_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4")
MUJOCO_TASKS = ("Reacher-v5", "Pusher-v5")
FAMILIES = ("metaworld", "robotics", "mujoco")

#: A latency suffix (``@delay-4``, ``@async-4``): execution semantics of the chunked wrapper,
#: not an env perturbation; :func:`geoaac_gym.make` applies it, ``make_env`` refuses it.
LATENCY_SPEC = re.compile(r"^(delay|async|rtc)-(\d+)$")

#: The latency suffixes' forms (quoted in the errors for a bad ``@`` suffix).
LATENCY_FORMS: tuple[str, ...] = (
    "'delay-<d>' (d >= 0 control steps of inference latency, holding still, e.g. 'delay-4')",
    "'async-<d>' (d >= 0, executing the previous chunk meanwhile, e.g. 'async-4')",
    "'rtc-<d>' (async, with the next chunk guided to continue the previous one, e.g. 'rtc-4')",
)

# What a latency suffix with a wrong value looks like: "delay--1", "async-x", "delay".
_LATENCY_LIKE = re.compile(r"^\s*(delay|async|rtc)(-|\s*$)", re.IGNORECASE)


def latency_error(spec: str) -> str | None:
    """The error for ``spec`` if it is a latency suffix with a wrong value, else ``None``.

    >>> latency_error("delay--1").split(". ")[0]
    "invalid latency suffix 'delay--1': write 'delay-<d>', 'async-<d>' or 'rtc-<d>' (lower case) with d an integer >= 0"
    >>> latency_error("delay-4") is latency_error("shift-0.3") is None
    True
    """
    if not isinstance(spec, str) or LATENCY_SPEC.match(spec) or not _LATENCY_LIKE.match(spec):
        return None
    return (
        f"invalid latency suffix {spec!r}: write 'delay-<d>', 'async-<d>' or 'rtc-<d>' (lower case) with d "
        f"an integer >= 0. Latency suffixes, at most one per task name: {'; '.join(LATENCY_FORMS)}"
    )


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """What the catalogue knows about one task."""

    name: str  #: "metaworld/push-v3"
    family: str  #: "metaworld" | "robotics" | "mujoco"
    env_name: str  #: the family's own name: "push-v3", "FetchPush-v4", "Pusher-v5"
    max_episode_steps: int  #: the default episode limit
    layout: ActionLayout  #: action layout, without bounds (the env's space gives them)
    dict_obs: bool = False  #: observations are dicts (Fetch)


def _spec(family: str, env_name: str) -> TaskSpec:
    if family == "metaworld":
        return TaskSpec(f"metaworld/{env_name}", family, env_name, 500, ActionLayout(gripper=3))
    if family == "robotics":
        return TaskSpec(
            f"robotics/{env_name}", family, env_name, 50, ActionLayout(gripper=3), dict_obs=True
        )
    # Joint-torque tasks have no Cartesian delta: every torque dim counts as "translation".
    torques = 2 if env_name.startswith("Reacher") else 7
    steps = 50 if env_name.startswith("Reacher") else 100
    return TaskSpec(
        f"mujoco/{env_name}",
        family,
        env_name,
        steps,
        ActionLayout(translation=tuple(range(torques))),
    )


#: Every task by name.
TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        *(_spec("metaworld", n) for n in METAWORLD_MT50),
        *(_spec("robotics", n) for n in FETCH_TASKS),
        *(_spec("mujoco", n) for n in MUJOCO_TASKS),
    )
}

#: Named suites: lists of task names.
SUITES: dict[str, tuple[str, ...]] = {
    "metaworld-mt10": tuple(f"metaworld/{n}" for n in METAWORLD_MT10),
    "metaworld-mt50": tuple(f"metaworld/{n}" for n in METAWORLD_MT50),
    "fetch": tuple(f"robotics/{n}" for n in FETCH_TASKS),
    "mujoco": tuple(f"mujoco/{n}" for n in MUJOCO_TASKS),
}


def split_name(name: str) -> tuple[str, tuple[str, ...]]:
    """``"metaworld/push-v3@shift-0.3@obsnoise-0.01"`` -> ``("metaworld/push-v3", ("shift-0.3", ...))``."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a task or suite name must be a non-empty string, got {name!r}")
    base, *specs = name.split("@")
    if any(not p for p in specs):
        raise ValueError(f"empty perturbation in {name!r}: write 'task@shift-0.3'")
    return base, tuple(specs)


def split_latency(specs: tuple[str, ...]) -> tuple[tuple[str, ...], dict[str, Any]]:
    """Separate ``delay-<d>`` / ``async-<d>`` / ``rtc-<d>`` from the env perturbations of a
    task name."""
    rest: list[str] = []
    latency: dict[str, Any] = {}
    for spec in specs:
        match = LATENCY_SPEC.match(spec)
        if match is None:
            error = latency_error(spec)
            if error is not None:
                raise ValueError(error)
            rest.append(spec)
            continue
        if latency:
            raise ValueError(f"a task name takes one latency suffix, got two: {specs!r}")
        mode = "hold" if match.group(1) == "delay" else match.group(1)
        latency = {"inference_delay": int(match.group(2)), "delay_mode": mode}
    return tuple(rest), latency


@dataclasses.dataclass(frozen=True)
class Latency:
    """A task name's latency suffix: ``delay-<d>`` (``mode="hold"``), ``async-<d>``, ``rtc-<d>``."""

    delay: int
    mode: str

    @property
    def suffix(self) -> str:
        return f"{'delay' if self.mode == 'hold' else self.mode}-{self.delay}"

    def wrapper_kwargs(self) -> dict[str, Any]:
        """The :class:`~geoaac_gym.ChunkedExecutionWrapper` arguments it stands for."""
        return {"inference_delay": self.delay, "delay_mode": self.mode}


@dataclasses.dataclass(frozen=True)
class TaskName:
    """A task (or suite) name, parsed once: its base, env perturbations and latency."""

    base: str  #: "metaworld/push-v3" (or a suite, "metaworld-mt10")
    perturbations: tuple[str, ...] = ()  #: ("shift-0.3",), in the name's order
    latency: Latency | None = None

    @classmethod
    def parse(cls, name: str) -> TaskName:
        """The parts of ``name``; a malformed latency suffix is a ``ValueError``."""
        base, suffixes = split_name(name)
        perturbations, latency = split_latency(suffixes)
        if not latency:
            return cls(base, perturbations)
        return cls(base, perturbations, Latency(latency["inference_delay"], latency["delay_mode"]))

    def __str__(self) -> str:
        suffixes = [*self.perturbations, *(() if self.latency is None else (self.latency.suffix,))]
        return "@".join([self.base, *suffixes])


def unknown_task_message(base: str) -> str:
    """The error for an unknown task name, with the closest known names."""
    close = difflib.get_close_matches(base, TASKS, n=3)
    hint = f" Did you mean {' or '.join(close)}?" if close else ""
    families = ", ".join(f"{f}/..." for f in FAMILIES)
    return (
        f"unknown task {base!r}; tasks are {families} — e.g. metaworld/push-v3, "
        f"robotics/FetchPush-v4, mujoco/Pusher-v5.{hint} All: {', '.join(TASKS)}"
    )


def task_spec(name: str) -> TaskSpec:
    """The :class:`TaskSpec` of a task (``@`` suffixes are allowed and ignored)."""
    base, _ = split_name(name)
    if base not in TASKS:
        raise ValueError(unknown_task_message(base))
    return TASKS[base]


#: A language description of every MetaWorld task (the ``task`` string of a vision-language
#: policy). Data: LeRobot's MetaWorld table (``TASK_DESCRIPTIONS`` in lerobot 0.6.1's
#: ``lerobot/envs/metaworld_config.json``), copied verbatim so that a policy trained on
#: LeRobot's MetaWorld datasets is prompted with the strings it was trained with.
METAWORLD_DESCRIPTIONS: dict[str, str] = {
    "assembly-v3": "Pick up a nut and place it onto a peg",
    "basketball-v3": "Dunk the basketball into the basket",
    "bin-picking-v3": "Grasp the puck from one bin and place it into another bin",
    "box-close-v3": "Grasp the cover and close the box with it",
    "button-press-topdown-v3": "Press a button from the top",
    "button-press-topdown-wall-v3": "Bypass a wall and press a button from the top",
    "button-press-v3": "Press a button",
    "button-press-wall-v3": "Bypass a wall and press a button",
    "coffee-button-v3": "Push a button on the coffee machine",
    "coffee-pull-v3": "Pull a mug from a coffee machine",
    "coffee-push-v3": "Push a mug under a coffee machine",
    "dial-turn-v3": "Rotate a dial 180 degrees",
    "disassemble-v3": "Pick a nut out of a peg",
    "door-close-v3": "Close a door with a revolving joint",
    "door-lock-v3": "Lock the door by rotating the lock clockwise",
    "door-open-v3": "Open a door with a revolving joint",
    "door-unlock-v3": "Unlock the door by rotating the lock counter-clockwise",
    "hand-insert-v3": "Insert the gripper into a hole",
    "drawer-close-v3": "Push and close a drawer",
    "drawer-open-v3": "Open a drawer",
    "faucet-open-v3": "Rotate the faucet counter-clockwise",
    "faucet-close-v3": "Rotate the faucet clockwise",
    "hammer-v3": "Hammer a screw on the wall",
    "handle-press-side-v3": "Press a handle down sideways",
    "handle-press-v3": "Press a handle down",
    "handle-pull-side-v3": "Pull a handle up sideways",
    "handle-pull-v3": "Pull a handle up",
    "lever-pull-v3": "Pull a lever down 90 degrees",
    "peg-insert-side-v3": "Insert a peg sideways",
    "pick-place-wall-v3": "Pick a puck, bypass a wall and place the puck",
    "pick-out-of-hole-v3": "Pick up a puck from a hole",
    "reach-v3": "Reach a goal position",
    "push-back-v3": "Push the puck to a goal",
    "push-v3": "Push the puck to a goal",
    "pick-place-v3": "Pick and place a puck to a goal",
    "plate-slide-v3": "Slide a plate into a cabinet",
    "plate-slide-side-v3": "Slide a plate into a cabinet sideways",
    "plate-slide-back-v3": "Get a plate from the cabinet",
    "plate-slide-back-side-v3": "Get a plate from the cabinet sideways",
    "peg-unplug-side-v3": "Unplug a peg sideways",
    "soccer-v3": "Kick a soccer into the goal",
    "stick-push-v3": "Grasp a stick and push a box using the stick",
    "stick-pull-v3": "Grasp a stick and pull a box with the stick",
    "push-wall-v3": "Bypass a wall and push a puck to a goal",
    "reach-wall-v3": "Bypass a wall and reach a goal",
    "shelf-place-v3": "Pick and place a puck onto a shelf",
    "sweep-into-v3": "Sweep a puck into a hole",
    "sweep-v3": "Sweep a puck off the table",
    "window-open-v3": "Push and open a window",
    "window-close-v3": "Push and close a window",
}

#: Fetch and Gymnasium MuJoCo tasks: ours, in the same style (Gymnasium-Robotics' and
#: Gymnasium's documentation of each task's goal).
_OTHER_DESCRIPTIONS: dict[str, str] = {
    "FetchReach-v4": "Move the gripper to a target position",
    "FetchPush-v4": "Push the block to a target position on the table",
    "FetchPickAndPlace-v4": "Pick up the block and place it at a target position",
    "FetchSlide-v4": "Slide the puck across the table to a target position",
    "Reacher-v5": "Move the fingertip of the arm to the target",
    "Pusher-v5": "Push the cylinder to the goal position with the arm",
}


def task_description(name: str) -> str:
    """The language description of a task (``@`` suffixes are allowed and ignored): what a
    language-conditioned policy is told.

    >>> task_description("metaworld/push-v3@shift-0.2")
    'Push the puck to a goal'
    >>> task_description("robotics/FetchReach-v4")
    'Move the gripper to a target position'
    """
    spec = task_spec(name)
    if spec.family == "metaworld":
        return METAWORLD_DESCRIPTIONS[spec.env_name]
    return _OTHER_DESCRIPTIONS[spec.env_name]


def task_layout(name: str) -> ActionLayout:
    """The task's :class:`~geoaac_gym.types.ActionLayout` (bounds are the action space's)."""
    return task_spec(name).layout


def register_tasks() -> None:
    """Register every task name with Gymnasium: ``gym.make("metaworld/push-v3")`` (idempotent).

    The entry point is a string: nothing of :mod:`geoaac_gym.envs` is imported until an env
    is made.
    """
    for name, spec in TASKS.items():
        if name not in gym.registry:
            gym.register(
                id=name,
                entry_point="geoaac_gym.envs.registry:make_env",
                kwargs={"task": name, "time_limit": False},
                max_episode_steps=spec.max_episode_steps,
                disable_env_checker=True,
                order_enforce=False,
            )
