"""``geoaac_gym.make`` and the registered ``geoaac_gym/Chunked-v0`` id."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from geoaac_gym.wrappers import ChunkedExecutionWrapper

__all__ = ["CHUNKED_ENV_ID", "make", "make_chunked_env"]

#: The Gymnasium id of a chunked env: ``gym.make(CHUNKED_ENV_ID, env_id="Reacher-v5", ...)``.
CHUNKED_ENV_ID = "geoaac_gym/Chunked-v0"

_WRAPPER_ARGS = (
    "chunk_size",
    "denoising_steps",
    "num_samples",
    "layout",
    "times",
    "return_substeps",
    "selector_kwargs",
)


def make(env_id: str, selector: Any = "geoaac", **kwargs: Any) -> ChunkedExecutionWrapper:
    """A Gymnasium env wrapped for chunked execution.

    ``kwargs`` named like :class:`ChunkedExecutionWrapper`'s arguments (``chunk_size``,
    ``denoising_steps``, ``num_samples``, ``layout``, ``times``, ``return_substeps``,
    ``selector_kwargs``) go to the wrapper; the rest go to ``gym.make(env_id, ...)``.

    ``env_id`` is any Gymnasium id or a task of :mod:`geoaac_gym.envs` (``"metaworld/push-v3"``,
    ``"robotics/FetchPush-v4@shift-0.2"``, ...); a task brings its own action layout.

    >>> import geoaac_gym
    >>> env = geoaac_gym.make("Reacher-v5", selector="fixed-8", chunk_size=16, max_episode_steps=40)
    >>> env.chunk_size, env.selector.label, env.spec.max_episode_steps
    (16, 'fixed-8', 40)
    >>> geoaac_gym.make("mujoco/Pusher-v5", selector="geoaac").layout.translation
    (0, 1, 2, 3, 4, 5, 6)
    """
    wrapper_kwargs = {k: kwargs.pop(k) for k in _WRAPPER_ARGS if k in kwargs}
    inner, layout = _inner_env(env_id, kwargs)
    wrapper_kwargs.setdefault("layout", layout)
    return ChunkedExecutionWrapper(inner, selector, **wrapper_kwargs)


def _inner_env(env_id: str, env_kwargs: dict[str, Any]) -> tuple[gym.Env, Any]:
    """``gym.make`` of a Gymnasium id or of a registry task (with its layout, else ``None``)."""
    from geoaac_gym.envs import registry

    base, perturbations = registry.split_name(env_id)
    if base not in registry.TASKS:
        if perturbations:
            registry.task_spec(env_id)  # raises: '@' perturbations need a registry task
        return gym.make(env_id, **env_kwargs), None
    if perturbations:  # the name's perturbations first, then any passed explicitly
        env_kwargs = {
            **env_kwargs,
            "perturbations": perturbations + tuple(env_kwargs.get("perturbations", ())),
        }
    return gym.make(base, **env_kwargs), registry.task_layout(base)


def make_chunked_env(
    env_id: str,
    selector: Any = "geoaac",
    env_kwargs: dict[str, Any] | None = None,
    **wrapper_kwargs: Any,
) -> ChunkedExecutionWrapper:
    """Entry point of ``geoaac_gym/Chunked-v0``: ``env_kwargs`` go to the inner ``gym.make``."""
    unknown = set(wrapper_kwargs) - set(_WRAPPER_ARGS)
    if unknown:
        raise ValueError(
            f"unknown argument(s) {sorted(unknown)} for {CHUNKED_ENV_ID}; wrapper arguments are "
            f"{list(_WRAPPER_ARGS)} and inner-env arguments go in env_kwargs"
        )
    inner, layout = _inner_env(env_id, dict(env_kwargs or {}))
    wrapper_kwargs.setdefault("layout", layout)
    env = ChunkedExecutionWrapper(inner, selector, **wrapper_kwargs)
    # gym.make(CHUNKED_ENV_ID) stores its spec on env.unwrapped (the inner env); the wrapper
    # reports that spec as its own, so that gym.make(env.spec) rebuilds this env exactly
    # instead of re-applying the inner env's TimeLimit / checker wrappers around it.
    env._root_entry_points = (f"{__name__}:make_chunked_env", make_chunked_env)
    return env


def register() -> None:
    """Register :data:`CHUNKED_ENV_ID` with Gymnasium (idempotent)."""
    if CHUNKED_ENV_ID not in gym.registry:
        gym.register(
            id=CHUNKED_ENV_ID,
            entry_point="geoaac_gym.make:make_chunked_env",
            disable_env_checker=True,
        )
