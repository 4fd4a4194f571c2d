"""The Minari datasets of ``geoaac-gym collect``: names, building, and loading them back.

A collection directory ``DIR`` holds ``DIR/manifest.json`` (what was collected, per task) and
one Minari dataset per task under ``DIR/datasets/<family>/<env>/expert-v0/`` (Farama's format
for offline RL/IL datasets, HDF5 storage). :mod:`geoaac_gym.envs.collect` runs the experts and
calls :func:`build_dataset`; :func:`load_demonstrations` reads the datasets back as dicts of
NumPy arrays. The layout is described in ``envs/DEMONSTRATIONS.md``.

>>> dataset_id("metaworld/push-v3@shift-0.3")
'metaworld/push-v3_shift-0_3/expert-v0'
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from geoaac_gym.envs.registry import task_spec

__all__ = [
    "DATASETS",
    "DATASET_NAME",
    "MANIFEST",
    "build_dataset",
    "dataset_id",
    "dataset_path",
    "load_demonstrations",
    "slug",
]

DATASET_NAME = "expert-v0"
MANIFEST = "manifest.json"
DATASETS = "datasets"


def slug(task: str) -> str:
    """A file and Minari-id safe name: ``metaworld/push-v3@shift-0.3`` -> ``metaworld/push-v3_shift-0_3``."""
    return re.sub(r"[^-\w/]", "_", task.replace("@", "_"))


def dataset_id(task: str) -> str:
    """The Minari dataset id of a task's demonstrations: ``<family>/<env>/expert-v0``."""
    return f"{slug(task)}/{DATASET_NAME}"


def dataset_path(out: str | os.PathLike, task: str) -> Path:
    """The Minari dataset directory of ``task`` under ``out`` (it holds ``data/``)."""
    return Path(out) / DATASETS / dataset_id(task)


@contextlib.contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    """Point Minari at ``path`` (``MINARI_DATASETS_PATH``) for the duration of the block.

    The path is made absolute: with a relative one Minari's size bookkeeping joins the data
    directory onto itself (``.../data/DIR/datasets/.../data/main_data.hdf5``) and fails.
    """
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(path)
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


def build_dataset(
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
        path = Path(os.path.abspath(out / entries[name]["dataset_path"]))  # Minari: absolute
        episodes.extend(_episodes_of(path, name))
    return episodes
