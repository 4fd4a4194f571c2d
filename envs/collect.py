"""Expert demonstrations in Minari's format: ``geoaac-gym collect`` and its loader.

``geoaac-gym collect --suite metaworld-mt10 --episodes 50 --out DIR`` runs the expert of every
task (:func:`geoaac_gym.envs.experts.expert_for`) on seeded episodes and writes, per task, a
Minari dataset (Farama's format for offline RL/IL datasets, HDF5 storage) under
``DIR/datasets``. :func:`load_demonstrations` reads it back as dicts of NumPy arrays. The
layout, the diversity options and resuming are described in ``envs/DEMONSTRATIONS.md``; in
short:

* episode ``i`` of a task is reset with ``episode_seed(seed, i)``; attempts that fail (and
  are dropped) still use up their index, so a run is a pure function of its options;
* only successful episodes are kept unless ``include_failures`` is set;
* every finished episode is written at once (``DIR/staging/<task>/ep_<i>.npz``, via a
  temporary file and a rename), so a run that is interrupted resumes where it stopped: a
  rerun of the same command reuses the staged episodes and runs the missing ones;
* optional diversity, off by default: DART-style noise (the executed action is the expert's
  plus Gaussian noise, the recorded label is the expert's clean action) and a random
  per-episode speed (scale of the translation part of the action);
* optional multimodal demonstrations, off by default (``demo_style="multimodal"``, MetaWorld
  only): each episode takes one of several distinct paths and may pause
  (:mod:`geoaac_gym.envs.multimodal`); the strategy is stored per episode.

>>> from geoaac_gym.envs.collect import dataset_id
>>> dataset_id("metaworld/reach-v3")
'metaworld/reach-v3/expert-v0'
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
import warnings
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from geoaac_gym.envs.registry import (
    SUITES,
    TASKS,
    episode_seed,
    split_name,
    suite_tasks,
    task_layout,
    task_spec,
)

__all__ = [
    "CollectConfig",
    "CollectError",
    "collect",
    "dataset_id",
    "dataset_path",
    "expert_for_task",
    "load_demonstrations",
    "resolve_tasks",
    "run_episode",
]

#: Version of the staging layout and of the per-task ``config.json``.
FORMAT_VERSION = 1
DATASET_NAME = "expert-v0"
MANIFEST = "manifest.json"
STAGING = "staging"
DATASETS = "datasets"
#: The demonstration styles: the expert as is, or :mod:`geoaac_gym.envs.multimodal`.
DEMO_STYLES = ("expert", "multimodal")


# --- options ---------------------------------------------------------------------------------


class CollectError(ValueError):
    """A request that cannot be collected (unknown name, no expert, mismatched staging)."""


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What a collection run does per task (see ``geoaac-gym collect --help``).

    Attributes:
        episodes: episodes to keep per task (successful ones, unless ``include_failures``).
        seed: the run seed; episode ``i`` is reset with ``episode_seed(seed, i)``.
        include_failures: keep every attempt, failed or not (then ``episodes`` attempts run).
        max_attempts: attempts per task at most; ``None``: ``3 * episodes``.
        dart_noise: standard deviation of the Gaussian noise added to the executed action
            (action units; the space is [-1, 1] for MetaWorld and Fetch); 0: off.
        speed_range: ``(lo, hi)``: each episode scales the translation dims of the expert's
            action by ``s ~ U(lo, hi)``; ``None``: off (s = 1).
        flat_obs: for dict-observation tasks (Fetch), record ``[observation, desired_goal]``.
        max_episode_steps: the episode limit; ``None``: the task's (MetaWorld 500, Fetch 50).
        stop_on_success: end an episode at its first successful step (``terminated=True``).
        demo_style: ``"expert"`` (the expert as is) or ``"multimodal"`` (MetaWorld only: a
            path strategy and pauses drawn per episode from the episode seed, see
            :mod:`geoaac_gym.envs.multimodal`).
    """

    episodes: int = 50
    seed: int = 0
    include_failures: bool = False
    max_attempts: int | None = None
    dart_noise: float = 0.0
    speed_range: tuple[float, float] | None = None
    flat_obs: bool = False
    max_episode_steps: int | None = None
    stop_on_success: bool = False
    demo_style: str = "expert"

    def __post_init__(self) -> None:
        def integer(value: Any, name: str, low: int) -> None:
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")

        integer(self.episodes, "episodes", 1)
        integer(self.seed, "seed", 0)
        if self.max_attempts is not None:
            integer(self.max_attempts, "max_attempts", 1)
        if self.max_episode_steps is not None:
            integer(self.max_episode_steps, "max_episode_steps", 1)
        if not (isinstance(self.dart_noise, (int, float)) and 0 <= self.dart_noise < math.inf):
            raise ValueError(f"dart_noise must be a finite number >= 0, got {self.dart_noise!r}")
        if self.speed_range is not None:
            lo, hi = (float(v) for v in self.speed_range)
            if not (0 < lo <= hi < math.inf):
                raise ValueError(
                    f"speed_range must be (lo, hi) with 0 < lo <= hi, got {self.speed_range!r}"
                )
            object.__setattr__(self, "speed_range", (lo, hi))
        object.__setattr__(self, "dart_noise", float(self.dart_noise))
        if self.demo_style not in DEMO_STYLES:
            raise ValueError(
                f"demo_style must be one of {', '.join(DEMO_STYLES)}, got {self.demo_style!r}"
            )

    @property
    def attempts(self) -> int:
        """The attempt limit per task."""
        if self.include_failures:
            return self.episodes
        return 3 * self.episodes if self.max_attempts is None else self.max_attempts


def resolve_tasks(suites: Sequence[str] = (), tasks: Sequence[str] = ()) -> list[str]:
    """The task names of ``suites`` then ``tasks``, in order, without duplicates.

    Raises ``ValueError`` naming the valid suites or tasks for an unknown name.

    >>> resolve_tasks(["mujoco"], ["mujoco/Pusher-v5", "robotics/FetchReach-v4"])
    ['mujoco/Reacher-v5', 'mujoco/Pusher-v5', 'robotics/FetchReach-v4']
    """
    names: list[str] = []
    for suite in suites:
        if split_name(suite)[0] not in SUITES and split_name(suite)[0] in TASKS:
            raise ValueError(f"{suite!r} is a task, not a suite: pass it with --task")
        names.extend(suite_tasks(suite))
    for task in tasks:
        if split_name(task)[0] in SUITES:
            raise ValueError(f"{task!r} is a suite, not a task: pass it with --suite")
        task_spec(task)
        names.append(task)
    if not names:
        raise ValueError(
            f"no tasks given: pass --suite ({', '.join(SUITES)}) or --task (e.g. metaworld/push-v3)"
        )
    return list(dict.fromkeys(names))


# --- experts ---------------------------------------------------------------------------------


def expert_for_task(task: str, demo_style: str = "expert") -> Any:
    """The expert of ``task`` (a perturbation suffix is allowed): ``expert(obs) -> action``.

    :func:`geoaac_gym.envs.experts.expert_for` of the unperturbed task (the expert sees the
    perturbed env and corrects); with ``demo_style="multimodal"`` a
    :class:`~geoaac_gym.envs.multimodal.MultimodalExpert` of it. Raises ``ValueError`` for a
    task without an expert, or a multimodal request for a task outside MetaWorld.
    """
    from geoaac_gym.envs.experts import expert_for

    base = split_name(task)[0]
    if demo_style == "multimodal":
        if task_spec(base).family != "metaworld":
            raise ValueError(
                "--demo-style multimodal is for MetaWorld tasks (metaworld/<name>): its "
                "strategies re-route the scripted MetaWorld experts"
            )
        from geoaac_gym.envs.multimodal import MultimodalExpert

        return MultimodalExpert(base)
    if demo_style != "expert":
        raise ValueError(f"demo_style must be one of {', '.join(DEMO_STYLES)}, got {demo_style!r}")
    return expert_for(base)


def _expert_name(expert: Any) -> str:
    return str(getattr(expert, "name", type(expert).__name__))


# --- one episode -----------------------------------------------------------------------------


def _episode_rng(seed: int) -> np.random.Generator:
    # Separate from the env's generator: the same stream whatever the env draws.
    return np.random.default_rng(np.random.SeedSequence([seed, 0xD1A7]))


def run_episode(
    env: gym.Env,
    expert: Callable[[Any], np.ndarray],
    seed: int,
    config: CollectConfig,
    *,
    translation: Sequence[int] = (0, 1, 2),
    flatten: Callable[[Any], np.ndarray] | None = None,
) -> dict[str, Any]:
    """Run one expert episode from ``env.reset(seed=seed)``; returns its arrays.

    The expert sees the env's own observations (dicts for Fetch); ``flatten``, if given, maps
    them to the recorded ones. With ``T`` steps: ``observations`` (T+1, ...) (a dict of such
    arrays for dict observations), ``actions`` (T, A) — the labels, ``executed_actions``
    (T, A), ``rewards``, ``terminations``, ``truncations`` (T,), ``step_success`` (T+1,)
    (``info["success"]`` after reset and after every step), ``success`` (any step
    successful), ``seed`` and ``speed``. With ``config.demo_style == "multimodal"`` the
    expert is a :class:`~geoaac_gym.envs.multimodal.MultimodalExpert` whose plan is drawn
    from the episode seed (``expert.reset(rng=seed)``, a stream of its own), and the episode
    also holds ``strategy`` and ``strategy_info`` (its ``info()`` as JSON).
    """
    space = env.action_space
    low, high = space.low, space.high
    rng = _episode_rng(seed)
    speed = 1.0 if config.speed_range is None else float(rng.uniform(*config.speed_range))
    scale = np.ones(space.shape, dtype=np.float64)
    scale[list(translation)] = speed

    multimodal = config.demo_style == "multimodal"
    if multimodal:
        expert.reset(rng=int(seed))  # the plan depends on the episode seed alone
    elif hasattr(expert, "reset"):
        expert.reset()
    obs, info = env.reset(seed=int(seed))
    observations, actions, executed = [obs], [], []
    rewards, terminations, truncations = [], [], []
    step_success = [bool(info.get("success", False))]
    while True:
        label = np.clip(np.asarray(expert(obs), dtype=np.float64) * scale, low, high)
        action = label
        if config.dart_noise > 0:
            action = np.clip(label + rng.normal(0.0, config.dart_noise, label.shape), low, high)
        obs, reward, terminated, truncated, info = env.step(action.astype(space.dtype))
        success = bool(info.get("success", False))
        if config.stop_on_success and success:
            terminated = True
        observations.append(obs)
        actions.append(label.astype(space.dtype))
        executed.append(action.astype(space.dtype))
        rewards.append(float(reward))
        terminations.append(bool(terminated))
        truncations.append(bool(truncated))
        step_success.append(success)
        if terminated or truncated:
            break

    if flatten is not None:
        observations = [flatten(o) for o in observations]
    if isinstance(observations[0], dict):
        obs_arrays: Any = {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    else:
        obs_arrays = np.stack(observations)
    episode = {
        "observations": obs_arrays,
        "actions": np.stack(actions),
        "executed_actions": np.stack(executed),
        "rewards": np.asarray(rewards, dtype=np.float64),
        "terminations": np.asarray(terminations, dtype=bool),
        "truncations": np.asarray(truncations, dtype=bool),
        "step_success": np.asarray(step_success, dtype=bool),
        "success": bool(any(step_success)),
        "seed": int(seed),
        "speed": speed,
    }
    if multimodal:  # only then: expert-style episodes keep exactly their old keys
        episode["strategy"] = str(expert.strategy)
        episode["strategy_info"] = json.dumps(expert.info())
    return episode


# --- staging (resume) ------------------------------------------------------------------------


def _slug(task: str) -> str:
    """A file and Minari-id safe name: ``metaworld/push-v3@shift-0.3`` -> ``metaworld/push-v3_shift-0_3``."""
    return re.sub(r"[^-\w/]", "_", task.replace("@", "_"))


def dataset_id(task: str) -> str:
    """The Minari dataset id of a task's demonstrations: ``<family>/<env>/expert-v0``."""
    return f"{_slug(task)}/{DATASET_NAME}"


def dataset_path(out: str | os.PathLike, task: str) -> Path:
    """The Minari dataset directory of ``task`` under ``out`` (it holds ``data/``)."""
    return Path(out) / DATASETS / dataset_id(task)


def _staging_dir(out: Path, task: str) -> Path:
    return out / STAGING / _slug(task).replace("/", "__")


def _episode_file(staging: Path, index: int) -> Path:
    return staging / f"ep_{index:06d}.npz"


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_write(path: Path, write: Callable[[Any], None], mode: str = "wb") -> None:
    """Write ``path`` through a temporary file in the same directory and a rename."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, mode) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
    _fsync_dir(path.parent)


def _write_json(path: Path, data: Any) -> None:
    _atomic_write(path, lambda f: json.dump(data, f, indent=2, sort_keys=False), mode="w")


def _save_episode(path: Path, episode: dict[str, Any], index: int) -> None:
    arrays: dict[str, np.ndarray] = {}
    for key, value in episode.items():
        if key == "observations" and isinstance(value, dict):
            arrays.update({f"observations.{k}": np.asarray(v) for k, v in value.items()})
        else:
            arrays[key] = np.asarray(value)
    arrays["index"] = np.asarray(index)
    _atomic_write(path, lambda f: np.savez(f, **arrays))


def _load_episode(path: Path) -> dict[str, Any] | None:
    """A staged episode; ``None`` if the file cannot be read (it is then collected again)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        warnings.warn(f"re-collecting unreadable staged episode {path}: {exc}", stacklevel=2)
        return None
    obs_keys = sorted(k for k in data if k.startswith("observations."))
    if obs_keys:
        data["observations"] = {k.split(".", 1)[1]: data.pop(k) for k in obs_keys}
    for key, kind in (("success", bool), ("seed", int), ("index", int), ("speed", float)):
        data[key] = kind(data[key])
    for key in ("strategy", "strategy_info"):  # multimodal episodes only
        if key in data:
            data[key] = str(data[key])
    return data


def _clean_staging(staging: Path) -> None:
    for tmp in staging.glob(".ep_*.tmp-*"):  # left by a run that was killed mid-write
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


# --- the run ---------------------------------------------------------------------------------


class _Progress:
    """A tqdm bar per task when tqdm is installed; otherwise one line per episode."""

    def __init__(self, task: str, total: int, done: int, enabled: bool) -> None:
        self.task, self.total, self.enabled = task, total, enabled
        self.bar = None
        if enabled:
            try:
                from tqdm.auto import tqdm
            except ImportError:
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(total=total, initial=done, desc=task, unit="ep", file=sys.stderr)

    def episode(
        self, index: int, episode: dict[str, Any], kept: int, attempts: int, successes: int
    ):
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.n = kept
            self.bar.set_postfix(attempts=attempts, success=f"{successes / attempts:.0%}")
            return
        outcome = "success" if episode["success"] else "failure"
        steps = len(episode["rewards"])
        print(
            f"[{self.task}] episode {index} (seed {episode['seed']}): {outcome} in {steps} "
            f"steps; kept {kept}/{self.total}, {successes}/{attempts} attempts successful",
            file=sys.stderr,
            flush=True,
        )

    def message(self, text: str) -> None:
        if self.enabled:
            if self.bar is not None:
                self.bar.write(text, file=sys.stderr)
            else:
                print(text, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _versions() -> dict[str, str]:
    from importlib import metadata

    versions = {"python": sys.version.split()[0]}
    for dist in (
        "geoaac-gym", "minari", "h5py", "gymnasium", "gymnasium-robotics", "metaworld",
        "mujoco", "numpy",
    ):  # fmt: skip
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[dist] = metadata.version(dist)
    return versions


def _git_commit() -> dict[str, Any] | None:
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=10, check=True,
        ).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": bool(dirty)}


def _task_config(task: str, config: CollectConfig, expert: str, flat: bool) -> dict[str, Any]:
    """The settings an episode's arrays depend on: a rerun must match them to resume."""
    spec = task_spec(task)
    return {
        "format": FORMAT_VERSION,
        "task": task,
        "seed": config.seed,
        "expert": expert,
        "dart_noise": config.dart_noise,
        "speed_range": None if config.speed_range is None else list(config.speed_range),
        "flat_obs": flat,
        "max_episode_steps": config.max_episode_steps or spec.max_episode_steps,
        "stop_on_success": config.stop_on_success,
        "demo_style": config.demo_style,
    }


@contextlib.contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    """Point Minari at ``path`` (``MINARI_DATASETS_PATH``) for the duration of the block."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _requirements(task: str) -> list[str]:
    from importlib import metadata

    family = task_spec(task).family
    dists = ["geoaac-gym", "gymnasium", "mujoco"]
    dists += {"metaworld": ["metaworld"], "robotics": ["gymnasium-robotics"]}.get(family, [])
    out = []
    for dist in dists:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out.append(f"{dist}=={metadata.version(dist)}")
    return out


def _build_dataset(
    out: Path,
    task: str,
    episodes: list[dict[str, Any]],
    env: gym.Env,
    task_cfg: dict[str, Any],
) -> Path:
    """(Re)write the Minari dataset of ``task`` from its kept ``episodes``."""
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for i, ep in enumerate(episodes):
        executed = ep["executed_actions"]
        # Minari's infos hold T+1 rows (row 0: the reset); no action precedes the reset.
        executed = np.concatenate(
            [np.full((1, *executed.shape[1:]), np.nan, executed.dtype), executed]
        )
        buffers.append(
            EpisodeBuffer(
                id=i,
                seed=int(ep["seed"]),
                observations=ep["observations"],
                actions=ep["actions"],
                rewards=ep["rewards"],
                terminations=ep["terminations"],
                truncations=ep["truncations"],
                infos={"success": ep["step_success"], "executed_action": executed},
            )
        )
    root = out / DATASETS
    target = dataset_path(out, task)
    if target.exists():
        shutil.rmtree(target)
    options = ", ".join(f"{k}={v}" for k, v in task_cfg.items() if k not in ("format", "task"))
    with _minari_root(root), warnings.catch_warnings():
        # Minari advises setting author_email, code_permalink and eval_env: none apply here.
        warnings.filterwarnings("ignore", message=r"`\w+` is set to None")
        dataset = minari.create_dataset_from_buffers(
            dataset_id=dataset_id(task),
            buffer=buffers,
            env=env,
            algorithm_name=task_cfg["expert"],
            author="geoaac-gym collect",
            description=(
                f"Expert demonstrations of {task} collected by `geoaac-gym collect` ({options}). "
                "actions are the expert's labels; infos['executed_action'][t+1] is the action "
                "executed at step t (differs with DART noise); infos['success'] per step."
            ),
            requirements=_requirements(task),
        )
        dataset.storage.update_episode_metadata(
            [_episode_metadata(ep) for ep in episodes], range(len(episodes))
        )
        dataset.storage.update_metadata({"geoaac_gym_collect": json.dumps(task_cfg)})
    return target


def _episode_metadata(ep: dict[str, Any]) -> dict[str, Any]:
    """The Minari attributes of an episode (the strategy only for multimodal ones)."""
    meta = {"index": int(ep["index"]), "success": bool(ep["success"]), "speed": ep["speed"]}
    for key in ("strategy", "strategy_info"):
        if key in ep:
            meta[key] = str(ep[key])
    return meta


def _flattener(env: gym.Env) -> Callable[[Any], np.ndarray]:
    """The ``observation`` method of the env's :class:`FlattenGoalObservation` wrapper."""
    from geoaac_gym.envs.registry import FlattenGoalObservation

    while isinstance(env, gym.Wrapper):
        if isinstance(env, FlattenGoalObservation):
            return env.observation
        env = env.env
    raise RuntimeError("flat_obs=True built no FlattenGoalObservation wrapper")


def _make_env(task: str, config: CollectConfig, flat: bool) -> gym.Env:
    base, perturbations = split_name(task)
    kwargs: dict[str, Any] = {}
    if perturbations:
        kwargs["perturbations"] = list(perturbations)
    if config.max_episode_steps is not None:
        kwargs["max_episode_steps"] = config.max_episode_steps
    if flat:
        kwargs["flat_obs"] = True
    return gym.make(base, **kwargs)


def _check_staging(out: Path, task: str, task_cfg: dict[str, Any]) -> None:
    """Refuse to resume from episodes staged with other settings."""
    staging = _staging_dir(out, task)
    config_file = staging / "config.json"
    if not config_file.exists():
        return
    try:
        saved = json.loads(config_file.read_text())
    except ValueError:
        saved = {}
    if isinstance(saved, dict) and "format" in saved:
        saved.setdefault("demo_style", "expert")  # staged before the option existed
    if saved != task_cfg:
        diff = {k: (saved.get(k), v) for k, v in task_cfg.items() if saved.get(k) != v}
        raise CollectError(
            f"{staging} holds episodes of {task} collected with other settings "
            f"(setting: (staged, requested)) {diff}; rerun with the same options to resume, "
            "or pass --overwrite to discard them, or choose another --out"
        )


def _collect_task(
    out: Path, task: str, config: CollectConfig, progress: bool, overwrite: bool
) -> dict[str, Any]:
    spec = task_spec(task)
    expert = expert_for_task(task, config.demo_style)
    flat = config.flat_obs and spec.dict_obs
    task_cfg = _task_config(task, config, _expert_name(expert), flat)
    staging = _staging_dir(out, task)
    if overwrite:
        shutil.rmtree(staging, ignore_errors=True)
    _check_staging(out, task, task_cfg)
    staging.mkdir(parents=True, exist_ok=True)
    _clean_staging(staging)
    if not (staging / "config.json").exists():
        _write_json(staging / "config.json", task_cfg)

    env = _make_env(task, config, flat=False)  # the expert sees the env's own observations
    flatten = None
    record_env = env
    if flat:
        record_env = _make_env(task, config, flat=True)
        flatten = _flattener(record_env)
    translation = task_layout(task).translation

    staged = sorted(int(p.stem[3:]) for p in staging.glob("ep_*.npz"))
    reused = 0
    kept: list[dict[str, Any]] = []
    successes = attempts = steps = 0
    bar = _Progress(task, config.episodes, 0, progress)
    start = time.perf_counter()
    try:
        for index in range(config.attempts):
            if len(kept) >= config.episodes:
                break
            path = _episode_file(staging, index)
            episode = _load_episode(path) if index in staged else None
            if episode is not None:
                reused += 1
            else:
                seed = episode_seed(config.seed, index)
                episode = run_episode(
                    env, expert, seed, config, translation=translation, flatten=flatten
                )
                episode["index"] = index
                _save_episode(path, episode, index)
            attempts += 1
            successes += episode["success"]
            if episode["success"] or config.include_failures:
                kept.append(episode)
                steps += len(episode["rewards"])
            bar.episode(index, episode, len(kept), attempts, successes)
    finally:
        bar.close()
    elapsed = time.perf_counter() - start
    complete = len(kept) >= config.episodes
    if not complete:
        bar.message(
            f"[{task}] only {len(kept)}/{config.episodes} successful episodes in "
            f"{attempts} attempts; raise --max-attempts or pass --include-failures"
        )
    path = _build_dataset(out, task, kept, record_env, task_cfg)
    env.close()
    if record_env is not env:
        record_env.close()
    return {
        "status": "done",
        "dataset_id": dataset_id(task),
        "dataset_path": str(path.relative_to(out)),
        "staging": str(staging.relative_to(out)),
        "expert": task_cfg["expert"],
        "episodes": len(kept),
        "requested": config.episodes,
        "complete": complete,
        "attempts": attempts,
        "successes": successes,
        "success_rate": successes / attempts if attempts else 0.0,
        "steps": steps,
        "reused_episodes": reused,
        "seconds": round(elapsed, 3),
        "config": task_cfg,
    }


def collect(
    out: str | os.PathLike,
    tasks: Sequence[str],
    config: CollectConfig | None = None,
    *,
    progress: bool = True,
    overwrite: bool = False,
    command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Collect demonstrations of ``tasks`` into ``out``; returns the manifest (also written).

    Resumes from the episodes staged in ``out`` by an earlier run with the same settings;
    ``overwrite=True`` discards them first. Raises :class:`CollectError` (a ``ValueError``)
    for unknown tasks, tasks without an expert or staged episodes that were collected with
    other settings — before any episode runs, except for the last (checked per task).
    """
    config = config or CollectConfig()
    try:
        tasks = resolve_tasks(tasks=tasks)
    except ValueError as exc:
        raise CollectError(str(exc)) from None
    experts_missing = []
    for task in tasks:
        try:
            expert_for_task(task, config.demo_style)
        except (ValueError, FileNotFoundError) as exc:
            experts_missing.append(f"{task}: {exc}")
        if config.speed_range is not None and task_spec(task).family == "mujoco":
            experts_missing.append(
                f"{task}: --speed-range scales end-effector deltas; this task has joint torques"
            )
    if experts_missing:
        raise CollectError("cannot collect:\n" + "\n".join(experts_missing))
    out = Path(out)
    if not overwrite:  # before any episode runs: refuse staged episodes of other settings
        for task in tasks:
            expert = _expert_name(expert_for_task(task, config.demo_style))
            flat = config.flat_obs and task_spec(task).dict_obs
            _check_staging(out, task, _task_config(task, config, expert, flat))
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST
    manifest: dict[str, Any] = {}
    if manifest_path.exists():
        with contextlib.suppress(ValueError):
            manifest = json.loads(manifest_path.read_text())
    manifest.update(
        {
            "format": FORMAT_VERSION,
            "command": list(command) if command is not None else None,
            "seed": config.seed,
            "options": {
                **dataclasses.asdict(config),
                "max_attempts": config.attempts,
                "speed_range": None if config.speed_range is None else list(config.speed_range),
            },
            "minari_datasets_path": DATASETS,
            "versions": _versions(),
            "git": _git_commit(),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
    )
    manifest.setdefault("tasks", {})
    for task in tasks:
        # Marked as in progress until its dataset is (re)built: the loader skips it meanwhile.
        manifest["tasks"][task] = {"status": "collecting", "dataset_id": dataset_id(task)}
        _write_json(manifest_path, manifest)
        manifest["tasks"][task] = _collect_task(out, task, config, progress, overwrite)
        _write_json(manifest_path, manifest)
    return manifest


# --- loading ---------------------------------------------------------------------------------


def _episodes_of(path: Path, task: str) -> list[dict[str, Any]]:
    from minari import MinariDataset

    dataset = MinariDataset(path / "data")
    metadata = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    episodes = []
    for ep, meta in zip(dataset.iterate_episodes(), metadata, strict=True):
        infos = ep.infos or {}
        executed = infos.get("executed_action")
        episodes.append(
            {
                "task": task,
                "observations": ep.observations,
                "actions": ep.actions,
                "rewards": ep.rewards,
                "terminations": ep.terminations,
                "truncations": ep.truncations,
                "success": bool(meta["success"]),
                "seed": int(meta["seed"]),
                "index": int(meta["index"]),
                "speed": float(meta["speed"]),
                "strategy": None if "strategy" not in meta else str(meta["strategy"]),
                "strategy_info": (
                    None if "strategy_info" not in meta else json.loads(meta["strategy_info"])
                ),
                "step_success": np.asarray(infos.get("success"), dtype=bool),
                "executed_actions": None if executed is None else np.asarray(executed)[1:],
            }
        )
    return episodes


def load_demonstrations(out: str | os.PathLike, task: str | None = None) -> list[dict[str, Any]]:
    """The episodes collected into ``out`` (all tasks, or one), read from the Minari datasets.

    Each episode is a dict: ``task``; ``observations`` (T+1, ...) — a dict of arrays for
    dict-observation tasks; ``actions`` (T, A) — the expert's labels; ``executed_actions``
    (T, A) — what was executed (differs from ``actions`` with DART noise); ``rewards``,
    ``terminations``, ``truncations`` (T,); ``step_success`` (T+1,); ``success`` (bool);
    ``seed`` (the reset seed), ``index`` (the attempt index: ``seed ==
    episode_seed(run_seed, index)``), ``speed`` (1.0 unless ``--speed-range``),
    ``strategy`` (the multimodal path strategy, ``None`` for expert-style demonstrations)
    and ``strategy_info`` (that episode's plan as a dict: magnitudes, via-point, pauses;
    ``None`` for expert style).
    Tasks come in the manifest's order, episodes in collection order. A task whose run was
    interrupted before its dataset was built (manifest status ``collecting``) is skipped
    with a warning, or raises ``ValueError`` when asked for by name.
    """
    out = Path(out)
    manifest_path = out / MANIFEST
    if not manifest_path.exists():
        raise FileNotFoundError(f"no {MANIFEST} in {out}: not a `geoaac-gym collect` output")
    manifest = json.loads(manifest_path.read_text())
    entries = manifest.get("tasks", {})
    tasks = list(entries)
    if task is not None:
        if task not in tasks:
            raise ValueError(
                f"{out} has no demonstrations of {task!r}; it has {', '.join(tasks) or 'none'}"
            )
        tasks = [task]
    episodes: list[dict[str, Any]] = []
    for name in tasks:
        if entries[name].get("status") != "done":
            message = (
                f"the collection of {name} in {out} was interrupted before its dataset was "
                "built; rerun the collect command to finish it"
            )
            if task is not None:
                raise ValueError(message)
            warnings.warn(message + " (skipped)", stacklevel=2)
            continue
        episodes.extend(_episodes_of(out / entries[name]["dataset_path"], name))
    return episodes
