"""How the harness builds its envs: the :func:`geoaac_gym.make` arguments of a task for a
policy (:func:`env_kwargs`), one env (:func:`make_env`) and a Gymnasium vector env of them
(:func:`vector_env`).

>>> class Policy:
...     chunk_size, action_dim, tasks, denoising_steps = 16, 4, (), 10
>>> sorted(env_kwargs(Policy(), "metaworld/reach-v3", max_episode_steps=200))
['chunk_size', 'denoising_steps', 'layout', 'max_episode_steps']
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

from geoaac_gym.harness.processes import start_method
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.tasks import task_layout, task_spec

if TYPE_CHECKING:
    from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

    from geoaac_gym.wrappers import ChunkedExecutionWrapper

__all__ = ["OWN_MAKE_KWARGS", "SelectorSource", "env_kwargs", "make_env", "vector_env"]

#: What an env's selector is given as: a name, an instance, or a factory of instances.
SelectorSource = str | HorizonSelector | Callable[[], HorizonSelector]

#: The :func:`geoaac_gym.make` arguments :func:`env_kwargs` decides (and ``selector``, which
#: the evaluation passes): a policy's ``make_kwargs`` may not set them.
OWN_MAKE_KWARGS = (
    "selector",
    "chunk_size",
    "layout",
    "denoising_steps",
    "max_episode_steps",
    "flat_obs",
)


def env_kwargs(
    policy: ChunkPolicy, task: str, *, max_episode_steps: int | None = None
) -> dict[str, Any]:
    """The :func:`geoaac_gym.make` arguments of ``task``'s env for ``policy``.

    The chunk size, the task's action layout, the velocity trace's T where the policy says,
    the episode limit if given, ``flat_obs=True`` for dict-observation tasks (Fetch: the
    policy sees ``[observation, desired_goal]``), and the policy's optional ``make_kwargs``
    (what its observations need, e.g. ``{"cameras": ("corner2",)}``).

    Raises:
        ValueError: ``policy.make_kwargs`` is no mapping of argument names, or sets one of
            :data:`OWN_MAKE_KWARGS`.
    """
    kwargs: dict[str, Any] = {"chunk_size": policy.chunk_size, "layout": task_layout(task)}
    steps = policy.denoising_steps
    if steps is not None:  # the velocity trace's T: the wrapper checks (and batches) that shape
        kwargs["denoising_steps"] = steps
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    if task_spec(task).dict_obs:
        kwargs["flat_obs"] = True
    return {**kwargs, **_policy_make_kwargs(policy)}


def _policy_make_kwargs(policy: ChunkPolicy) -> dict[str, Any]:
    """``policy.make_kwargs`` (optional: ``{}`` without it), checked."""
    extra = getattr(policy, "make_kwargs", None)  # an optional member of the protocol
    if extra is None:
        return {}
    if not isinstance(extra, Mapping) or not all(isinstance(k, str) for k in extra):
        raise ValueError(
            f"policy.make_kwargs must be a mapping of geoaac_gym.make argument names, e.g. "
            f"{{'cameras': ('corner2',)}}, got {extra!r}"
        )
    clash = sorted(set(extra) & set(OWN_MAKE_KWARGS))
    if clash:
        raise ValueError(
            f"policy.make_kwargs sets {clash}, which the evaluation decides itself "
            f"({', '.join(OWN_MAKE_KWARGS)}); make_kwargs is for what the policy's observations "
            "need (cameras, image_size, ...)"
        )
    return dict(extra)


def make_env(
    task: str, selector: SelectorSource, make_kwargs: Mapping[str, Any]
) -> ChunkedExecutionWrapper:
    """One :class:`~geoaac_gym.ChunkedExecutionWrapper` of ``task``: in this process, or a
    vector env's sub-env (in its worker with ``"async"``). A factory ``selector`` is called
    for the env's own instance; ``make_kwargs``: :func:`env_kwargs`' arguments."""
    from geoaac_gym.make import make

    if callable(selector) and not isinstance(selector, (str, HorizonSelector)):
        selector = selector()  # a factory: one instance per sub-env
    return make(task, selector=selector, **make_kwargs)


def vector_env(
    mode: str, task: str, selector: SelectorSource, make_kwargs: Mapping[str, Any], n: int
) -> SyncVectorEnv | AsyncVectorEnv:
    """A Gymnasium vector env of ``n`` :func:`make_env` sub-envs, autoreset off:
    ``SyncVectorEnv`` (``mode="sync"``) or ``AsyncVectorEnv`` (``"async"``, its workers
    started as :func:`~geoaac_gym.harness.processes.start_method` says)."""
    import gymnasium as gym

    fns = [functools.partial(make_env, task, selector, make_kwargs) for _ in range(n)]
    disabled = gym.vector.AutoresetMode.DISABLED
    if mode == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=disabled)
    return gym.vector.AsyncVectorEnv(fns, context=start_method(), autoreset_mode=disabled)
