"""The :class:`PositionShift` wrapper (spec ``shift-<level>`` of
:mod:`geoaac_gym.envs.perturbations`): initial object and goal positions outside the training
range."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from geoaac_gym.envs.perturbation_common import (
    SALT_SHIFT,
    SUPPORTED_FAMILIES,
    derived_rng,
    env_family,
)
from geoaac_gym.utils.validation import check_number

__all__ = ["PositionShift"]


@contextlib.contextmanager
def _instance_patches(obj: Any, patches: dict[str, Callable[..., Any]]) -> Iterator[None]:
    """Set instance attributes (shadowing methods) for the duration of the block."""
    missing = object()
    saved = {name: obj.__dict__.get(name, missing) for name in patches}
    try:
        for name, fn in patches.items():
            setattr(obj, name, fn)
        yield
    finally:
        for name, old in saved.items():
            if old is missing:
                obj.__dict__.pop(name, None)
            else:
                setattr(obj, name, old)


def _band(t: np.ndarray, low: np.ndarray, high: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Map ``t`` in [0, 1]^n to the band just outside ``[low, high]``, ``extent`` wide per side.

    ``t < 1/2`` lands below (``low - extent * (1 - 2t)``), ``t >= 1/2`` above
    (``high + extent * (2t - 1)``): a uniform ``t`` gives a uniform point of the two bands, each
    side with probability 1/2.
    """
    t = np.clip(t, 0.0, 1.0)
    return np.where(t < 0.5, low - extent * (1.0 - 2.0 * t), high + extent * (2.0 * t - 1.0))


def _outer(env: gym.Env) -> Iterator[gym.Env]:
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


# --- PositionShift -------------------------------------------------------------------------


class PositionShift(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Draws the initial object and goal positions outside the training range, by ``level``.

    Every randomised coordinate is drawn uniformly from a band just outside its training
    range, below or above it with probability 1/2 each; ``level`` sets the band's width as a
    fraction of the range. ``level = 0`` is the unwrapped env, bit for bit. Per family:

    * **MetaWorld**: every coordinate of ``_random_reset_space`` with a positive width; a z
      coordinate only from the band above (below is the table). The task's own draw is mapped
      onto the band, so its rejection loops (push: goal 0.15 m from the object) still apply;
      the observation's goal coordinates are not clipped to the training goal box.
    * **Fetch**: each planar offset of the object and of the goal from the initial gripper
      position, ``|offset|`` in ``[range, (1 + level) * range]``, clipped to the table top
      (less 2.5 cm). FetchReach has no object: only its goal moves.
    * **Reacher-v5**: the target from the annulus ``0.2 <= r <= min(0.2 * (1 + level), 0.21)``
      (0.21 m is the arm's reach).
    * **Pusher-v5**: the cylinder's two coordinates (the goal is fixed, so it is not moved).

    For Fetch, Reacher and Pusher the base env draws its positions as usual and the wrapper
    overwrites them inside the base env's reset, from a generator of its own; MetaWorld's
    draws are the Sawyer env's own, mapped (a rejection loop may then draw a different number
    of times). ``level`` is not capped: large levels can put objects out of the arm's reach.

    Args:
        env: an env whose ``unwrapped`` is a supported base env (one PositionShift per stack).
        level: the width of the shift band, as a fraction of the training range (``>= 0``).

    Example:
        >>> import gymnasium as gym
        >>> env = PositionShift(gym.make("Reacher-v5"), 0.3)
        >>> _ = env.reset(seed=0)
        >>> bool(np.linalg.norm(env.unwrapped.data.qpos[2:4]) > 0.2)  # outside the r=0.2 disk
        True

    Change logs:
        * v0.2.0 - Initially added.
    """

    def __init__(self, env: gym.Env, level: float) -> None:
        level = check_number(level, "PositionShift: level", 0, coerce=True)
        gym.utils.RecordConstructorArgs.__init__(self, level=level)
        gym.Wrapper.__init__(self, env)
        self.level = level
        self.family = env_family(env)
        if self.family is None:
            raise ValueError(
                f"PositionShift: unsupported environment {type(env.unwrapped).__name__}; "
                f"supported: {SUPPORTED_FAMILIES}"
            )
        if any(isinstance(e, PositionShift) for e in _outer(env)):
            raise ValueError("PositionShift: this wrapper stack already has a PositionShift")
        self._rng: np.random.Generator | None = None
        self._seed: int | None = None

    # -- reset --------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if self.level == 0:
            return self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        self._seed, self._rng = seed, None
        patches = getattr(self, f"_patches_{self.family}")(base)
        with _instance_patches(base, patches):
            result = self.env.reset(seed=seed, options=options)
        if self.family == "metaworld":
            self._unclip_metaworld_goal(base)
        return result

    def _episode_rng(self) -> np.random.Generator:
        if self._rng is None:
            self._rng = derived_rng(self.env, SALT_SHIFT, self._seed)
        return self._rng

    # -- MetaWorld ----------------------------------------------------------------------

    def _patches_metaworld(self, base: Any) -> dict[str, Callable[..., Any]]:
        space = base._random_reset_space
        low, high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        width = high - low
        up_only = np.zeros(low.size, dtype=bool)
        if low.size % 3 == 0:
            up_only[2::3] = True
        extent = self.level * width
        sample = type(base)._get_state_rand_vec
        reset_model = type(base).reset_model
        calls = [0]

        def shifted_rand_vec() -> np.ndarray:
            # A frozen task's fixed vector is mapped the same way; once the task rejects it,
            # further candidates come from a generator seeded by it.
            frozen = bool(base._freeze_rand_vec)
            u = np.asarray(sample(base), dtype=np.float64)
            if frozen and calls[0] > 0:  # the task rejected the mapped frozen vector
                entropy = [SALT_SHIFT, calls[0], *u.view(np.uint64).tolist()]
                t = np.random.default_rng(np.random.SeedSequence(entropy)).uniform(size=u.size)
            else:
                t = np.divide(u - low, width, out=np.zeros_like(u), where=width > 0)
            calls[0] += 1
            v = _band(t, low, high, extent)
            v = np.where(up_only, high + extent * np.clip(t, 0.0, 1.0), v)
            v = np.where(width > 0, v, u)
            if not frozen:
                base._last_rand_vec = v
            return v

        def counted_reset_model() -> Any:
            calls[0] = 0
            return reset_model(base)

        return {"_get_state_rand_vec": shifted_rand_vec, "reset_model": counted_reset_model}

    @staticmethod
    def _unclip_metaworld_goal(base: Any) -> None:
        # SawyerXYZEnv.step clips observations to `sawyer_observation_space`, whose last three
        # entries are the training goal box when the goal is observable: widen them to +-inf.
        if base._partially_observable:
            return
        space = base.sawyer_observation_space
        if np.all(np.isinf(space.low[-3:])) and np.all(np.isinf(space.high[-3:])):
            return
        low, high = space.low.copy(), space.high.copy()
        low[-3:], high[-3:] = -np.inf, np.inf
        base.__dict__["sawyer_observation_space"] = gym.spaces.Box(low, high, dtype=np.float64)

    # -- Fetch --------------------------------------------------------------------------

    def _patches_fetch(self, base: Any) -> dict[str, Callable[..., Any]]:
        reset_sim, sample_goal = type(base)._reset_sim, type(base)._sample_goal
        table_low, table_high = _fetch_table_xy(base, margin=0.025)
        level = self.level

        def offsets(half_range: float) -> np.ndarray:
            r = np.full(2, float(half_range))
            return _band(self._episode_rng().uniform(size=2), -r, r, level * r)

        def shifted_reset_sim() -> bool:
            ok = reset_sim(base)
            if ok and base.has_object:
                xy = base.initial_gripper_xpos[:2] + offsets(base.obj_range)
                qpos = base._utils.get_joint_qpos(base.model, base.data, "object0:joint").copy()
                qpos[:2] = np.clip(xy, table_low, table_high)
                base._utils.set_joint_qpos(base.model, base.data, "object0:joint", qpos)
                base._mujoco.mj_forward(base.model, base.data)
            return ok

        def shifted_sample_goal() -> np.ndarray:
            goal = np.array(sample_goal(base), dtype=np.float64)
            center = base.initial_gripper_xpos[:2] + np.broadcast_to(base.target_offset, 3)[:2]
            goal[:2] = np.clip(center + offsets(base.target_range), table_low, table_high)
            return goal

        return {"_reset_sim": shifted_reset_sim, "_sample_goal": shifted_sample_goal}

    # -- Reacher / Pusher ---------------------------------------------------------------

    def _patches_reacher(self, base: Any) -> dict[str, Callable[..., Any]]:
        reset_model = type(base).reset_model
        inner, outer = 0.2, min(0.2 * (1.0 + self.level), 0.21)

        def shifted_reset_model() -> np.ndarray:
            reset_model(base)
            rng = self._episode_rng()
            radius = math.sqrt(rng.uniform(inner**2, outer**2))
            angle = rng.uniform(0.0, 2.0 * math.pi)
            goal = radius * np.array([math.cos(angle), math.sin(angle)])
            qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
            qpos[-2:] = goal
            base.goal = goal
            base.set_state(qpos, qvel)
            return base._get_obs()

        return {"reset_model": shifted_reset_model}

    def _patches_pusher(self, base: Any) -> dict[str, Callable[..., Any]]:
        reset_model = type(base).reset_model
        low, high = np.array([-0.3, -0.2]), np.array([0.0, 0.2])
        extent = self.level * (high - low)

        def shifted_reset_model() -> np.ndarray:
            reset_model(base)
            cylinder = _band(self._episode_rng().uniform(size=2), low, high, extent)
            qpos, qvel = base.data.qpos.copy(), base.data.qvel.copy()
            qpos[-4:-2] = cylinder
            base.cylinder_pos = cylinder
            base.set_state(qpos, qvel)
            return base._get_obs()

        return {"reset_model": shifted_reset_model}


def _fetch_table_xy(base: Any, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The table top's xy extent (less ``margin``) of a Fetch env: body ``table0``'s box geom."""
    model, data = base.model, base.data
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "table0")
    if body < 0:
        return np.full(2, -np.inf), np.full(2, np.inf)
    geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == body]
    center = data.xpos[body][:2] + (model.geom_pos[geoms[0]][:2] if geoms else 0.0)
    half = model.geom_size[geoms[0]][:2] if geoms else np.full(2, np.inf)
    return center - half + margin, center + half - margin
