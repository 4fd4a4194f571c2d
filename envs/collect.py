"""Expert demonstrations in Minari's format: ``geoaac-gym collect`` and its loader.

:func:`collect` runs the expert of every task (:func:`geoaac_gym.envs.experts.expert_for`) on
seeded episodes and writes one Minari dataset per task under ``DIR/datasets``;
:func:`load_demonstrations` reads them back as dicts of NumPy arrays (the Minari side is
:mod:`geoaac_gym.envs.datasets`, whose names are re-exported here). Episode ``i`` of a task is
reset with ``episode_seed(seed, i)``, so a run is a pure function of its options; every
finished episode is staged at once, so an interrupted run resumes where it stopped. Options
(DART noise, a speed range, multimodal demonstrations), the layout on disk and resuming are
described in ``envs/DEMONSTRATIONS.md``.

>>> from geoaac_gym.envs.collect import dataset_id
>>> dataset_id("metaworld/reach-v3")
'metaworld/reach-v3/expert-v0'
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
import time
import warnings
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np

from geoaac_gym.envs.datasets import (
    DATASETS,
    MANIFEST,
    build_dataset,
    dataset_id,
    dataset_path,
    load_demonstrations,
    slug,
)
from geoaac_gym.envs.registry import suite_tasks
from geoaac_gym.seeding import episode_seed
from geoaac_gym.tasks import SUITES, TASKS, split_name, task_layout, task_spec
from geoaac_gym.utils.io_utils import atomic_write, remove_stale_temporaries, write_json
from geoaac_gym.utils.progress import JobCount, Progress
from geoaac_gym.utils.provenance import git_commit, versions
from geoaac_gym.utils.validation import check_int, check_number

if TYPE_CHECKING:
    from geoaac_gym.envs.experts import Expert
    from geoaac_gym.envs.multimodal import MultimodalExpert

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
STAGING = "staging"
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
        for name, low in (
            ("episodes", 1),
            ("seed", 0),
            ("max_attempts", 1),
            ("max_episode_steps", 1),
        ):
            value = getattr(self, name)
            if value is not None or name in ("episodes", "seed"):
                object.__setattr__(self, name, check_int(value, name, low))
        check_number(self.dart_noise, "dart_noise", 0)
        if self.speed_range is not None:
            lo, hi = (float(v) for v in self.speed_range)
            if not (0 < lo <= hi < float("inf")):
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


def expert_for_task(task: str, demo_style: str = "expert") -> Expert:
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


def _expert_name(expert: Expert) -> str:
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
    space = cast(gym.spaces.Box, env.action_space)  # every task with an expert has a Box one
    low, high = space.low, space.high
    rng = _episode_rng(seed)
    speed = 1.0 if config.speed_range is None else float(rng.uniform(*config.speed_range))
    scale = np.ones(space.shape, dtype=np.float64)
    scale[list(translation)] = speed

    multimodal = config.demo_style == "multimodal"
    if multimodal:  # a MultimodalExpert: its plan depends on the episode seed alone
        cast("MultimodalExpert", expert).reset(rng=int(seed))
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
    if multimodal:  # expert-style episodes have no strategy keys
        planned = cast("MultimodalExpert", expert)
        episode["strategy"] = str(planned.strategy)
        episode["strategy_info"] = json.dumps(planned.info())
    return episode


# --- staging (resume) ------------------------------------------------------------------------


def _staging_dir(out: Path, task: str) -> Path:
    return out / STAGING / slug(task).replace("/", "__")


def _episode_file(staging: Path, index: int) -> Path:
    return staging / f"ep_{index:06d}.npz"


def _save_episode(path: Path, episode: dict[str, Any], index: int) -> None:
    arrays: dict[str, np.ndarray] = {}
    for key, value in episode.items():
        if key == "observations" and isinstance(value, dict):
            arrays.update({f"observations.{k}": np.asarray(v) for k, v in value.items()})
        else:
            arrays[key] = np.asarray(value)
    arrays["index"] = np.asarray(index)
    atomic_write(path, lambda f: np.savez(f, allow_pickle=False, **arrays))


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


# --- the run ---------------------------------------------------------------------------------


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
        saved.setdefault("demo_style", "expert")  # a config without demo_style: expert style
    if saved != task_cfg:
        diff = {k: (saved.get(k), v) for k, v in task_cfg.items() if saved.get(k) != v}
        raise CollectError(
            f"{staging} holds episodes of {task} collected with other settings "
            f"(setting: (staged, requested)) {diff}; rerun with the same options to resume, "
            "or pass --overwrite to discard them, or choose another --out"
        )


def _prepare_staging(out: Path, task: str, task_cfg: dict[str, Any], overwrite: bool) -> Path:
    """The staging directory of ``task``, checked against ``task_cfg`` (or emptied)."""
    staging = _staging_dir(out, task)
    if overwrite:
        shutil.rmtree(staging, ignore_errors=True)
    _check_staging(out, task, task_cfg)
    staging.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(staging, "ep_*")  # left by a run that was killed mid-write
    if not (staging / "config.json").exists():
        write_json(staging / "config.json", task_cfg)
    return staging


def _collect_task(
    out: Path, task: str, config: CollectConfig, progress: bool, overwrite: bool
) -> dict[str, Any]:
    expert = expert_for_task(task, config.demo_style)
    flat = config.flat_obs and task_spec(task).dict_obs
    task_cfg = _task_config(task, config, _expert_name(expert), flat)
    staging = _prepare_staging(out, task, task_cfg, overwrite)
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
    bar = Progress(config.episodes, task, enabled=progress)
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
                if index == reused and reused:  # the first to run: what an earlier run did
                    _say_resuming(bar, task, len(kept))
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
            bar.update(len(kept) - bar.n)
            bar.set_postfix(f"attempts={attempts}, success={successes / attempts:.0%}")
    finally:
        bar.close()
    if reused == attempts and reused:  # every episode kept was staged before
        _say_resuming(bar, task, len(kept))
    elapsed = time.perf_counter() - start
    complete = len(kept) >= config.episodes
    if not complete and progress:
        bar.write(
            f"[{task}] only {len(kept)}/{config.episodes} successful episodes in "
            f"{attempts} attempts; raise --max-attempts or pass --include-failures"
        )
    path = build_dataset(out, task, kept, record_env, task_cfg)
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


def _say_resuming(bar: Progress, task: str, done: int) -> None:
    """The one line of a task that resumes from ``done`` episodes an earlier run kept
    (``"metaworld/push-v3: resuming: 20/50 episodes already done"``), above its bar."""
    line = JobCount(bar.total, done).resume_line()
    if line:
        bar.write(f"{task}: {line}")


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
    # Absolute once, here: Minari mishandles a relative MINARI_DATASETS_PATH (it joins the
    # dataset's own relative path onto itself), so a relative ``out`` must not reach it.
    out = Path(os.path.abspath(out))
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
            "versions": versions(),
            "git": git_commit(),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
    )
    manifest.setdefault("tasks", {})
    for task in tasks:
        # Marked as in progress until its dataset is (re)built: the loader skips it meanwhile.
        manifest["tasks"][task] = {"status": "collecting", "dataset_id": dataset_id(task)}
        write_json(manifest_path, manifest)
        manifest["tasks"][task] = _collect_task(out, task, config, progress, overwrite)
        write_json(manifest_path, manifest)
    return manifest
