"""The noise wrappers: :class:`ObservationNoise` on what the agent sees, :class:`ActionNoise`
on what the env executes (specs ``obsnoise-<std>``, ``actnoise-<std>`` of
:mod:`geoaac_gym.envs.perturbations`)."""

from __future__ import annotations

from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np

from geoaac_gym.envs.perturbation_common import SALT_ACT, SALT_OBS, derived_rng
from geoaac_gym.utils.validation import check_number

__all__ = ["ActionNoise", "ObservationNoise"]


class ObservationNoise(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Adds ``N(0, std^2)`` noise to every observation ``reset`` and ``step`` return.

    Each entry gets independent noise, in the observation's dtype and without clipping to the
    observation space. For a Dict observation only the ``"observation"`` entry is perturbed
    (``achieved_goal`` and ``desired_goal`` stay exact, so ``compute_reward`` is unaffected).
    Rewards, ``info`` and the simulation are the inner env's. The same reset seed gives the
    same noise.

    Args:
        env: an env with a Box observation space, or a Dict one with an ``"observation"`` key.
        std: the noise's standard deviation (``>= 0``), in the observation's units.

    Example:
        >>> import gymnasium as gym
        >>> env = ObservationNoise(gym.make("Reacher-v5"), std=0.01)
        >>> noisy, _ = env.reset(seed=0)
        >>> exact = env.unwrapped._get_obs()
        >>> bool(0 < np.abs(noisy - exact).max() < 0.1)
        True

    Change logs:
        * v0.2.0 - Initially added.
    """

    def __init__(self, env: gym.Env, std: float) -> None:
        std = check_number(std, "ObservationNoise: std", 0, coerce=True)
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
            self._rng = derived_rng(self.env, SALT_OBS, None)
        if self._key is not None:
            obs = dict(obs)
            obs[self._key] = self._noisy_array(obs[self._key], self._rng)
            return obs
        return self._noisy_array(obs, self._rng)

    def _noisy_array(self, x: Any, rng: np.random.Generator) -> np.ndarray:
        x = np.asarray(x)
        noise = rng.normal(0.0, self.std, size=x.shape) if self.std > 0 else 0.0
        return (x + noise).astype(x.dtype, copy=False)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._rng = derived_rng(self.env, SALT_OBS, seed)
        return self._noisy(obs), info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._noisy(obs), reward, terminated, truncated, info


class ActionNoise(gym.Wrapper[Any, np.ndarray, Any, np.ndarray], gym.utils.RecordConstructorArgs):
    """Executes ``clip(a + n, low, high)`` for the action ``a``, with ``n ~ N(0, std^2)``.

    The noise is independent per action entry and step; the sum is clipped to the action
    space's bounds and cast to its dtype. Observations, rewards and ``info`` are the inner
    env's for the executed action. The same reset seed gives the same noise.

    Args:
        env: an env with a Box action space.
        std: the noise's standard deviation (``>= 0``), in action units.

    Example:
        >>> import gymnasium as gym
        >>> env = ActionNoise(gym.make("Reacher-v5"), std=0.1)
        >>> def first_step():
        ...     _ = env.reset(seed=0)
        ...     return env.step(np.zeros(2))[0]
        >>> bool(np.array_equal(first_step(), first_step()))  # same seed, same noise
        True

    Change logs:
        * v0.2.0 - Initially added.
    """

    def __init__(self, env: gym.Env, std: float) -> None:
        std = check_number(std, "ActionNoise: std", 0, coerce=True)
        gym.utils.RecordConstructorArgs.__init__(self, std=std)
        gym.Wrapper.__init__(self, env)
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ValueError(f"ActionNoise: needs a Box action space, got {env.action_space}")
        self.std = std
        self._rng: np.random.Generator | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._rng = derived_rng(self.env, SALT_ACT, seed)
        return obs, info

    def step(self, action: np.ndarray) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self.std == 0:
            return self.env.step(action)
        if self._rng is None:
            self._rng = derived_rng(self.env, SALT_ACT, None)
        space = cast(gym.spaces.Box, self.env.action_space)  # checked in __init__
        a = np.asarray(action, dtype=np.float64)
        noisy = a + self._rng.normal(0.0, self.std, size=space.shape)
        noisy = np.clip(noisy, space.low, space.high).astype(space.dtype)
        return self.env.step(noisy)
