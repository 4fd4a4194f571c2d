"""``geoaac-gym pace-thresholds``: PACE's threshold of each task from its demonstrations (the
command line of :mod:`geoaac_gym.selectors.pace_calibration`)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    REQUIRED,
    Subparsers,
    add_command_parser,
    add_dataclass_options,
    add_run_options,
    add_task_options,
    config_from_args,
    set_command,
)
from geoaac_gym.selectors.pace import PACE_MODES, PaceConfig, pace_fps
from geoaac_gym.selectors.pace_calibration import (
    DEFAULT_PERCENTILE,
    PaceCalibration,
    pace_threshold,
    thresholds_document,
)
from geoaac_gym.types import ActionLayout

_DESCRIPTION = """\
Calibrate the contrast threshold of the pace selector for each task from the task's
demonstrations, by the published rule: the 5th percentile of the speed contrasts between
consecutive slow points of the demonstrations. Speeds are computed as the selector computes
them, at the env's control rate. For end-effector delta actions (MetaWorld, Fetch) they are the
norms of the translation deltas, which is the project's own reading of PACE, not the paper's.
Give each task's threshold to pace[threshold=...]."""

_EPILOG = """\
--dataset takes a `geoaac-gym collect` output directory (the tasks of its manifest.json, or
those of --task), a Minari dataset directory (the one holding data/) or a Minari dataset id
(under MINARI_DATASETS_PATH); the demonstrations' actions (the recorded labels) are read.
FILE is JSON: per task the threshold, the percentile, the mode, the arms, the selector
settings (fps, ...) and statistics of the pooled contrasts.
"""

#: Help of the options derived from :class:`PaceConfig`.
CONFIG_HELP = {
    "fps": "the rate of the actions in Hz where the env reports no control rate (an env that "
    "reports one sets it, as it does for the selector)",
    "min_distance": "the least distance between two slow points, in steps",
    "smoothing_window": "the Savitzky-Golay window of the speed (odd)",
    "polynomial_order": "the Savitzky-Golay order (below the window)",
}


@dataclasses.dataclass(frozen=True)
class _Demonstrations:
    """One task's demonstrations and what the selector will know of its env."""

    task: str
    actions: list[np.ndarray]
    layout: ActionLayout
    control_rate: float | None


def add_pace_thresholds_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``pace-thresholds`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "pace-thresholds", _DESCRIPTION, epilog=_EPILOG)
    which = p.add_argument_group("what to calibrate")
    which.add_argument(
        "--dataset",
        required=True,
        metavar="DIR_OR_ID",
        help="a geoaac-gym collect output directory, a Minari dataset directory or id",
    )
    add_task_options(which, suites=False, task_help="a task of the collection (repeatable)")
    add_run_options(
        which, out=REQUIRED, out_metavar="FILE", out_help="the thresholds file (JSON)", quiet=None
    )
    rule = p.add_argument_group("the rule (the official settings by default)")
    rule.add_argument(
        "--percentile",
        type=float,
        default=DEFAULT_PERCENTILE,
        metavar="P",
        help=f"the percentile of the pooled contrasts (default {DEFAULT_PERCENTILE})",
    )
    rule.add_argument(
        "--mode",
        choices=PACE_MODES,
        help="position (absolute joint positions) or delta (end-effector deltas; ours) "
        "(default: delta when the task's action layout has translation dims)",
    )
    rule.add_argument(
        "--arms",
        metavar="RANGES",
        help="the channel range of each arm, e.g. 0:6/7:13 (default: as the selector's)",
    )
    add_dataclass_options(rule, PaceConfig, help=CONFIG_HELP, metavar={"fps": "HZ"})
    run = p.add_argument_group("run")
    add_run_options(run, overwrite="replace FILE if it exists", quiet="print nothing")
    return set_command(p, _pace_thresholds)


def _pace_thresholds(args: argparse.Namespace) -> int:
    from geoaac_gym.utils.io_utils import write_json

    out = Path(args.out)
    if out.exists() and not args.overwrite:
        raise ValueError(f"--out {out} exists: pass --overwrite to replace it")
    calibrations: dict[str, PaceCalibration] = {}
    for source in _sources(args.dataset, args.task):
        calibration = _calibrate(source, args)
        calibrations[source.task] = calibration
        if not args.quiet:
            mode = "delta (ours)" if calibration.mode == "delta" else calibration.mode
            print(
                f"{source.task}: threshold {calibration.threshold:.6g} ({mode} at "
                f"{calibration.config.fps:g} Hz; p{calibration.percentile:g} of "
                f"{len(calibration.contrasts)} contrasts, {calibration.demonstrations} "
                "demonstrations)"
            )
    manifest = Path(args.dataset) / "manifest.json"
    document = thresholds_document(
        calibrations,
        source=args.dataset,
        command=command_line(args),
        source_command=json.loads(manifest.read_text())["command"] if manifest.is_file() else None,
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, document)
    if not args.quiet:
        print(f"wrote {out}")
    return 0


def _calibrate(source: _Demonstrations, args: argparse.Namespace) -> PaceCalibration:
    """The task's calibration with the command's settings, errors naming the task."""
    try:
        config = config_from_args(PaceConfig, args, fps=pace_fps(args.fps, source.control_rate))
        return pace_threshold(
            source.actions,
            config=config,
            mode=args.mode,
            arms=args.arms,
            layout=source.layout,
            percentile=args.percentile,
        )
    except ValueError as exc:
        raise ValueError(f"{source.task}: {exc}") from None


def _sources(dataset: str, tasks: list[str]) -> list[_Demonstrations]:
    """The demonstrations ``--dataset`` names, by task."""
    path = Path(dataset)
    if (path / "manifest.json").is_file():
        return _collection(path, tasks)
    if tasks:
        raise ValueError(
            f"--task selects tasks of a collect output; --dataset {dataset} is not one"
        )
    return [_minari_dataset(dataset)]


def _collection(path: Path, tasks: list[str]) -> list[_Demonstrations]:
    """The tasks of a ``geoaac-gym collect`` output (``tasks``, or all)."""
    from geoaac_gym.envs.datasets import load_demonstrations

    by_task: dict[str, list[np.ndarray]] = {}
    episodes = (
        [e for task in tasks for e in load_demonstrations(path, task)]
        if tasks
        else load_demonstrations(path)
    )
    for episode in episodes:
        by_task.setdefault(episode["task"], []).append(episode["actions"])
    if not by_task:
        raise ValueError(f"--dataset {path} holds no finished demonstrations")
    return [_Demonstrations(task, actions, *_task_env(task)) for task, actions in by_task.items()]


def _task_env(task: str) -> tuple[ActionLayout, float | None]:
    """The action layout and control rate a chunked env of ``task`` gives its selector."""
    import geoaac_gym

    env = geoaac_gym.make(task, selector="fixed-1", chunk_size=1)
    try:
        return env.layout, env.context.control_rate
    finally:
        env.close()


def _minari_dataset(dataset: str) -> _Demonstrations:
    """The demonstrations of one Minari dataset (a directory holding ``data/``, or an id)."""
    import minari

    from geoaac_gym.tasks import TASKS, split_name

    path = Path(dataset)
    try:
        if (path / "data").is_dir():
            data = minari.MinariDataset(str(path.absolute() / "data"))
        else:
            data = minari.load_dataset(dataset)
    except (FileNotFoundError, ValueError) as exc:
        raise ValueError(
            f"--dataset {dataset}: not a collect output (no manifest.json), a Minari dataset "
            f"directory (no data/) or a Minari dataset id ({exc})"
        ) from None
    collected = data.storage.metadata.get("geoaac_gym_collect")
    task = json.loads(collected)["task"] if collected else str(data.spec.dataset_id)
    actions = [np.asarray(episode.actions) for episode in data.iterate_episodes()]
    if split_name(task)[0] in TASKS:
        return _Demonstrations(task, actions, *_task_env(task))
    import gymnasium as gym

    from geoaac_gym.wrappers import ChunkedExecutionWrapper

    try:
        env = data.recover_environment()
    except (gym.error.Error, ImportError, ValueError):  # no env: the box layout, --fps
        return _Demonstrations(task, actions, ActionLayout.for_box(data.action_space), None)
    wrapper = ChunkedExecutionWrapper(env, "fixed-1", chunk_size=1)
    try:
        return _Demonstrations(task, actions, wrapper.layout, wrapper.context.control_rate)
    finally:
        wrapper.close()
