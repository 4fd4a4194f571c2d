"""The :class:`ObjectDisturbance` wrapper (spec ``disturb-<prob>-<magnitude>`` of
:mod:`geoaac_gym.envs.perturbations`): the task object jumps mid-episode."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, SupportsFloat, cast

import gymnasium as gym
import mujoco
import numpy as np

from geoaac_gym.envs.perturbation_common import (
    SALT_DISTURB,
    SUPPORTED_FAMILIES,
    derived_rng,
    env_family,
    task_label,
)
from geoaac_gym.utils.validation import check_number

__all__ = ["OBJECT_DISTURBANCE_METAWORLD_TASKS", "ObjectDisturbance"]


#: MetaWorld tasks whose task object can be displaced, and how: ``("free", body)`` for an
#: object on a free joint, ``("slides", (x_joint, y_joint))`` for one on two planar slide
#: joints. Every other task raises at construction: its object is articulated or fixed (door,
#: drawer, window, button, faucet, handle, lever, dial, coffee-button), held in a fixture
#: (disassemble, peg-unplug-side, pick-out-of-hole: a jump would go through the fixture), or
#: not the task's subject (reach, reach-wall: the puck is a distractor).
OBJECT_DISTURBANCE_METAWORLD_TASKS: dict[str, tuple[str, Any]] = {
    **{
        task: ("free", body)
        for task, body in (
            ("assembly-v3", "RoundNut"),
            ("basketball-v3", "bsktball"),
            ("bin-picking-v3", "obj"),
            ("box-close-v3", "boxbodytop"),
            ("coffee-pull-v3", "obj"),
            ("coffee-push-v3", "obj"),
            ("hammer-v3", "hammerbody"),
            ("hand-insert-v3", "obj"),
            ("peg-insert-side-v3", "peg"),
            ("pick-place-v3", "obj"),
            ("pick-place-wall-v3", "obj"),
            ("push-v3", "obj"),
            ("push-back-v3", "obj"),
            ("push-wall-v3", "obj"),
            ("shelf-place-v3", "obj"),
            ("soccer-v3", "soccer_ball"),
            ("stick-pull-v3", "stick"),
            ("stick-push-v3", "stick"),
            ("sweep-v3", "obj"),
            ("sweep-into-v3", "obj"),
        )
    },
    **{
        task: ("slides", ("goal_slidex", "goal_slidey"))
        for task in (
            "plate-slide-v3",
            "plate-slide-back-v3",
            "plate-slide-back-side-v3",
            "plate-slide-side-v3",
        )
    },
}


@dataclass
class _PlanarHandle:
    """Moves one body in the world xy plane through its joints' qpos."""

    body: int
    qpos_index: np.ndarray  # the two qpos entries that move it
    joints: tuple[int, ...] = field(default=())  # slide joints (world axes read from data)

    @classmethod
    def free(cls, model: Any, body_name: str) -> _PlanarHandle:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body_name)
        for j in range(model.njnt):
            if model.jnt_bodyid[j] == body and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                adr = int(model.jnt_qposadr[j])
                return cls(body=body, qpos_index=np.array([adr, adr + 1]))
        raise ValueError(f"body {body_name!r} has no free joint")

    @classmethod
    def slides(cls, model: Any, joint_names: tuple[str, str]) -> _PlanarHandle:
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names]
        if min(ids) < 0 or any(model.jnt_type[j] != mujoco.mjtJoint.mjJNT_SLIDE for j in ids):
            raise ValueError(f"no slide joints {joint_names}")
        index = np.array([int(model.jnt_qposadr[j]) for j in ids])
        return cls(body=int(model.jnt_bodyid[ids[0]]), qpos_index=index, joints=tuple(ids))

    def displace(self, model: Any, data: Any, offset: np.ndarray) -> None:
        if self.joints:  # world xy of each slide axis: solve axes @ dq = offset
            axes = np.stack([data.xaxis[j][:2] for j in self.joints], axis=1)
            delta = np.linalg.solve(axes, offset)
        else:
            delta = offset
        data.qpos[self.qpos_index] += delta
        mujoco.mj_forward(model, data)

    def xy(self, data: Any) -> np.ndarray:
        return np.array(data.xpos[self.body][:2], dtype=np.float64)


def _disturbance_handle(env: gym.Env) -> _PlanarHandle:
    family, base = env_family(env), cast(Any, env.unwrapped)
    label = task_label(env)
    none = ValueError(f"ObjectDisturbance: {label} has no free object to displace")
    if family == "metaworld":
        entry = OBJECT_DISTURBANCE_METAWORLD_TASKS.get(label)
        if entry is None:
            raise ValueError(
                f"ObjectDisturbance: {label} has no free object to displace (supported "
                f"MetaWorld tasks: {', '.join(sorted(OBJECT_DISTURBANCE_METAWORLD_TASKS))})"
            )
        kind, name = entry
        builder = _PlanarHandle.free if kind == "free" else _PlanarHandle.slides
        return builder(base.model, name)
    if family == "fetch":
        if not base.has_object:
            raise none
        joint = mujoco.mj_name2id(base.model, mujoco.mjtObj.mjOBJ_JOINT, "object0:joint")
        return _PlanarHandle.free(
            base.model,
            mujoco.mj_id2name(
                base.model, mujoco.mjtObj.mjOBJ_BODY, int(base.model.jnt_bodyid[joint])
            ),
        )
    if family == "reacher":
        return _PlanarHandle.slides(base.model, ("target_x", "target_y"))
    if family == "pusher":
        return _PlanarHandle.slides(base.model, ("obj_slidex", "obj_slidey"))
    raise ValueError(
        f"ObjectDisturbance: unsupported environment {type(base).__name__}; supported: {SUPPORTED_FAMILIES}"
    )


class ObjectDisturbance(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Moves the task object by ``magnitude`` metres, with probability ``prob`` per step.

    At the start of a ``step``, before the action, the object's planar (world xy) position is
    moved by an offset of norm ``magnitude`` in a uniformly random direction (height,
    orientation and velocities kept); the inner ``step`` then runs as usual. Collisions are
    not checked: a jump can land the object in a wall or off the table. ``info["disturbance"]``
    is the offset applied at that step (``[0, 0]`` when none) and ``info["disturbed"]``
    whether it fired (set at reset too). ``prob = 0`` gives the unwrapped episode.

    The object: the MetaWorld tasks of :data:`OBJECT_DISTURBANCE_METAWORLD_TASKS`; Fetch
    Push/PickAndPlace/Slide's block; Pusher-v5's cylinder; Reacher-v5's target.

    Args:
        env: an env whose ``unwrapped`` is a supported base env with a movable object.
        prob: the probability, per step, of a displacement (``0 <= prob <= 1``).
        magnitude: the displacement's length in metres (``>= 0``).

    Raises:
        ValueError: the env has nothing to displace (FetchReach, articulated MetaWorld tasks,
            ...) or is not supported.

    Example:
        >>> import gymnasium as gym
        >>> env = ObjectDisturbance(gym.make("Pusher-v5"), prob=1.0, magnitude=0.05)
        >>> _ = env.reset(seed=0)
        >>> _, _, _, _, info = env.step(env.action_space.sample())
        >>> info["disturbed"], round(float(np.linalg.norm(info["disturbance"])), 6)
        (True, 0.05)

    Change logs:
        * v0.2.0 - Initially added.
    """

    def __init__(self, env: gym.Env, prob: float, magnitude: float) -> None:
        prob = check_number(prob, "ObjectDisturbance: prob", 0, 1, coerce=True)
        magnitude = check_number(magnitude, "ObjectDisturbance: magnitude", 0, coerce=True)
        gym.utils.RecordConstructorArgs.__init__(self, prob=prob, magnitude=magnitude)
        gym.Wrapper.__init__(self, env)
        self.prob, self.magnitude = prob, magnitude
        self._handle = _disturbance_handle(env)
        self._rng: np.random.Generator | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._rng = derived_rng(self.env, SALT_DISTURB, seed)
        info = dict(info)
        info["disturbance"], info["disturbed"] = np.zeros(2), False
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._rng is None:
            self._rng = derived_rng(self.env, SALT_DISTURB, None)
        fire, turn = self._rng.random(2)  # drawn whether or not it fires: reproducible episodes
        offset = np.zeros(2)
        disturbed = bool(fire < self.prob)
        if disturbed:
            angle = 2.0 * math.pi * turn
            offset = self.magnitude * np.array([math.cos(angle), math.sin(angle)])
            base: Any = self.env.unwrapped
            self._handle.displace(base.model, base.data, offset)
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["disturbance"], info["disturbed"] = offset, disturbed
        return obs, reward, terminated, truncated, info

    def object_xy(self) -> np.ndarray:
        """The world xy of the object this wrapper displaces (its body origin)."""
        return self._handle.xy(cast(Any, self.env.unwrapped).data)
