"""Camera images beside the state: the observations of vision policies (LeRobot's).

:class:`PixelObservation` turns a MuJoCo env's state vector into LeRobot's gym-env
observation, ``{"agent_pos": state, "pixels": {camera: (height, width, 3) uint8}}``; build it
with ``make_env(task, cameras=(...), image_size=(h, w))`` or ``geoaac_gym.make(...,
cameras=...)``. :func:`camera_names` lists what an env offers:

* MetaWorld: ``topview``, ``corner``, ``corner2``, ``corner3``, ``corner4``,
  ``behindGripper``, ``gripperPOV``. LeRobot's MetaWorld env moves ``corner2`` to
  ``corner4``'s place: what its datasets call ``corner2`` is ``corner4`` here.
* Fetch: ``head_camera_rgb``, ``gripper_camera_rgb``, ``lidar``, ``external_camera_0``.
* every family: ``"default"``, the free camera of ``render_mode="rgb_array"``.

Frames are upright: a fixed camera whose image "up" points downwards in the world
(MetaWorld's ``corner`` cameras) is turned by 180 degrees, as LeRobot does.
"""

from __future__ import annotations

import itertools
import weakref
from collections.abc import Callable, Iterator, Sequence
from typing import Any, cast

import gymnasium as gym
import numpy as np

from geoaac_gym.utils.mujoco_gl import default_mujoco_gl

__all__ = [
    "DEFAULT_IMAGE_SIZE",
    "FREE_CAMERA",
    "LazyPixels",
    "PixelObservation",
    "camera_names",
    "check_image_size",
]

#: ``(height, width)`` of the frames when ``image_size`` is not given.
DEFAULT_IMAGE_SIZE = (224, 224)

#: The name of the free camera every env offers besides its model's cameras.
FREE_CAMERA = "default"

_PENDING = object()  # a LazyPixels value not rendered yet


def camera_names(env: gym.Env) -> tuple[str, ...]:
    """The camera names ``env`` can render: its MuJoCo model's cameras, then ``"default"``."""
    import mujoco

    model = _model(env)
    named = (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam))
    return (*(name for name in named if name), FREE_CAMERA)


def check_image_size(image_size: Any) -> tuple[int, int]:
    """``image_size`` as ``(height, width)``, two integers >= 1, else a ``ValueError``.

    >>> check_image_size([96, 128])
    (96, 128)
    """
    values = tuple(image_size) if isinstance(image_size, (tuple, list)) else None
    if (
        values is None
        or len(values) != 2
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in values)
        or min(values) < 1
    ):
        raise ValueError(
            f"image_size must be (height, width), two integers >= 1, e.g. (224, 224); "
            f"got {image_size!r}"
        )
    return int(values[0]), int(values[1])


def _check_cameras(cameras: Any, valid: tuple[str, ...], env_name: str) -> tuple[str, ...]:
    """``cameras`` as a tuple of distinct names of ``valid``, else a ``ValueError``."""
    names = ", ".join(valid)
    if isinstance(cameras, str) or not isinstance(cameras, Sequence) or not cameras:
        hint = f" (one camera: ({cameras!r},))" if isinstance(cameras, str) else ""
        raise ValueError(
            f"cameras must be a non-empty sequence of camera names, got {cameras!r}{hint}; "
            f"cameras of {env_name}: {names}"
        )
    unknown = [c for c in cameras if c not in valid]
    if unknown:
        raise ValueError(
            f"cameras: {unknown[0]!r} is no camera of {env_name}; its cameras: {names}"
        )
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras must be distinct, got {list(cameras)!r}")
    return tuple(cameras)


def _model(env: gym.Env) -> Any:
    model = getattr(env.unwrapped, "model", None)
    if model is None or not hasattr(env.unwrapped, "data"):
        raise ValueError(
            f"PixelObservation needs a MuJoCo env (env.unwrapped.model and .data), got "
            f"{type(env.unwrapped).__name__}"
        )
    return model


class LazyPixels(dict):
    """``{camera: image}`` whose images are rendered the first time they are read.

    A plain ``dict`` to every reader (``obs["pixels"]["corner2"]``, ``items()``, ``dict(...)``,
    ``Dict.contains``, pickling, copies): reading a camera renders its frame from the simulator
    state the observation was taken in, once. An observation nobody reads costs no frame,
    which is why a chunked step renders once per decision, not once per sub-step.
    """

    __slots__ = ("__weakref__", "_render")

    def __init__(self, cameras: Sequence[str], render: Callable[[str], np.ndarray]) -> None:
        super().__init__(dict.fromkeys(cameras, _PENDING))
        self._render = render

    def __getitem__(self, camera: str) -> np.ndarray:
        value = dict.__getitem__(self, camera)
        if value is _PENDING:
            value = self._render(camera)
            dict.__setitem__(self, camera, value)
        return value

    @property
    def rendered(self) -> bool:
        """Whether every camera's frame exists already."""
        return all(v is not _PENDING for v in dict.values(self))

    def materialize(self) -> dict[str, np.ndarray]:
        """Render what is missing; a plain ``dict`` of the frames."""
        return {camera: self[camera] for camera in dict.keys(self)}

    # Every way to read the values goes through __getitem__: overriding __iter__ also makes
    # CPython's dict(x) / {**x} take the keys()-and-__getitem__ path instead of copying storage.
    def __iter__(self) -> Iterator[str]:
        return iter(dict.keys(self))

    def get(self, camera: str, default: Any = None) -> Any:
        return self[camera] if camera in self else default

    def values(self) -> Any:
        self.materialize()
        return dict.values(self)

    def items(self) -> Any:
        self.materialize()
        return dict.items(self)

    def pop(self, camera: str, *default: Any) -> Any:
        if camera in self:
            self[camera]
        return dict.pop(self, camera, *default)

    def popitem(self) -> tuple[str, np.ndarray]:
        self.materialize()
        return dict.popitem(self)

    def setdefault(self, camera: str, default: Any = None) -> Any:
        return self[camera] if camera in self else dict.setdefault(self, camera, default)

    def copy(self) -> dict[str, np.ndarray]:
        return self.materialize()

    __copy__ = copy

    def __deepcopy__(self, memo: dict[int, Any]) -> dict[str, np.ndarray]:
        return {camera: image.copy() for camera, image in self.materialize().items()}

    def __reduce__(self) -> tuple[Any, ...]:
        return (dict, (self.materialize(),))  # a plain dict on the other side

    def __eq__(self, other: object) -> bool:
        if isinstance(other, LazyPixels):
            other = other.materialize()
        return dict.__eq__(self.materialize(), other)

    def __ne__(self, other: object) -> bool:
        return not self == other

    __hash__ = None

    def __repr__(self) -> str:
        shapes = {c: "pending" if v is _PENDING else v.shape for c, v in dict.items(self)}
        return f"LazyPixels({shapes})"


class PixelObservation(
    gym.Wrapper[dict[str, Any], Any, np.ndarray, Any], gym.utils.RecordConstructorArgs
):
    """Adds camera images to a MuJoCo env's observation, in LeRobot's gym-env convention.

    The observation becomes ``{"agent_pos": obs, "pixels": {camera: image}}``: ``agent_pos``
    the inner env's observation (the same array), each image a ``(height, width, 3)`` uint8
    RGB frame, upright; the observation space is the matching ``Dict``. Frames are rendered
    when first read (:class:`LazyPixels`), from the simulator state the observation was taken
    in, so sub-steps whose observations nobody reads cost no frame. Unread frames are
    rendered before the next ``reset``, and none can be after ``close``. Rendering is
    headless (``MUJOCO_GL=egl`` unless set) and reproducible: the same seed and actions give
    the same images.

    Args:
        env: a MuJoCo env (``env.unwrapped.model`` / ``.data``) with a ``Box`` observation space
            (flatten dict observations first: ``make_env(..., flat_obs=True)``).
        cameras: the camera names to render, at least one (:func:`camera_names`).
        image_size: ``(height, width)`` of every frame.

    Example:
        >>> from geoaac_gym.envs import make_env
        >>> env = make_env("metaworld/push-v3", cameras=("corner2",), image_size=(96, 128))
        >>> obs, info = env.reset(seed=0)
        >>> obs["agent_pos"].shape, obs["pixels"]["corner2"].shape, obs["pixels"]["corner2"].dtype
        ((39,), (96, 128, 3), dtype('uint8'))
        >>> env.close()

    Change logs:
        * v0.4.0 - Initially added.
    """

    def __init__(
        self,
        env: gym.Env,
        cameras: Sequence[str] = ("corner2",),
        image_size: Sequence[int] = DEFAULT_IMAGE_SIZE,
    ) -> None:
        default_mujoco_gl()  # before MuJoCo is first imported: headless rendering
        import mujoco

        size = check_image_size(image_size)
        valid = camera_names(env)
        env_name = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        cameras = _check_cameras(cameras, valid, env_name)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(
                f"PixelObservation needs a Box observation space (the state it keeps as "
                f"agent_pos), got {space}; flatten dict observations first (flat_obs=True)"
            )
        gym.utils.RecordConstructorArgs.__init__(self, cameras=cameras, image_size=size)
        gym.Wrapper.__init__(self, env)
        self.cameras, self.image_size = cameras, size
        frame = gym.spaces.Box(0, 255, (*size, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(
            {"agent_pos": space, "pixels": gym.spaces.Dict({c: frame for c in cameras})}
        )

        model = _model(env)
        model.vis.quality.shadowsize = 0  # before any renderer is made: a shadow map is slow
        height, width = size  # the offscreen buffer must hold the frame
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        self._mujoco, self._model = mujoco, model
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION  # everything a step carries on
        self._state_size = mujoco.mj_stateSize(model, self._spec)
        self._views = {c: self._view(c) for c in cameras}
        self._turned = _upside_down(mujoco, model, cameras)
        # One renderer (all cameras share the size) and one scratch MjData, made on the first
        # frame and closed by close().
        self._renderer: Any = None
        self._scratch: Any = None
        # This episode's observations still referenced somewhere (LazyPixels is unhashable).
        self._unread: weakref.WeakValueDictionary[int, LazyPixels] = weakref.WeakValueDictionary()
        self._taken = itertools.count()
        self._closed = False

    def _view(self, camera: str) -> Any:
        """What ``Renderer.update_scene`` takes: a model camera's name, or the free camera."""
        if camera != FREE_CAMERA:
            return camera
        mujoco = self._mujoco
        view = mujoco.MjvCamera()
        mujoco.mjv_defaultFreeCamera(self._model, view)
        renderer = getattr(self.env.unwrapped, "mujoco_renderer", None)
        for key, value in (getattr(renderer, "default_cam_config", None) or {}).items():
            if isinstance(value, np.ndarray):  # as Gymnasium's MujocoRenderer applies it
                getattr(view, key)[:] = value
            else:
                setattr(view, key, value)
        return view

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        for pixels in list(self._unread.values()):  # before reset moves the model's objects
            pixels.materialize()
        self._unread.clear()
        obs, info = self.env.reset(seed=seed, options=options)
        # Gymnasium-Robotics places its target marker in the model only before rendering.
        place_markers = getattr(self.env.unwrapped, "_render_callback", None)
        if callable(place_markers):
            place_markers()
        return self._observation(obs), info

    def step(self, action: Any) -> tuple[dict[str, Any], Any, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._observation(obs), reward, terminated, truncated, info

    def _observation(self, obs: Any) -> dict[str, Any]:
        state = np.empty(self._state_size)
        data = cast(Any, self.env.unwrapped).data  # a MuJoCo env: checked in __init__
        self._mujoco.mj_getState(self._model, data, state, self._spec)
        pixels = LazyPixels(self.cameras, lambda camera: self._render(camera, state))
        self._unread[next(self._taken)] = pixels
        return {"agent_pos": obs, "pixels": pixels}

    def _render(self, camera: str, state: np.ndarray) -> np.ndarray:
        """The frame of ``camera`` in the simulator state ``state`` (``mj_getState``'s)."""
        if self._closed:
            raise RuntimeError(
                "the env was closed before these pixels were read: read obs['pixels'] before "
                "env.close()"
            )
        mujoco = self._mujoco
        if self._renderer is None:
            height, width = self.image_size
            try:
                self._renderer = mujoco.Renderer(self._model, height, width)
            except mujoco.FatalError as exc:  # e.g. MuJoCo imported before MUJOCO_GL was set
                raise RuntimeError(
                    f"no offscreen OpenGL context for the camera images ({exc}); without a "
                    "display, set MUJOCO_GL=egl (or osmesa) before MuJoCo is first imported"
                ) from exc
            self._scratch = mujoco.MjData(self._model)
        mujoco.mj_setState(self._model, self._scratch, state, self._spec)
        mujoco.mj_forward(self._model, self._scratch)
        self._renderer.update_scene(self._scratch, camera=self._views[camera])
        frame = self._renderer.render()
        return np.ascontiguousarray(frame[::-1, ::-1]) if self._turned[camera] else frame

    def close(self) -> None:
        self._closed = True
        self._unread.clear()
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()


def _upside_down(mujoco: Any, model: Any, cameras: Sequence[str]) -> dict[str, bool]:
    """Which ``cameras`` come out upside down: a fixed or tracking camera whose image "up" (its
    y axis) points downwards in the world at the model's rest pose, decided once, so a camera's
    frames turn by 180 degrees always or never. The free camera is left as MuJoCo renders it."""
    rest = mujoco.MjData(model)
    mujoco.mj_forward(model, rest)
    modes = (mujoco.mjtCamLight.mjCAMLIGHT_FIXED, mujoco.mjtCamLight.mjCAMLIGHT_TRACK)
    flips = {}
    for camera in cameras:
        index = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        flips[camera] = bool(
            camera != FREE_CAMERA
            and int(model.cam_mode[index]) in modes
            and rest.cam_xmat[index].reshape(3, 3)[2, 1] < 0.0
        )
    return flips
