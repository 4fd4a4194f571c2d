"""Expert policies for the tasks of ``geoaac_gym.envs``: scripted, or small NumPy MLPs.

:func:`expert_for` returns an :class:`Expert` for one of our task names:

* ``"metaworld/<name>-v3"`` (all 50 MetaWorld v3 tasks): MetaWorld's own scripted policy;
* ``"robotics/FetchReach-v4"``, ``"robotics/FetchPush-v4"``,
  ``"robotics/FetchPickAndPlace-v4"``: the scripted controllers below, on the Fetch dict
  observation or the flat ``[observation, desired_goal]`` of ``flat_obs=True``;
* ``"mujoco/Reacher-v5"``, ``"mujoco/Pusher-v5"``: SAC actors trained by
  :mod:`geoaac_gym.envs.train_sac_expert`, run in NumPy from ``experts_data/sac_<env>.npz``.

The Fetch observation indices the controllers read, and each expert's success rate, are in
``envs/EXPERTS.md``.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

DATA_DIR = Path(__file__).parent / "experts_data"

FETCH_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4")
SAC_TASKS = ("Reacher-v5", "Pusher-v5")


@runtime_checkable
class Expert(Protocol):
    """One observation in, one action out; ``reset()`` at every episode start."""

    name: str

    def __call__(self, obs: Any) -> np.ndarray: ...

    def reset(self) -> None: ...


# ---------------------------------------------------------------------------------------
# MetaWorld
# ---------------------------------------------------------------------------------------


def metaworld_names() -> list[str]:
    """The 50 MetaWorld v3 task names that have a scripted policy (``reach-v3`` ...)."""
    from metaworld.policies import ENV_POLICY_MAP

    return sorted(ENV_POLICY_MAP)


class MetaWorldExpert:
    """MetaWorld's scripted policy for one task (stateless; reads the 39-d observation)."""

    def __init__(self, env_name: str) -> None:
        from metaworld.policies import ENV_POLICY_MAP

        if env_name not in ENV_POLICY_MAP:
            raise ValueError(f"MetaWorld has no scripted policy for {env_name!r}")
        # metaworld types the map's values as its abstract Policy; each is a concrete one
        self._policy = ENV_POLICY_MAP[env_name]()  # type: ignore[abstract]
        self.name = f"metaworld-scripted/{env_name}"

    def reset(self) -> None:
        pass

    def __call__(self, obs: Any) -> np.ndarray:
        with warnings.catch_warnings():
            # "Constant(s) may be too high": MetaWorld's policies clip their own actions.
            warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
            a = self._policy.get_action(np.asarray(obs, dtype=np.float64))
        return np.clip(np.asarray(a, dtype=np.float32), -1.0, 1.0)


# ---------------------------------------------------------------------------------------
# Fetch scripted controllers
# ---------------------------------------------------------------------------------------

# Metres per unit action in the Fetch position control: the action's xyz part moves the mocap
# target by 0.05 m per unit; its gripper part opens (+1) or closes (-1) the fingers.
_STEP = 0.05


def _move(grip: np.ndarray, target: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """The position action that moves ``grip`` toward ``target`` (one step at most)."""
    return np.clip(gain * (np.asarray(target) - grip) / _STEP, -1.0, 1.0)


def _split(obs: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(observation, desired_goal)`` from the dict observation, or from the flat vector
    ``concatenate([observation, desired_goal])`` (the registry's ``flat_obs=True``)."""
    if isinstance(obs, dict):
        return np.asarray(obs["observation"], dtype=np.float64), np.asarray(
            obs["desired_goal"], dtype=np.float64
        )
    flat = np.asarray(obs, dtype=np.float64)
    if flat.shape not in ((13,), (28,)):
        raise TypeError(
            "Fetch experts take the dict observation, or [observation, desired_goal] flat "
            f"(13 values for Reach, 28 for Push/PickAndPlace); got shape {flat.shape}"
        )
    return flat[:-3], flat[-3:]


class FetchReachExpert:
    """Proportional control of the grip (``observation[0:3]``) to ``desired_goal``."""

    name = "scripted/FetchReach"

    def __init__(self, gain: float = 2.0) -> None:
        self.gain = gain

    def reset(self) -> None:
        pass

    def __call__(self, obs: Any) -> np.ndarray:
        o, goal = _split(obs)
        return np.append(_move(o[0:3], goal, self.gain), 0.0).astype(np.float32)


class FetchPushExpert:
    """Push the block to the goal along the block-to-goal line.

    Each step (stateless, from the observation): let ``d`` be the unit vector from block to
    goal in the table plane and ``behind = block - 0.06 d`` the contact point behind it.

    1. If the grip is not lined up behind the block (lateral offset from the line > 0.02 m,
       or not at least 0.03 m behind the block's centre along ``d``), it lifts to a safe
       height (0.06 m above the block centre), moves over ``behind`` and descends there.
    2. Lined up and low, it pushes: the target is ``behind + 0.05 d`` with the lateral error
       corrected, i.e. it drives the block along ``d``; the push slows near the goal so that
       the block stops on it.
    3. Within 0.01 m of the goal it holds still.
    """

    name = "scripted/FetchPush"

    def __init__(self, contact: float = 0.06, safe_height: float = 0.06) -> None:
        self.contact = contact
        self.safe_height = safe_height

    def reset(self) -> None:
        pass

    def __call__(self, obs: Any) -> np.ndarray:
        o, goal = _split(obs)
        grip, obj = o[0:3], o[3:6]
        to_goal = goal[:2] - obj[:2]
        dist = float(np.linalg.norm(to_goal))
        if dist < 0.01:
            return np.zeros(4, dtype=np.float32)
        d = to_goal / dist
        rel = grip[:2] - obj[:2]
        along = float(rel @ d)  # negative: behind the block
        lateral = float(rel @ np.array([-d[1], d[0]]))
        behind = obj[:2] - self.contact * d
        low_z = obj[2] - 0.01
        lined_up = abs(lateral) < 0.02 and along < -0.03
        if lined_up:
            if grip[2] > low_z + 0.02:  # still above the block line: descend in place
                target = np.array([behind[0], behind[1], low_z])
                return np.append(_move(grip, target, 2.0), 0.0).astype(np.float32)
            # Push along d; slow down over the last few centimetres.
            advance = min(0.05, max(0.01, dist))
            xy = grip[:2] + advance * d - lateral * np.array([-d[1], d[0]])
            target = np.array([xy[0], xy[1], low_z])
            return np.append(_move(grip, target, 1.0), 0.0).astype(np.float32)
        # Not lined up: go over the contact point at a safe height, then come down.
        safe_z = obj[2] + self.safe_height
        if np.linalg.norm(grip[:2] - behind) > 0.015:
            if grip[2] < safe_z - 0.02 and np.linalg.norm(rel) < 0.1:
                # Near the block and low: first go up (avoid knocking it).
                target = np.array([grip[0], grip[1], safe_z])
            else:
                target = np.array([behind[0], behind[1], safe_z])
            return np.append(_move(grip, target, 2.0), 0.0).astype(np.float32)
        target = np.array([behind[0], behind[1], low_z])
        return np.append(_move(grip, target, 2.0), 0.0).astype(np.float32)


class FetchPickAndPlaceExpert:
    """Grasp the block from above, lift it and carry it to the goal (stateful).

    Phases: ``approach`` (open gripper, move 0.08 m above the block), ``descend`` (open, go
    down to the block centre), ``close`` (close the fingers for a few steps), ``carry`` (keep
    closed, lift, move the block to the goal; the target is corrected by the block-to-grip
    offset). If the block drops out of the hand during ``carry`` (``||object - grip|| >
    0.03``), it starts again from ``approach``. Call ``reset()`` at every episode start.
    """

    name = "scripted/FetchPickAndPlace"

    def __init__(self, hover: float = 0.08, close_steps: int = 4) -> None:
        self.hover = hover
        self.close_steps = close_steps
        self.reset()

    def reset(self) -> None:
        self.phase = "approach"
        self._closing = 0

    def __call__(self, obs: Any) -> np.ndarray:
        o, goal = _split(obs)
        grip, obj = o[0:3], o[3:6]
        rel = obj - grip
        if self.phase == "carry" and np.linalg.norm(rel) > 0.03:
            self.phase = "approach"
        if self.phase == "approach":
            target = obj + np.array([0.0, 0.0, self.hover])
            if np.linalg.norm((grip - target)[:2]) < 0.01 and grip[2] > obj[2] + 0.02:
                self.phase = "descend"
            else:
                # Rise first if low and not above the block.
                if grip[2] < obj[2] + 0.04 and np.linalg.norm(rel[:2]) > 0.02:
                    target = np.array([grip[0], grip[1], obj[2] + self.hover])
                return np.append(_move(grip, target, 2.0), 1.0).astype(np.float32)
        if self.phase == "descend":
            target = obj.copy()
            if np.linalg.norm(grip - target) < 0.01:
                self.phase = "close"
                self._closing = 0
            else:
                return np.append(_move(grip, target, 2.0), 1.0).astype(np.float32)
        if self.phase == "close":
            self._closing += 1
            if self._closing >= self.close_steps:
                self.phase = "carry"
            return np.append(_move(grip, obj, 2.0), -1.0).astype(np.float32)
        # carry: place the block (not the grip) on the goal
        target = goal - rel
        if np.linalg.norm((goal - obj)[:2]) > 0.02 and grip[2] < obj[2] + 0.01:
            target[2] = max(target[2], grip[2])
        return np.append(_move(grip, target, 2.0), -1.0).astype(np.float32)


# ---------------------------------------------------------------------------------------
# SAC actors in NumPy
# ---------------------------------------------------------------------------------------


class MLPActor:
    """The deterministic SAC actor ``low + (tanh(mu(relu-MLP(obs))) + 1) / 2 (high - low)``.

    Loaded from ``sac_<env>.npz`` (``allow_pickle=False``) and ``sac_<env>.json``, which
    :mod:`geoaac_gym.envs.train_sac_expert` writes. Accepts one observation ``(obs_dim,)``
    or a batch ``(n, obs_dim)``.
    """

    def __init__(self, npz_path: str | Path, json_path: str | Path | None = None) -> None:
        npz_path = Path(npz_path)
        with np.load(npz_path, allow_pickle=False) as f:
            self.arrays = {k: f[k].astype(np.float32) for k in f.files}
        n = 0
        while f"W{n}" in self.arrays:
            n += 1
        self.layers = [(self.arrays[f"W{i}"], self.arrays[f"b{i}"]) for i in range(n)]
        self.W_mu, self.b_mu = self.arrays["W_mu"], self.arrays["b_mu"]
        self.low, self.high = self.arrays["action_low"], self.arrays["action_high"]
        json_path = Path(json_path) if json_path else npz_path.with_suffix(".json")
        self.meta = json.loads(json_path.read_text()) if json_path.exists() else {}
        self.name = f"sac/{self.meta.get('env_id', npz_path.stem)}"

    def reset(self) -> None:
        pass

    def __call__(self, obs: Any) -> np.ndarray:
        h = np.asarray(obs, dtype=np.float32)
        for W, b in self.layers:
            h = np.maximum(h @ W.T + b, 0.0)
        a = np.tanh(h @ self.W_mu.T + self.b_mu)
        return self.low + 0.5 * (a + 1.0) * (self.high - self.low)


# ---------------------------------------------------------------------------------------
# Lookup
# ---------------------------------------------------------------------------------------

_FETCH: dict[str, Callable[[], Expert]] = {
    "FetchReach-v4": FetchReachExpert,
    "FetchPush-v4": FetchPushExpert,
    "FetchPickAndPlace-v4": FetchPickAndPlaceExpert,
}


def expert_tasks() -> list[str]:
    """Every task name that :func:`expert_for` accepts."""
    return (
        [f"metaworld/{n}" for n in metaworld_names()]
        + [f"robotics/{n}" for n in FETCH_TASKS]
        + [f"mujoco/{n}" for n in SAC_TASKS]
    )


def expert_for(task: str, data_dir: str | Path | None = None) -> Expert:
    """The expert for one of our task names (``"metaworld/push-v3"``, ...).

    ``data_dir`` overrides where the SAC checkpoints are read from. Raises ``ValueError``
    (listing the tasks with experts) for any other name.
    """
    suite, _, name = task.partition("/")
    if suite == "metaworld" and name in metaworld_names():
        return MetaWorldExpert(name)
    if suite == "robotics" and name in _FETCH:
        return _FETCH[name]()
    if suite == "mujoco" and name in SAC_TASKS:
        path = Path(data_dir or DATA_DIR) / f"sac_{name}.npz"
        if not path.exists():
            raise FileNotFoundError(
                f"no SAC checkpoint at {path}; train one with "
                f"`geoaac-gym train-sac-expert --env {name} --steps N`"
            )
        return MLPActor(path)
    mw = metaworld_names()
    raise ValueError(
        f"no expert for task {task!r}. Tasks with experts: "
        f"metaworld/<name> for the {len(mw)} MetaWorld v3 tasks ({', '.join(mw)}); "
        + ", ".join(f"robotics/{n}" for n in FETCH_TASKS)
        + ", "
        + ", ".join(f"mujoco/{n}" for n in SAC_TASKS)
        + ". robotics/FetchSlide-v4 has no expert (the puck slides on after a strike, which "
        "the 0.05 m position controller cannot time reliably)."
    )
