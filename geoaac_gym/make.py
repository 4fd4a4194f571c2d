"""``geoaac_gym.make`` and the registered ids ``geoaac_gym/Chunked-v0`` and
``geoaac_gym/HorizonSelection-v0`` (:mod:`geoaac_gym.harness.horizon_env`, by its string
entry point: nothing of the harness is imported until an env is made)."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym

from geoaac_gym.tasks import TASKS, split_latency, split_name, task_spec
from geoaac_gym.utils.mujoco_gl import default_mujoco_gl
from geoaac_gym.wrappers import ChunkedExecutionWrapper

__all__ = ["CHUNKED_ENV_ID", "HORIZON_ENV_ID", "latency_steps", "make", "make_chunked_env"]

#: The Gymnasium id of a chunked env: ``gym.make(CHUNKED_ENV_ID, env_id="Reacher-v5", ...)``.
CHUNKED_ENV_ID = "geoaac_gym/Chunked-v0"
#: The Gymnasium id of the horizon-selection MDP: ``gym.make(HORIZON_ENV_ID, task=..., policy=...)``.
HORIZON_ENV_ID = "geoaac_gym/HorizonSelection-v0"

_WRAPPER_ARGS = (
    "chunk_size",
    "denoising_steps",
    "num_samples",
    "layout",
    "times",
    "return_substeps",
    "selector_kwargs",
    "inference_delay",
    "delay_mode",
    "hold_action",
)

#: The inner-env arguments that add camera images (``geoaac_gym.envs.pixels``): tasks only.
_PIXEL_ARGS = ("cameras", "image_size")


def latency_steps(latency_ms: float, control_dt: float) -> int:
    """Control steps an inference of ``latency_ms`` milliseconds spans: ``ceil(latency / dt)``.

    >>> latency_steps(50.0, 0.0125)  # 50 ms at MetaWorld's 80 Hz
    4
    >>> latency_steps(0.0, 0.0125), latency_steps(12.6, 0.0125)
    (0, 2)
    """
    if not (latency_ms >= 0 and math.isfinite(latency_ms)):
        raise ValueError(f"latency_ms must be a finite number >= 0, got {latency_ms!r}")
    if not (control_dt > 0 and math.isfinite(control_dt)):
        raise ValueError(f"control_dt must be a positive number of seconds, got {control_dt!r}")
    # The small tolerance keeps exact multiples (50 ms / 12.5 ms) from rounding up.
    return max(0, math.ceil(latency_ms / 1000.0 / control_dt - 1e-9))


def make(env_id: str, selector: Any = "geoaac", **kwargs: Any) -> ChunkedExecutionWrapper:
    """A Gymnasium env wrapped for chunked execution.

    ``kwargs`` named like :class:`ChunkedExecutionWrapper`'s arguments go to the wrapper; the
    rest go to ``gym.make(env_id, ...)``.

    ``env_id`` is any Gymnasium id or a task of :mod:`geoaac_gym.envs` (``"metaworld/push-v3"``,
    ``"robotics/FetchPush-v4@shift-0.2"``, ...); a task brings its own action layout. A task
    name may end in a latency suffix: ``@delay-<d>`` (``inference_delay=d``, ``delay_mode=
    "hold"``), ``@async-<d>`` (``delay_mode="async"``) or ``@rtc-<d>`` (``delay_mode="rtc"``:
    async, with the next chunk guided towards ``env.prefix``). ``latency_ms=...`` sets the
    delay from a measured inference time instead: ``d = ceil(latency_ms / (1000 · env.dt))``
    (with ``delay_mode=...`` for async or rtc).

    ``cameras=("corner2",)`` and ``image_size=(height, width)`` (tasks only) add camera images
    to the observations: ``{"agent_pos": <state>, "pixels": {camera: uint8 image}}``, rendered
    once per decision (see :mod:`geoaac_gym.envs.pixels` for each family's camera names).

    >>> from geoaac_gym import make  # doctest: +SKIP
    >>> env = make("Reacher-v5", selector="fixed-8", chunk_size=16, max_episode_steps=40)
    >>> env.chunk_size, env.selector.label, env.spec.max_episode_steps
    (16, 'fixed-8', 40)
    >>> make("mujoco/Pusher-v5", selector="geoaac").layout.translation
    (0, 1, 2, 3, 4, 5, 6)
    >>> env = make("metaworld/reach-v3@delay-4", selector="fixed-8")
    >>> env.inference_delay, env.delay_mode
    (4, 'hold')
    >>> make("metaworld/reach-v3", latency_ms=50.0).inference_delay
    4
    """
    wrapper_kwargs = {k: kwargs.pop(k) for k in _WRAPPER_ARGS if k in kwargs}
    latency_ms = kwargs.pop("latency_ms", None)
    inner, latency = _inner_env(env_id, kwargs)
    if latency_ms is not None:
        if "inference_delay" in wrapper_kwargs or latency:
            raise ValueError(
                "give latency_ms or inference_delay (or an @delay/@async/@rtc suffix), not both"
            )
        dt = getattr(inner.unwrapped, "dt", None)
        if dt is None:
            raise ValueError(
                f"{env_id} has no control period env.unwrapped.dt; pass inference_delay"
            )
        latency = {"inference_delay": latency_steps(float(latency_ms), float(dt))}
    return ChunkedExecutionWrapper(inner, selector, **_with_latency(wrapper_kwargs, latency))


def _with_latency(wrapper_kwargs: dict[str, Any], latency: dict[str, Any]) -> dict[str, Any]:
    for key, value in latency.items():
        if key in wrapper_kwargs and wrapper_kwargs[key] != value:
            raise ValueError(
                f"{key}={wrapper_kwargs[key]!r} contradicts the task name's latency suffix ({key}={value!r})"
            )
    return {**latency, **wrapper_kwargs}


def _inner_env(env_id: str, env_kwargs: dict[str, Any]) -> tuple[gym.Env, dict[str, Any]]:
    """``gym.make`` of a Gymnasium id or of a catalogue task: (env, latency).

    A task's env carries its own action layout (``env.get_wrapper_attr("action_layout")``),
    which the wrapper picks up.
    """
    base, suffixes = split_name(env_id)
    perturbations, latency = split_latency(suffixes)
    if base not in TASKS:
        if suffixes:
            task_spec(env_id)  # raises: '@' suffixes need a catalogue task
        pixels = [k for k in _PIXEL_ARGS if k in env_kwargs]
        if pixels:
            raise ValueError(
                f"{'/'.join(pixels)} need a task of geoaac_gym.envs (e.g. 'mujoco/Reacher-v5', "
                f"'metaworld/push-v3'), got the Gymnasium id {env_id!r}"
            )
        default_mujoco_gl()  # Gymnasium's MuJoCo envs import MuJoCo when made
        return gym.make(env_id, **env_kwargs), latency
    if perturbations:  # the name's perturbations first, then any passed explicitly
        env_kwargs = {
            **env_kwargs,
            "perturbations": perturbations + tuple(env_kwargs.get("perturbations", ())),
        }
    return gym.make(base, **env_kwargs), latency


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
    inner, latency = _inner_env(env_id, dict(env_kwargs or {}))
    env = ChunkedExecutionWrapper(inner, selector, **_with_latency(wrapper_kwargs, latency))
    # gym.make(CHUNKED_ENV_ID) stores its spec on env.unwrapped (the inner env); the wrapper
    # reports that spec as its own, so that gym.make(env.spec) rebuilds this env exactly
    # instead of re-applying the inner env's TimeLimit / checker wrappers around it.
    env._root_entry_points = (f"{__name__}:make_chunked_env", make_chunked_env)
    return env


def register() -> None:
    """Register :data:`CHUNKED_ENV_ID` and :data:`HORIZON_ENV_ID` with Gymnasium (idempotent)."""
    if CHUNKED_ENV_ID not in gym.registry:
        gym.register(
            id=CHUNKED_ENV_ID,
            entry_point="geoaac_gym.make:make_chunked_env",
            disable_env_checker=True,
        )
    if HORIZON_ENV_ID not in gym.registry:
        gym.register(
            id=HORIZON_ENV_ID,
            entry_point="geoaac_gym.harness.horizon_env:HorizonSelectionEnv",
            disable_env_checker=True,
        )
