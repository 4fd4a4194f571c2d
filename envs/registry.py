"""One name scheme for MetaWorld, Gymnasium-Robotics and Gymnasium MuJoCo tasks.

A task is ``<family>/<env>``: ``metaworld/push-v3``, ``robotics/FetchPush-v4``,
``mujoco/Pusher-v5``; ``@<perturbation>`` specs may follow (``metaworld/push-v3@shift-0.3``,
:mod:`geoaac_gym.envs.perturbations`). Suites name lists of tasks (``metaworld-mt10``,
``metaworld-mt50``, ``fetch``, ``mujoco``) and take the same suffix.

Every env :func:`make_env` builds has, whatever its family:

* ``info["success"]``, a bool on every step (:class:`SuccessInfo`);
* exact seeding: ``reset(seed=s)`` starts from the same state every time
  (:class:`MetaWorldSeeding` for MetaWorld, which ignores the seed);
* an episode limit (MetaWorld 500, Fetch 50, Reacher 50, Pusher 100 steps by default);
* an :class:`~geoaac_gym.types.ActionLayout` (:func:`task_layout`), as
  ``env.get_wrapper_attr("action_layout")``, which ``ChunkedExecutionWrapper`` uses;
* optionally flat observations for dict-observation envs (Fetch): ``flat_obs=True`` gives
  ``[observation, desired_goal]`` (:class:`FlattenGoalObservation`);
* optionally camera images: ``cameras=("corner2",)`` (and ``image_size=(height, width)``)
  gives ``{"agent_pos": state, "pixels": {camera: uint8 image}}`` observations
  (:class:`~geoaac_gym.envs.pixels.PixelObservation`; dict-observation tasks need
  ``flat_obs=True``).

Action layouts: MetaWorld and Fetch have xyz end-effector deltas (dims 0-2) and a gripper
(dim 3). Reacher-v5 (2 joint torques) and Pusher-v5 (7) count every torque dim as
"translation" (GeoAAC's and MS's motion term is then the norm of the chunk's summed torque),
with no rotation and no gripper. Their success (Gymnasium defines none,
:data:`SUCCESS_RADIUS`): Reacher-v5, the fingertip within 0.02 m of the target; Pusher-v5, the
object within 0.05 m of the goal.

>>> env = make_env("mujoco/Reacher-v5")
>>> _ = env.reset(seed=0); _, _, _, _, info = env.step(env.action_space.sample())
>>> type(info["success"]).__name__, env.spec.max_episode_steps
('bool', 50)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Literal, SupportsFloat, cast

import gymnasium as gym
import numpy as np

from geoaac_gym.seeding import episode_seed
from geoaac_gym.tasks import (
    FAMILIES,
    LATENCY_SPEC,
    METAWORLD_MT10,
    METAWORLD_MT50,
    SUITES,
    TASKS,
    TaskSpec,
    register_tasks,
    split_name,
    task_layout,
    task_spec,
)
from geoaac_gym.utils.mujoco_gl import default_mujoco_gl

if TYPE_CHECKING:
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

__all__ = [
    "FAMILIES",
    "METAWORLD_MT10",
    "METAWORLD_MT50",
    "SUITES",
    "TASKS",
    "SUCCESS_RADIUS",
    "FlattenGoalObservation",
    "MetaWorldSeeding",
    "SuccessInfo",
    "TaskSpec",
    "episode_seed",
    "goal_distance",
    "make_env",
    "register_tasks",
    "split_name",
    "suite_tasks",
    "task_layout",
    "task_spec",
]

# MetaWorld's corner cameras render upside down: their frames are turned by 180 degrees.
_FLIPPED_CAMERAS = frozenset({"corner", "corner2", "corner3", "corner4"})

# The render modes make_env accepts besides None.
_RenderMode = Literal["rgb_array", "depth_array"]


def suite_tasks(suite: str) -> tuple[str, ...]:
    """The task names of a suite; a suite's ``@`` perturbations are carried to every task.

    >>> suite_tasks("mujoco@shift-0.2")
    ('mujoco/Reacher-v5@shift-0.2', 'mujoco/Pusher-v5@shift-0.2')
    """
    base, perturbations = split_name(suite)
    if base not in SUITES:
        raise ValueError(f"unknown suite {base!r}; suites are {', '.join(SUITES)}")
    _check_perturbations(perturbations)
    suffix = "".join("@" + p for p in perturbations)
    return tuple(task + suffix for task in SUITES[base])


# --- wrappers that make the families uniform -------------------------------------------------

#: Success radius in metres of the torque tasks, which Gymnasium gives no success signal.
SUCCESS_RADIUS = {"Reacher-v5": 0.02, "Pusher-v5": 0.05}


def goal_distance(sim: Any, env_name: str) -> float:
    """The planar distance :data:`SUCCESS_RADIUS` thresholds: fingertip-target (Reacher) or
    object-goal (Pusher), from the MuJoCo body positions of the unwrapped env ``sim``."""
    bodies = {"Reacher-v5": ("fingertip", "target"), "Pusher-v5": ("object", "goal")}
    if env_name not in bodies:
        raise ValueError(f"no success distance for {env_name!r}; tasks with one: {list(bodies)}")
    first, second = bodies[env_name]
    return float(np.linalg.norm((sim.get_body_com(first) - sim.get_body_com(second))[:2]))


class SuccessInfo(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Sets ``info["success"]`` to a bool on every step, whatever the family reports.

    Args:
        env: the env.
        criterion: ``"success"`` (MetaWorld's float ``info["success"]``), ``"is_success"``
            (Fetch's), or ``"reacher"`` / ``"pusher"`` (:func:`goal_distance` below
            :data:`SUCCESS_RADIUS`; at reset too, where the others give ``False``).

    Example:
        >>> env = SuccessInfo(gym.make("Reacher-v5"), "reacher")
        >>> _, info = env.reset(seed=0)
        >>> info["success"]
        False

    Change logs:
        * v0.2.0 - Initially added.
    """

    _CRITERIA = ("success", "is_success", "reacher", "pusher")

    def __init__(self, env: gym.Env, criterion: str) -> None:
        if criterion not in self._CRITERIA:
            raise ValueError(f"criterion must be one of {self._CRITERIA}, got {criterion!r}")
        gym.utils.RecordConstructorArgs.__init__(self, criterion=criterion)
        gym.Wrapper.__init__(self, env)
        self.criterion = criterion

    def _success(self, info: dict[str, Any]) -> bool:
        if self.criterion in ("success", "is_success"):
            return bool(info.get(self.criterion, 0.0) >= 1.0)
        env_name = "Reacher-v5" if self.criterion == "reacher" else "Pusher-v5"
        return goal_distance(self.env.unwrapped, env_name) < SUCCESS_RADIUS[env_name]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        info = dict(info)
        info["success"] = self._success(info) if self.criterion in ("reacher", "pusher") else False
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info["success"] = self._success(info)
        return obs, reward, terminated, truncated, info


class FlattenGoalObservation(
    gym.ObservationWrapper[np.ndarray, Any, dict[str, np.ndarray]],
    gym.utils.RecordConstructorArgs,
):
    """Dict goal observations as one vector: ``[observation, desired_goal]``, in this order.

    ``achieved_goal`` is left out: for Fetch it is a slice of ``observation`` already.

    Args:
        env: an env with a Dict observation space holding ``observation`` and ``desired_goal``.

    Example:
        >>> env = make_env("robotics/FetchReach-v4", flat_obs=True)
        >>> env.observation_space.shape
        (13,)

    Change logs:
        * v0.2.0 - Initially added.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or not {"observation", "desired_goal"} <= set(
            space
        ):
            raise ValueError(
                f"FlattenGoalObservation needs a Dict space with 'observation' and 'desired_goal', got {space}"
            )
        parts = [cast(gym.spaces.Box, space[key]) for key in ("observation", "desired_goal")]
        self.observation_space = gym.spaces.Box(
            np.concatenate([p.low for p in parts]),
            np.concatenate([p.high for p in parts]),
            dtype=np.float64,
        )

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([observation["observation"], observation["desired_goal"]])


class MetaWorldSeeding(
    gym.Wrapper[np.ndarray, np.ndarray, np.ndarray, np.ndarray], gym.utils.RecordConstructorArgs
):
    """Makes ``reset(seed=s)`` reproducible on a MetaWorld Sawyer env.

    The Sawyer env ignores ``reset(seed=...)`` and by default replays one frozen task. This
    wrapper has it draw the object and goal positions from its own generator
    (``seeded_rand_vec``) and re-seeds that generator at every ``reset(seed=s)``; a reset
    without a seed continues the generator.

    Args:
        env: an env whose ``unwrapped`` is a MetaWorld Sawyer env.

    Example:
        >>> env = make_env("metaworld/reach-v3")
        >>> first, _ = env.reset(seed=3)
        >>> again, _ = env.reset(seed=3)
        >>> bool(np.array_equal(first, again))
        True

    Change logs:
        * v0.2.0 - Initially added.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        sawyer = cast("SawyerXYZEnv", env.unwrapped)
        if not hasattr(sawyer, "seeded_rand_vec"):
            raise ValueError(
                f"MetaWorldSeeding needs a MetaWorld Sawyer env, got {type(sawyer).__name__}"
            )
        sawyer._freeze_rand_vec = False
        sawyer.seeded_rand_vec = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            cast("SawyerXYZEnv", self.env.unwrapped).seed(int(seed))
        return self.env.reset(options=options)


class FlipRender(gym.Wrapper[Any, Any, Any, Any], gym.utils.RecordConstructorArgs):
    """Turns rendered ``rgb_array`` frames by 180 degrees (for MetaWorld's corner cameras,
    which look with "up" at the floor; the camera observations are turned the same way).

    Args:
        env: an env whose ``render`` returns one frame.

    Change logs:
        * v0.2.0 - Initially added.
        * v0.4.0 - Frames are turned by 180 degrees, not only flipped upside down.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def render(self) -> Any:
        frame = self.env.render()
        if frame is None:
            return None
        return np.ascontiguousarray(cast(np.ndarray, frame)[::-1, ::-1])  # one rgb_array frame


# --- factories ---------------------------------------------------------------------------------


def _metaworld_env(
    spec: TaskSpec, render_mode: _RenderMode | None, camera: str | None, **kwargs: Any
) -> gym.Env:
    import pickle

    from metaworld import Task, env_dict

    env_cls = env_dict.ALL_V3_ENVIRONMENTS[spec.env_name]
    env = env_cls(render_mode=render_mode, camera_name=camera, **kwargs)
    reset_space = env._random_reset_space
    assert reset_space is not None  # every MetaWorld v3 task sets it in __init__
    # The task MT1 would set, without MT1's 50 resets: goal observable, as in the MT
    # benchmarks. Its rand_vec is a placeholder — MetaWorldSeeding draws the positions.
    task_kwargs = dict(env_dict.MT50_V3_ARGS_KWARGS[spec.env_name]["kwargs"])
    task_kwargs.pop("task_id", None)
    data = {
        **task_kwargs,
        "env_cls": env_cls,
        "rand_vec": np.zeros(reset_space.shape),
        "partially_observable": False,
    }
    env.set_task(Task(env_name=spec.env_name, data=pickle.dumps(data)))  # our own bytes
    if render_mode is not None:
        env.model.vis.quality.shadowsize = 0  # no shadow map: much faster frames
    return env


def _make_family_env(
    spec: TaskSpec, render_mode: _RenderMode | None, camera: str | None, **kwargs: Any
) -> gym.Env:
    if spec.family == "metaworld":
        env = _metaworld_env(spec, render_mode, camera, **kwargs)
        env = MetaWorldSeeding(env)
        return FlipRender(env) if camera in _FLIPPED_CAMERAS else env
    if spec.family == "robotics":
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        if camera is not None:
            raise ValueError(
                "camera names are not supported for Fetch tasks; pass default_camera_config={...}"
            )
        return gym.make(
            spec.env_name, render_mode=render_mode, disable_env_checker=True, **kwargs
        ).unwrapped
    if camera is not None:
        kwargs["camera_name"] = camera
    return gym.make(
        spec.env_name, render_mode=render_mode, disable_env_checker=True, **kwargs
    ).unwrapped


def make_env(
    task: str,
    *,
    render_mode: str | None = None,
    camera: str | None = None,
    max_episode_steps: int | None = None,
    flat_obs: bool = False,
    perturbations: tuple[str, ...] | list[str] = (),
    time_limit: bool = True,
    cameras: Sequence[str] | None = None,
    image_size: Sequence[int] | None = None,
    **kwargs: Any,
) -> gym.Env:
    """The base env of a task, uniform across families (see the module docstring).

    Args:
        task: a task name, optionally with ``@`` perturbations (``"metaworld/push-v3@shift-0.3"``).
        render_mode: ``None`` or ``"rgb_array"`` (offscreen, ``MUJOCO_GL=egl``).
        camera: a camera name of the model (MetaWorld: ``"corner"``, ``"topview"``, ...).
        max_episode_steps: the episode limit; default the task's.
        flat_obs: for dict-observation tasks, ``[observation, desired_goal]`` as one vector.
        perturbations: perturbation specs applied after those in the name, in order.
        time_limit: wrap in ``TimeLimit(max_episode_steps)``; ``gym.make(task)`` passes False
            and adds Gymnasium's own (so ``gym.make(..., max_episode_steps=n)`` works).
        cameras: camera names: observations become ``{"agent_pos", "pixels"}`` dicts (see the
            module docstring); ``None``, the default, keeps the state observations.
        image_size: ``(height, width)`` of the camera images; default (224, 224).
        kwargs: passed to the family's constructor (e.g. ``width``, ``height``).
    """
    spec = task_spec(task)
    if isinstance(perturbations, str):
        raise ValueError(f"perturbations must be a list of specs, got the string {perturbations!r}")
    perturbations = split_name(task)[1] + tuple(perturbations)
    latency = [p for p in perturbations if LATENCY_SPEC.match(p)]
    if latency:
        raise ValueError(
            f"@{latency[0]} is inference latency, a property of chunked execution: build the env "
            f"with geoaac_gym.make({task!r}) (ChunkedExecutionWrapper(inference_delay=...))"
        )
    limit = spec.max_episode_steps if max_episode_steps is None else max_episode_steps
    if isinstance(limit, bool) or not isinstance(limit, (int, np.integer)) or limit < 1:
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps!r}")
    if spec.family == "metaworld" and limit > 500:
        raise ValueError(
            f"MetaWorld episodes end at 500 steps; max_episode_steps={limit} is too long"
        )
    if render_mode not in (None, "rgb_array", "depth_array"):
        raise ValueError(
            f"render_mode must be None, 'rgb_array' or 'depth_array', got {render_mode!r}"
        )
    if flat_obs and not spec.dict_obs:
        raise ValueError(
            f"flat_obs=True is for dict-observation tasks; {spec.name} has Box observations"
        )
    if cameras is None and image_size is not None:
        raise ValueError(f"image_size={image_size!r} needs cameras=(...) to render")
    if cameras is not None and spec.dict_obs and not flat_obs:
        raise ValueError(
            f"cameras on {spec.name} need flat_obs=True: agent_pos is the flat "
            "[observation, desired_goal] vector"
        )

    default_mujoco_gl()  # before MetaWorld / Gymnasium import MuJoCo
    env = _make_family_env(spec, cast("_RenderMode | None", render_mode), camera, **kwargs)
    # The task's layout travels with the env: ChunkedExecutionWrapper(env) finds it with
    # env.get_wrapper_attr("action_layout"), so the raw wrapper and geoaac_gym.make agree.
    cast(Any, env.unwrapped).action_layout = spec.layout
    if time_limit:
        env = gym.wrappers.TimeLimit(env, int(limit))
    criterion = {"metaworld": "success", "robotics": "is_success"}.get(
        spec.family, "reacher" if spec.env_name.startswith("Reacher") else "pusher"
    )
    env = SuccessInfo(env, criterion)
    for perturbation in perturbations:
        env = _perturbation(perturbation)(env)
    if flat_obs:
        env = FlattenGoalObservation(env)
    if cameras is not None:
        env = _with_pixels(env, spec, cameras, image_size)
    return env


def _with_pixels(
    env: gym.Env, spec: TaskSpec, cameras: Sequence[str], image_size: Sequence[int] | None
) -> gym.Env:
    """``env`` with camera images beside its (flat) state: the outermost wrapper, so that
    ``agent_pos`` is the observation every other wrapper made."""
    from geoaac_gym.envs.pixels import DEFAULT_IMAGE_SIZE, PixelObservation

    size = DEFAULT_IMAGE_SIZE if image_size is None else image_size
    try:
        return PixelObservation(env, cameras=cameras, image_size=size)
    except ValueError as exc:
        env.close()
        raise ValueError(f"{spec.name}: {exc}") from exc


def _perturbation(spec: str) -> Callable[[gym.Env], gym.Env]:
    try:
        from geoaac_gym.envs.perturbations import parse_perturbation
    except ImportError as exc:  # pragma: no cover - the module ships with the package
        raise ValueError(
            f"perturbation {spec!r} needs geoaac_gym.envs.perturbations: {exc}"
        ) from exc
    return parse_perturbation(spec)


def _check_perturbations(perturbations: tuple[str, ...]) -> None:
    for perturbation in perturbations:
        if not LATENCY_SPEC.match(perturbation):
            _perturbation(perturbation)
