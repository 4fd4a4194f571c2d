"""What the perturbation wrappers share: the family of a base env, its task's name, and the
wrappers' own generators (:func:`derived_rng`).

>>> import gymnasium as gym
>>> env = gym.make("Reacher-v5")
>>> env_family(env), task_label(env)
('reacher', 'Reacher-v5')
>>> _ = env.reset(seed=0)
>>> a, b = derived_rng(env, SALT_OBS, 0), derived_rng(env, SALT_OBS, 0)
>>> bool(a.random() == b.random())     # read, never drawn from: the same generator twice
True
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = [
    "SALT_ACT",
    "SALT_DISTURB",
    "SALT_OBS",
    "SALT_SHIFT",
    "SUPPORTED_FAMILIES",
    "derived_rng",
    "env_family",
    "task_label",
]

#: Salts that keep the generators of different wrappers on one env independent.
SALT_SHIFT, SALT_DISTURB, SALT_OBS, SALT_ACT = 0x5B1F7, 0xD157B, 0x0B5E5, 0xAC7E5

#: The base envs the family-specific wrappers support, as their errors list them.
SUPPORTED_FAMILIES = "MetaWorld v3 Sawyer tasks, Fetch*-v4 (mujoco bindings), Reacher-v5, Pusher-v5"


# --- family detection ----------------------------------------------------------------------


def _module_class(module: str, name: str) -> type | None:
    # A base env of a family can only exist if the family's module was imported: look the
    # class up without importing it (metaworld and gymnasium_robotics are slow to import).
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


def task_label(env: gym.Env) -> str:
    """The task of ``env.unwrapped`` as errors name it: MetaWorld's task name
    (``"push-v3"``), else the Gymnasium id (``"FetchPush-v4"``), else the class name."""
    base = env.unwrapped
    if env_family(env) == "metaworld":
        return _metaworld_task_name(base)
    spec = getattr(base, "spec", None)
    return spec.id if spec is not None else type(base).__name__


# --- the wrappers' generators ----------------------------------------------------------------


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


def derived_rng(env: gym.Env, salt: int, seed: int | None) -> np.random.Generator:
    """A generator fixed by the base env's generator state (read, never drawn from), the reset
    ``seed`` and the wrapper's ``salt``."""
    state = env.unwrapped.np_random.bit_generator.state
    entropy = [salt, 0 if seed is None else 1, 0 if seed is None else int(seed) % (1 << 64)]
    return np.random.default_rng(np.random.SeedSequence(entropy + list(_state_ints(state))))
