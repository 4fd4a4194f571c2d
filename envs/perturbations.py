"""Perturbation wrappers: out-of-range initial positions, mid-episode object pushes, noise.

Four :class:`gymnasium.Wrapper` classes, each with one strength parameter, that work on top of
any wrapper stack whose ``env.unwrapped`` is one of the supported base envs:

* :class:`PositionShift` (``level``) -- where the object and goal start: outside the training
  range, in a band whose width is set by ``level`` (the analogue of LIBERO-Pro's
  Shift-0.2/0.3/0.4); family-specific, see the class docstring.
* :class:`ObjectDisturbance` (``prob``, ``magnitude``) -- the task object's position
  mid-episode: each step, with probability ``prob``, a planar jump of ``magnitude`` metres.
* :class:`ObservationNoise` (``std``) -- the observation the agent sees: ``+ N(0, std^2)``.
* :class:`ActionNoise` (``std``) -- the action the env executes:
  ``clip(a + N(0, std^2), low, high)``.

Supported base envs (found by the type of ``env.unwrapped``): MetaWorld v3 Sawyer tasks
(``metaworld.sawyer_xyz_env.SawyerXYZEnv``), Gymnasium-Robotics Fetch with the ``mujoco``
bindings (``MujocoFetchEnv``: FetchReach/Push/PickAndPlace/Slide-v4), Gymnasium MuJoCo
``Reacher-v5`` and ``Pusher-v5``. The noise wrappers work on any env with a Box observation
(or a dict observation with an ``"observation"`` key) / a Box action space.

**Reproducibility.** No wrapper draws from the base env's generator, so the base env's own
random stream (initial arm pose, velocities, ...) is what it would be without the wrapper
(the one exception: MetaWorld's PositionShift maps the Sawyer env's own position draws, and
a task's rejection loop may then draw a different number of times). Each wrapper's own
generator is re-derived at every reset from the state of ``env.unwrapped.np_random`` during
or right after the base env's reset (read, never drawn from), and from the ``seed`` passed
to ``reset``, if any. Hence whatever seeds the base env (``reset(seed=s)`` for Gymnasium
envs; ``env.unwrapped.seed(s)`` with ``seeded_rand_vec=True`` for MetaWorld, as
:class:`~geoaac_gym.envs.registry.MetaWorldSeeding` does) also fixes the perturbation: the
same seed gives the same perturbed episode, on a fresh or a reused env.

**Variant names.** :func:`parse_perturbation` turns a spec string into a callable
``env -> wrapped env``; the registry uses it for task names such as
``metaworld/push-v3@shift-0.3`` (several specs are joined with ``@`` there; here
:func:`apply_perturbations` takes a list, or a ``+``-joined string). Valid forms:

* ``shift-<level>`` -- :class:`PositionShift` (``level >= 0``), e.g. ``shift-0.3``;
* ``disturb-<prob>-<magnitude>`` -- :class:`ObjectDisturbance` (``0 <= prob <= 1``,
  ``magnitude >= 0`` metres), e.g. ``disturb-0.02-0.05``;
* ``obsnoise-<std>`` -- :class:`ObservationNoise` (``std >= 0``), e.g. ``obsnoise-0.01``;
* ``actnoise-<std>`` -- :class:`ActionNoise` (``std >= 0``), e.g. ``actnoise-0.1``.

>>> import gymnasium as gym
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

import contextlib
import math
import re
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from geoaac_gym.tasks import LATENCY_FORMS, LATENCY_SPEC, latency_error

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

# Salts that keep the generators of different wrappers on one env independent.
_SALT_SHIFT, _SALT_DISTURB, _SALT_OBS, _SALT_ACT = 0x5B1F7, 0xD157B, 0x0B5E5, 0xAC7E5

_FAMILIES = "MetaWorld v3 Sawyer tasks, Fetch*-v4 (mujoco bindings), Reacher-v5, Pusher-v5"


# --- family detection ----------------------------------------------------------------------


def _module_class(module: str, name: str) -> type | None:
    # A base env of a family can only exist if the family's module was imported: look the
    # class up without importing (importing metaworld / gymnasium_robotics costs ~0.5 s).
    mod = sys.modules.get(module)
    return getattr(mod, name, None) if mod is not None else None


def env_family(env: gym.Env) -> str | None:
    """The family of ``env.unwrapped``: ``"metaworld"``, ``"fetch"``, ``"reacher"``,
    ``"pusher"``, or ``None`` for any other env."""
    base = env.unwrapped
    for family, module, name in (
        ("metaworld", "metaworld.sawyer_xyz_env", "SawyerXYZEnv"),
        ("fetch", "gymnasium_robotics.envs.fetch.fetch_env", "MujocoFetchEnv"),
        ("reacher", "gymnasium.envs.mujoco.reacher_v5", "ReacherEnv"),
        ("pusher", "gymnasium.envs.mujoco.pusher_v5", "PusherEnv"),
    ):
        cls = _module_class(module, name)
        if cls is not None and isinstance(base, cls):
            return family
    return None


def _metaworld_task_name(base: Any) -> str:
    from metaworld import env_dict

    for name, cls in env_dict.ALL_V3_ENVIRONMENTS.items():
        if type(base) is cls:
            return name
    for name, cls in env_dict.ALL_V3_ENVIRONMENTS.items():
        if isinstance(base, cls):
            return name
    return type(base).__name__


def _task_label(env: gym.Env) -> str:
    base = env.unwrapped
    if env_family(env) == "metaworld":
        return _metaworld_task_name(base)
    spec = getattr(base, "spec", None)
    return spec.id if spec is not None else type(base).__name__


# --- shared helpers ------------------------------------------------------------------------


def _check_number(owner: str, name: str, value: Any, *, upper: float | None = None) -> float:
    """``value`` as a finite float ``>= 0`` (and ``<= upper``), else a ValueError naming it."""
    bound = f"in [0, {upper:g}]" if upper is not None else ">= 0"
    try:
        if isinstance(value, (bool, np.bool_)):
            raise TypeError
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}: {name} must be a real number {bound}, got {value!r}") from None
    if not math.isfinite(number) or number < 0 or (upper is not None and number > upper):
        raise ValueError(f"{owner}: {name} must be a finite number {bound}, got {value!r}")
    return number


def _state_ints(state: Any) -> Iterator[int]:
    """The integers of a bit generator's state dict, in a fixed order."""
    if isinstance(state, dict):
        for key in sorted(state):
            yield from _state_ints(state[key])
    elif isinstance(state, (bool, np.bool_)):
        yield int(state)
    elif isinstance(state, (int, np.integer)):
        yield int(state) % (1 << 128)
    elif isinstance(state, np.ndarray):
        yield from (int(v) for v in state.ravel().tolist())


def _derived_rng(env: gym.Env, salt: int, seed: int | None) -> np.random.Generator:
    """A generator fixed by the base env's generator state (read, never drawn from) and ``seed``."""
    state = env.unwrapped.np_random.bit_generator.state
    entropy = [salt, 0 if seed is None else 1, 0 if seed is None else int(seed) % (1 << 64)]
    return np.random.default_rng(np.random.SeedSequence(entropy + list(_state_ints(state))))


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
    generator (see the module docstring), so every wrapper in between sees the shifted state.
    Large levels can put objects out of the arm's reach; ``level`` is not capped.

    Args:
        env: an env whose ``unwrapped`` is a supported base env.
        level: the width of the shift band, as a fraction of the training range (see above).
    """

    def __init__(self, env: gym.Env, level: float) -> None:
        level = _check_number("PositionShift", "level", level)
        gym.utils.RecordConstructorArgs.__init__(self, level=level)
        gym.Wrapper.__init__(self, env)
        self.level = level
        self.family = env_family(env)
        if self.family is None:
            raise ValueError(
                f"PositionShift: unsupported environment {type(env.unwrapped).__name__}; "
                f"supported: {_FAMILIES}"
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
            self._rng = _derived_rng(self.env, _SALT_SHIFT, self._seed)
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
                entropy = [_SALT_SHIFT, calls[0], *u.view(np.uint64).tolist()]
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


# --- ObjectDisturbance ---------------------------------------------------------------------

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
    family, base = env_family(env), env.unwrapped
    label = _task_label(env)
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
        f"ObjectDisturbance: unsupported environment {type(base).__name__}; supported: {_FAMILIES}"
    )


class ObjectDisturbance(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The task object jumps mid-episode: tests closed-loop recovery.

    At the start of every ``step`` (before the action is applied), with probability ``prob``
    the task object is moved by a planar (world xy) offset of norm exactly ``magnitude`` metres
    in a uniformly random direction: its position coordinates in ``qpos`` are changed (height,
    orientation and velocities are kept) and ``mj_forward`` is called; then the inner ``step``
    runs as usual, so the returned observation shows the displaced object after one step of
    physics. Collisions are not checked: a jump can land the object in a wall or off the table.
    ``info["disturbance"]`` is the offset applied at that step (``[0, 0]`` when none) and
    ``info["disturbed"]`` whether it fired (both also set at reset, to zero/False).

    Each step draws two numbers from the wrapper's own generator (see the module docstring),
    whether or not it fires, so episodes are reproducible and ``prob = 0`` never displaces
    anything (the episode equals the unwrapped one).

    The object, per family: MetaWorld -- the tasks of :data:`OBJECT_DISTURBANCE_METAWORLD_TASKS`
    (free objects, and the plate on its x/y slides); Fetch Push/PickAndPlace/Slide -- the block
    (``object0:joint``); Pusher-v5 -- the cylinder (``obj_slidex``/``obj_slidey``);
    Reacher-v5 -- the target (``target_x``/``target_y``; their joint range is +-0.27 m). Envs
    with nothing to displace (FetchReach, articulated MetaWorld tasks, ...) raise a ValueError
    ``"ObjectDisturbance: <task> has no free object to displace"`` at construction.

    Args:
        env: an env whose ``unwrapped`` is a supported base env with a movable object.
        prob: the probability, per step, of a displacement (``0 <= prob <= 1``).
        magnitude: the displacement's length in metres (``>= 0``).
    """

    def __init__(self, env: gym.Env, prob: float, magnitude: float) -> None:
        prob = _check_number("ObjectDisturbance", "prob", prob, upper=1.0)
        magnitude = _check_number("ObjectDisturbance", "magnitude", magnitude)
        gym.utils.RecordConstructorArgs.__init__(self, prob=prob, magnitude=magnitude)
        gym.Wrapper.__init__(self, env)
        self.prob, self.magnitude = prob, magnitude
        self._handle = _disturbance_handle(env)
        self._rng: np.random.Generator | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._rng = _derived_rng(self.env, _SALT_DISTURB, seed)
        info = dict(info)
        info["disturbance"], info["disturbed"] = np.zeros(2), False
        return obs, info

    def step(self, action: Any):
        if self._rng is None:
            self._rng = _derived_rng(self.env, _SALT_DISTURB, None)
        fire, turn = self._rng.random(2)
        offset = np.zeros(2)
        disturbed = bool(fire < self.prob)
        if disturbed:
            angle = 2.0 * math.pi * turn
            offset = self.magnitude * np.array([math.cos(angle), math.sin(angle)])
            base = self.env.unwrapped
            self._handle.displace(base.model, base.data, offset)
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["disturbance"], info["disturbed"] = offset, disturbed
        return obs, reward, terminated, truncated, info

    def object_xy(self) -> np.ndarray:
        """The world xy of the object this wrapper displaces (its body origin)."""
        return self._handle.xy(self.env.unwrapped.data)


# --- noise ---------------------------------------------------------------------------------


class ObservationNoise(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Gaussian noise on what the agent observes; the env itself is untouched.

    Every observation returned by ``reset`` and ``step`` gets independent ``N(0, std^2)``
    noise added to each entry, in the observation's dtype and without clipping to the
    observation space. For a Box observation the whole vector is perturbed; for a dict
    observation only the ``"observation"`` entry (the goal-env keys ``achieved_goal`` and
    ``desired_goal`` stay exact, so ``compute_reward`` is unaffected). Rewards, ``info`` and
    the simulation are those of the inner env. The noise comes from the wrapper's own
    generator, re-derived at every reset (see the module docstring): same seed, same noise.

    Args:
        env: an env with a Box observation space, or a Dict one with an ``"observation"`` key.
        std: the noise's standard deviation (``>= 0``), in the observation's units.
    """

    def __init__(self, env: gym.Env, std: float) -> None:
        std = _check_number("ObservationNoise", "std", std)
        gym.utils.RecordConstructorArgs.__init__(self, std=std)
        gym.Wrapper.__init__(self, env)
        space = env.observation_space
        self._key: str | None = None
        if isinstance(space, gym.spaces.Dict):
            if not isinstance(space.spaces.get("observation"), gym.spaces.Box):
                raise ValueError(
                    f"ObservationNoise: a Dict observation needs a Box 'observation' entry, got {space}"
                )
            self._key = "observation"
        elif not isinstance(space, gym.spaces.Box):
            raise ValueError(
                f"ObservationNoise: needs a Box or Dict observation space, got {space}"
            )
        self.std = std
        self._rng: np.random.Generator | None = None

    def _noisy(self, obs: Any) -> Any:
        if self._rng is None:
            self._rng = _derived_rng(self.env, _SALT_OBS, None)
        if self._key is not None:
            obs = dict(obs)
            obs[self._key] = self._noisy_array(obs[self._key])
            return obs
        return self._noisy_array(obs)

    def _noisy_array(self, x: Any) -> np.ndarray:
        x = np.asarray(x)
        noise = self._rng.normal(0.0, self.std, size=x.shape) if self.std > 0 else 0.0
        return (x + noise).astype(x.dtype, copy=False)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._rng = _derived_rng(self.env, _SALT_OBS, seed)
        return self._noisy(obs), info

    def step(self, action: Any):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._noisy(obs), reward, terminated, truncated, info


class ActionNoise(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Gaussian noise on the executed action: the inner env gets ``clip(a + n, low, high)``.

    ``n ~ N(0, std^2)`` independently per action entry and step, drawn from the wrapper's own
    generator (re-derived at every reset, see the module docstring); the sum is clipped to the
    action space's bounds and cast to its dtype. Observations, rewards and ``info`` are the
    inner env's for the executed action.

    Args:
        env: an env with a Box action space.
        std: the noise's standard deviation (``>= 0``), in action units.
    """

    def __init__(self, env: gym.Env, std: float) -> None:
        std = _check_number("ActionNoise", "std", std)
        gym.utils.RecordConstructorArgs.__init__(self, std=std)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"ActionNoise: needs a Box action space, got {env.action_space}")
        self.std = std
        self._rng: np.random.Generator | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._rng = _derived_rng(self.env, _SALT_ACT, seed)
        return obs, info

    def step(self, action: Any):
        if self.std == 0:
            return self.env.step(action)
        if self._rng is None:
            self._rng = _derived_rng(self.env, _SALT_ACT, None)
        space = self.env.action_space
        a = np.asarray(action, dtype=np.float64)
        noisy = a + self._rng.normal(0.0, self.std, size=space.shape)
        noisy = np.clip(noisy, space.low, space.high).astype(space.dtype)
        return self.env.step(noisy)


# --- spec strings --------------------------------------------------------------------------

_NUM = r"((?:\d+(?:\.\d*)?|\.\d+)(?:e[+-]?\d+)?)"
_SPECS: tuple[tuple[re.Pattern[str], type[gym.Wrapper], tuple[str, ...]], ...] = (
    (re.compile(rf"shift-{_NUM}"), PositionShift, ("level",)),
    (re.compile(rf"disturb-{_NUM}-{_NUM}"), ObjectDisturbance, ("prob", "magnitude")),
    (re.compile(rf"obsnoise-{_NUM}"), ObservationNoise, ("std",)),
    (re.compile(rf"actnoise-{_NUM}"), ActionNoise, ("std",)),
)
_CHECKS: dict[type, dict[str, float | None]] = {
    PositionShift: {"level": None},
    ObjectDisturbance: {"prob": 1.0, "magnitude": None},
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
                kwargs[name] = _check_number(
                    wrapper.__name__, name, value, upper=_CHECKS[wrapper][name]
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
