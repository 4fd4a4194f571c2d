"""The :class:`PositionShift` wrapper: initial object and goal positions outside the training
range, in a band whose width is set by ``level``.

One of the perturbations of :mod:`geoaac_gym.envs.perturbations` (spec ``shift-<level>``);
see there for the supported envs and how its generator is seeded.

>>> import gymnasium as gym
>>> env = PositionShift(gym.make("Reacher-v5"), 0.3)
>>> _ = env.reset(seed=0)
>>> bool(np.linalg.norm(env.unwrapped.data.qpos[2:4]) > 0.2)  # target outside the r=0.2 disk
True
"""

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


class PositionShift(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Initial object and goal positions drawn outside the training range, by ``level``.

    ``level = 0`` is the unwrapped env, bit for bit (the wrapper does nothing). For
    ``level > 0`` every randomised coordinate is drawn uniformly from the band just outside its
    training interval -- below or above it with probability 1/2 each -- so that the point lies
    outside the training range in *every* randomised coordinate. Per family:

    * **MetaWorld** (``rand_vec`` uniform on ``_random_reset_space = [low, high]``): each
      coordinate of positive width ``w = high - low`` is drawn from
      ``[low - level*w, low) U [high, high + level*w]``; the z coordinate of each xyz triple
      only from the band above (below the training range is the table, or under it); zero-width
      coordinates stay as they are. The draw is MetaWorld's own: the task's
      ``_get_state_rand_vec`` is called as usual (same generator, same draws per call) and
      its uniform result ``u`` is mapped through ``t = (u - low) / w`` onto the band, so the
      task's own rejection loops (e.g. push: goal at least 0.15 m from the object) apply to
      the shifted positions, and the rest of the reset is untouched. Objects, goals and
      articulated fixtures (doors, drawers, ...) are all moved this way, as each task derives
      them from ``rand_vec``. Goal coordinates in the observation are no longer clipped to
      the training goal box (the Sawyer env clips observations to its ``goal_space``).
      With a frozen task (``_freeze_rand_vec=True``) the task's fixed vector is mapped the
      same way; if the task rejects it, further candidates come from a generator seeded by it.
    * **Fetch** (object offset from the initial gripper position uniform on
      ``[-obj_range, obj_range]^2``, goal offset on ``[-target_range, target_range]`` per axis):
      each planar offset coordinate of the object and of the goal gets
      ``|offset| in [range, (1 + level) * range]`` with a random sign, then is clipped to the
      table top (less 2.5 cm); heights are as the env draws them (table height, or in the air
      for PickAndPlace/Reach). FetchReach has no object: only its goal moves.
    * **Reacher-v5** (target uniform in the disk of radius 0.2): the target is drawn
      uniformly (by area, uniform angle) from the annulus
      ``0.2 <= r <= min(0.2 * (1 + level), 0.21)``; 0.21 m is the arm's reach, so levels above
      0.05 all give the ring [0.2, 0.21].
    * **Pusher-v5** (``cylinder_pos`` uniform on ``[-0.3, 0] x [-0.2, 0.2]``, in the env's
      own coordinates; the goal is fixed at the origin, so it is not shifted): each of the two
      coordinates from the band ``level * width`` wide just outside its interval.

    For Fetch/Reacher/Pusher the base env draws its positions as usual (so its generator and
    everything else it draws -- arm pose, velocities -- is unchanged) and the wrapper then
    overwrites the object/goal, inside the base env's reset, with a draw from its own
    generator (see :mod:`~geoaac_gym.envs.perturbations`), so every wrapper in between sees the shifted state.
    Large levels can put objects out of the arm's reach; ``level`` is not capped.

    Args:
        env: an env whose ``unwrapped`` is a supported base env.
        level: the width of the shift band, as a fraction of the training range (see above).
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

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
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
