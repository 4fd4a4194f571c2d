"""Exact snapshots of an env's state, for counterfactual branching.

:func:`snapshot` saves the state of an env built by :func:`geoaac_gym.make` (or of any other
wrapper chain over a MuJoCo env) at a decision; :func:`restore` puts it back into the same
objects, so that the same actions afterwards give bit-identical observations, rewards,
``terminated``/``truncated`` and ``info``, however often it is restored::

    snap = geoaac_gym.snapshot(env, rngs=(rng,))   # rng: the policy's noise generator
    for candidate in candidates:
        geoaac_gym.restore(env, snap)              # env and rng as they were at the snapshot
        ...                                        # run this continuation

A snapshot holds, found by one walk of the chain (each wrapper, ``env.unwrapped`` and the
``stateful`` selectors the layers hold):

* the simulation: MuJoCo's integration state (``mj_getState``, ``mjSTATE_INTEGRATION``), every
  other array of ``data`` whose size the model fixes, and the model's parameter arrays (not
  its assets: meshes, textures, BVH, height fields, skins, flexes);
* each layer's own attributes, deep-copied, less what is structure: other layers and
  selectors, MuJoCo objects, renderers, modules, functions and the
  :class:`~geoaac_gym.execution.ExecutionContext`;
* the states of the generators passed as ``rngs``.

:func:`restore` writes fresh copies into the same objects (attributes set since are
removed), so references to the env, its layers, its selector, ``data`` and ``model`` stay
valid; references to attribute values (``env.unwrapped.np_random``) are replaced. Contacts
and constraint rows are recomputed (``mj_forward``); solver statistics, warnings and timers
are not restored. A snapshot refers to its env weakly.

Example:
    >>> import numpy as np, geoaac_gym
    >>> env = geoaac_gym.make("mujoco/Reacher-v5", selector="fixed-4", chunk_size=16)
    >>> _ = env.reset(seed=0)
    >>> chunk = {"actions": np.full((16, 2), 0.5)}
    >>> snap = geoaac_gym.snapshot(env)
    >>> first = env.step(chunk)
    >>> geoaac_gym.restore(env, snap)
    >>> again = env.step(chunk)
    >>> bool(np.array_equal(first[0], again[0])), first[1] == again[1]
    (True, True)
    >>> snap.layers
    ('ChunkedExecutionWrapper', 'TimeLimit', 'SuccessInfo', 'ReacherEnv')
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import sys
import types
import weakref
from collections.abc import Iterable
from typing import Any

import gymnasium as gym
import numpy as np

from geoaac_gym.execution import ExecutionContext
from geoaac_gym.selectors import HorizonSelector

__all__ = ["Snapshot", "restore", "snapshot"]

#: Model arrays left out: assets no task changes after loading (and the bulk of a model).
_MODEL_ASSETS = ("bvh_", "mesh_", "tex_", "hfield_", "skin_", "flex")
#: Data arrays sized by the step's contacts and constraints, which ``mj_forward`` recomputes.
_DATA_ARENA = ("efc_", "island_")
#: Classes whose instances are structure (a renderer, a viewer), by module.
_RENDERING_MODULES = ("gymnasium.envs.mujoco.mujoco_rendering",)
_CODE = (
    types.ModuleType,
    types.FunctionType,
    types.MethodType,
    types.BuiltinFunctionType,
    functools.partial,
)


@dataclasses.dataclass(frozen=True)
class _Physics:
    """A MuJoCo simulation's state: the integration state and copies of named arrays."""

    state: np.ndarray
    data: dict[str, np.ndarray]
    model: dict[str, np.ndarray]


@dataclasses.dataclass(frozen=True, eq=False)
class Snapshot:
    """The state of one env at one moment, for :func:`restore` (see the module docstring).

    Args:
        layers: the class names of the parts whose attributes it holds, outermost first:
            the wrappers, ``env.unwrapped``, then the stateful selectors.
        time: the simulation time (``data.time``) it was taken at.
    """

    layers: tuple[str, ...]
    time: float
    _env: weakref.ReferenceType[gym.Env] = dataclasses.field(repr=False)
    _parts: tuple[type, ...] = dataclasses.field(repr=False)
    _states: tuple[dict[str, Any], ...] = dataclasses.field(repr=False)
    _physics: _Physics = dataclasses.field(repr=False)
    _rngs: tuple[tuple[np.random.Generator, dict[str, Any]], ...] = dataclasses.field(repr=False)


def snapshot(env: gym.Env, rngs: Iterable[np.random.Generator] = ()) -> Snapshot:
    """The state of ``env`` now: what :func:`restore` puts back (see the module docstring).

    Args:
        env: a Gymnasium env whose ``unwrapped`` is a MuJoCo env (``model`` and ``data``), with
            any wrappers: what :func:`geoaac_gym.make` returns for every task of
            :mod:`geoaac_gym.envs` (MetaWorld, Fetch, Reacher, Pusher, perturbed or delayed).
        rngs: ``numpy.random.Generator`` objects outside the env whose states travel with the
            snapshot, such as the policy's noise generator (``policy.predict(..., rng=rng)``);
            :func:`restore` sets each of these generators back to its state, in place.

    Raises:
        ValueError: ``env`` is no Gymnasium env, a layer is no ``gymnasium.Wrapper``, its base
            env is not a MuJoCo env, an attribute cannot be copied, or ``rngs`` holds
            something other than generators.
    """
    generators = _generators(rngs)
    mujoco, parts = _mujoco_parts(env)
    structure = _structure(parts)
    memo = {id(obj): obj for obj in structure}
    states = tuple(_copy_state(part, memo) for part in parts)
    base: Any = env.unwrapped  # a MuJoCo env: checked by _mujoco_parts
    return Snapshot(
        layers=tuple(type(part).__name__ for part in parts),
        time=float(base.data.time),
        _env=weakref.ref(env),
        _parts=tuple(type(part) for part in parts),
        _states=states,
        _physics=_save_physics(mujoco, base.model, base.data),
        _rngs=tuple((g, copy.deepcopy(dict(g.bit_generator.state))) for g in generators),
    )


def restore(env: gym.Env, snap: Snapshot) -> None:
    """Put ``env`` back into the state ``snap`` holds, in place (see the module docstring).

    The same actions from here give what they gave after :func:`snapshot`, bit for bit, and
    so does a second restore of the same snapshot.

    Raises:
        ValueError: ``snap`` is no :class:`Snapshot`, was taken of another env, or the env's
            wrapper chain changed since.
    """
    if not isinstance(snap, Snapshot):
        raise ValueError(
            f"snap must be a Snapshot (from geoaac_gym.snapshot), got {type(snap).__name__}"
        )
    if snap._env() is not env:
        raise ValueError(
            "snap was taken of another env: a snapshot restores only into the env it was "
            "taken of (the same object)"
        )
    mujoco, parts = _mujoco_parts(env)
    if tuple(type(part) for part in parts) != snap._parts:
        raise ValueError(
            f"the env's layers changed since the snapshot: it holds {list(snap.layers)}, "
            f"the env has {[type(part).__name__ for part in parts]}"
        )
    memo = {id(obj): obj for obj in _structure(parts)}
    copies = [{name: copy.deepcopy(v, memo) for name, v in s.items()} for s in snap._states]
    for part, state in zip(parts, copies, strict=True):
        _write_state(part, state)
    base: Any = env.unwrapped
    _load_physics(mujoco, base.model, base.data, snap._physics)
    for generator, state in snap._rngs:
        generator.bit_generator.state = copy.deepcopy(state)


# --- the parts of an env and what is structure -------------------------------------------------


def _mujoco_parts(env: gym.Env) -> tuple[Any, list[Any]]:
    """(the ``mujoco`` module, the parts): every layer outermost first, ``env.unwrapped``,
    then the stateful selectors the layers hold; refuses what this module cannot copy."""
    if not isinstance(env, gym.Env):
        hint = " (a vector env: snapshot each of its envs)" if hasattr(env, "num_envs") else ""
        raise ValueError(f"env must be a gymnasium.Env{hint}, got {type(env).__name__}")
    layers: list[Any] = []
    inner: Any = env
    while isinstance(inner, gym.Wrapper):
        layers.append(inner)
        inner = inner.env
    base = env.unwrapped
    if inner is not base:
        raise ValueError(
            f"{type(inner).__name__} wraps {type(base).__name__} without being a "
            "gymnasium.Wrapper: snapshot walks the chain through gymnasium.Wrapper.env"
        )
    layers.append(base)
    mujoco = sys.modules.get("mujoco")  # a MuJoCo env has imported it
    model, data = getattr(base, "model", None), getattr(base, "data", None)
    if mujoco is None or not (
        isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData)
    ):
        raise ValueError(
            f"snapshot supports MuJoCo envs (env.unwrapped.model a mujoco.MjModel, "
            f"env.unwrapped.data a mujoco.MjData: MetaWorld v3, Gymnasium-Robotics Fetch with "
            f"the mujoco bindings, Gymnasium MuJoCo); env.unwrapped is {type(base).__name__}"
        )
    parts = layers + _stateful_selectors(layers)
    for part in parts:
        if not hasattr(part, "__dict__"):
            raise ValueError(f"snapshot needs the attributes of {type(part).__name__} in __dict__")
    return mujoco, parts


def _stateful_selectors(layers: list[Any]) -> list[HorizonSelector]:
    """The ``stateful`` selectors the layers hold, and those these selectors hold in turn."""
    found: dict[int, HorizonSelector] = {}
    todo = list(layers)
    while todo:
        for value in getattr(todo.pop(), "__dict__", {}).values():
            if isinstance(value, HorizonSelector) and id(value) not in found:
                found[id(value)] = value
                todo.append(value)
    return [selector for selector in found.values() if selector.stateful]


def _is_structure(value: Any) -> bool:
    """What a layer refers to but does not own as state: other layers and selectors, MuJoCo
    objects and renderers, modules and functions, the execution context."""
    if isinstance(value, (gym.Env, HorizonSelector, ExecutionContext, *_CODE)):
        return True
    module = type(value).__module__
    return module.split(".")[0] == "mujoco" or module in _RENDERING_MODULES


def _structure(parts: list[Any]) -> list[Any]:
    """The objects copies must keep as they are: the parts and their structure attributes."""
    found = list(parts)
    for part in parts:
        found.extend(v for v in vars(part).values() if _is_structure(v))
    return found


def _copy_state(part: Any, memo: dict[int, Any]) -> dict[str, Any]:
    """Deep copies of ``part``'s own attributes, structure left out; one ``memo`` for all
    parts, so that values shared between attributes or layers stay shared in the copy."""
    state = {}
    for name, value in vars(part).items():
        if _is_structure(value):
            continue
        try:
            state[name] = copy.deepcopy(value, memo)
        except Exception as exc:  # any failure of a foreign __deepcopy__ / __reduce__
            raise ValueError(
                f"snapshot cannot copy {type(part).__name__}.{name} "
                f"({type(value).__name__}): {type(exc).__name__}: {exc}"
            ) from exc
    return state


def _write_state(part: Any, state: dict[str, Any]) -> None:
    """Set ``part``'s attributes to ``state``: attributes set since the snapshot go, and
    structure (a renderer made since, the layers) stays."""
    attrs = vars(part)
    for name in [n for n, v in attrs.items() if n not in state and not _is_structure(v)]:
        del attrs[name]
    for name, value in state.items():
        if not _is_structure(attrs.get(name)):
            attrs[name] = value


def _generators(rngs: Iterable[np.random.Generator]) -> tuple[np.random.Generator, ...]:
    if isinstance(rngs, np.random.Generator):
        raise ValueError("rngs must be a sequence of generators: pass rngs=(rng,)")
    generators = tuple(rngs)
    for g in generators:
        if not isinstance(g, np.random.Generator):
            raise ValueError(
                f"rngs must hold numpy.random.Generator objects, got {type(g).__name__}"
            )
    return generators


# --- the simulation ------------------------------------------------------------------------------

_FIELDS: dict[type, tuple[str, ...]] = {}


def _array_fields(obj: Any, skip: tuple[str, ...]) -> tuple[str, ...]:
    """The names of ``obj``'s NumPy array attributes (an ``MjModel`` or ``MjData``), less
    those starting with ``skip``; the same for every instance of a class, found once."""
    cls = type(obj)
    if cls not in _FIELDS:
        _FIELDS[cls] = tuple(
            name
            for name in dir(cls)
            if not name.startswith("_") and isinstance(getattr(obj, name), np.ndarray)
        )
    return tuple(name for name in _FIELDS[cls] if not name.startswith(skip))


def _save_physics(mujoco: Any, model: Any, data: Any) -> _Physics:
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return _Physics(
        state=state,
        # More than the integration state: an env may read the last step's frames before its
        # next mj_step (Fetch sets its mocap from the gripper's xpos); tasks move bodies and
        # sites at reset, hence the model's parameter arrays.
        data={n: getattr(data, n).copy() for n in _array_fields(data, _DATA_ARENA)},
        model={n: getattr(model, n).copy() for n in _array_fields(model, _MODEL_ASSETS)},
    )


def _load_physics(mujoco: Any, model: Any, data: Any, physics: _Physics) -> None:
    """The model's arrays, the integration state, contacts and constraints for it
    (``mj_forward``), then every saved array of ``data`` as it was."""
    for name, values in physics.model.items():
        np.copyto(getattr(model, name), values)
    mujoco.mj_setState(model, data, physics.state, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(model, data)
    for name, values in physics.data.items():
        live = getattr(data, name)
        if live.shape == values.shape:  # a size the model fixes: always, but never assumed
            np.copyto(live, values)
