"""The main job, ``geoaac-gym compare``, and ``geoaac-gym eval``: sweeps
(:mod:`geoaac_gym.harness.sweep`) with the defaults of :mod:`geoaac_gym.harness.compare`."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from geoaac_gym.cli.common import (
    NUM_ENVS,
    REQUIRED,
    Subparsers,
    add_command_parser,
    add_dataclass_options,
    add_policy_option,
    add_run_options,
    add_task_options,
    config_from_args,
    resolve_task_options,
    set_command,
)
from geoaac_gym.cli.sweep import SAVED, SPEC_HELP, run_spec
from geoaac_gym.harness.compare import (
    DEFAULT_DESCRIPTION,
    DEFAULT_EPISODES,
    DEFAULT_RUN_DIR,
    DEFAULT_SELECTORS,
    DEFAULT_TASKS,
    record_videos,
)
from geoaac_gym.harness.sweep import SweepSpec
from geoaac_gym.utils.validation import check_int

_COMPARE = DEFAULT_DESCRIPTION

_EVAL = """\
geoaac-gym eval --policy NAME --task T --selector S is the everyday single evaluation: the
same machinery for one or a few selectors (default GeoAAC), 10 episodes; --video DIR also
records the first episodes of each selector as MP4 files (needs moviepy)."""

#: ``eval``'s defaults, where they differ from ``compare``'s.
EVAL_EPISODES = 10
EVAL_SELECTORS = ("geoaac",)


def _add_common(
    p: argparse.ArgumentParser, *, episodes: int, run_dir: str | None, selectors: tuple[str, ...]
) -> None:
    add_policy_option(p)
    add_task_options(p)
    add_dataclass_options(
        p,
        SweepSpec,
        help=SPEC_HELP,
        only=("episodes", "seed", "num_envs"),
        defaults={"episodes": episodes, "num_envs": NUM_ENVS},
    )
    add_run_options(
        p,
        out=REQUIRED if run_dir is None else run_dir,
        backend=True,
        threads=1,
        threads_note=": fastest for these small models on a busy machine",
        overwrite="start over instead of resuming",
    )
    p.add_argument(
        "--selector",
        action="append",
        default=[],
        metavar="NAME",
        help=f"horizon selector(s) (repeatable; default {' '.join(selectors)}); any selector "
        "name, NAME[key=value,...], package.module:Class[...] or an installed plugin",
    )


def add_compare_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``compare`` to the ``geoaac-gym`` sub-parsers."""
    p = add_command_parser(subparsers, "compare", _COMPARE)
    _add_common(p, episodes=DEFAULT_EPISODES, run_dir=DEFAULT_RUN_DIR, selectors=DEFAULT_SELECTORS)
    return set_command(
        p,
        lambda args: _run(args, DEFAULT_SELECTORS, DEFAULT_TASKS, report=True),
        _ERRORS,
        saved=SAVED,
    )


def add_eval_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``eval`` to the ``geoaac-gym`` sub-parsers."""
    p = add_command_parser(subparsers, "eval", _EVAL)
    _add_common(p, episodes=EVAL_EPISODES, run_dir=None, selectors=EVAL_SELECTORS)
    # A quick look at a slow policy (a VLA on the CPU) need not run MetaWorld's 500 steps.
    add_dataclass_options(p, SweepSpec, help=SPEC_HELP, only=("max_episode_steps",))
    p.add_argument("--report", action="store_true", help="also write the report")
    p.add_argument(
        "--video",
        default=None,
        metavar="DIR",
        help="also record episodes as MP4 files in DIR (<task>-<selector>-episode-<i>.mp4; "
        "needs moviepy: pip install 'geoaac-gym[video]')",
    )
    p.add_argument(
        "--video-episodes",
        type=int,
        default=3,
        metavar="N",
        help="with --video: record the first N episodes of each task and selector (default 3)",
    )
    return set_command(
        p, lambda args: _run(args, EVAL_SELECTORS, (), report=args.report), _ERRORS, saved=SAVED
    )


#: What ends compare/eval with a usage error: bad values, a run directory that cannot be used.
_ERRORS = (ValueError, OSError)


def _check_video(args: argparse.Namespace) -> None:
    """``--video``: a usable ``--video-episodes`` and moviepy, before the sweep runs."""
    from geoaac_gym.harness.video import require_moviepy

    check_int(args.video_episodes, "--video-episodes", 1)
    try:
        require_moviepy()
    except ImportError as exc:
        raise ValueError(f"--video: {exc}") from None


def _run(
    args: argparse.Namespace,
    default_selectors: tuple[str, ...],
    default_tasks: tuple[str, ...],
    *,
    report: bool,
) -> int:
    started = time.perf_counter()
    video = getattr(args, "video", None)
    if video is not None:
        _check_video(args)
    tasks = (
        resolve_task_options(args.suite, args.task) if (args.suite or args.task) else default_tasks
    )
    if not tasks:
        raise ValueError("name the tasks: --task TASK or --suite SUITE")
    selectors = args.selector or list(default_selectors)
    spec = config_from_args(SweepSpec, args, tasks=list(tasks), selectors=selectors)
    episodes, job = run_spec(spec, args)
    if video is not None:
        try:
            record_videos(spec, episodes, Path(video), args.video_episodes)
        except (ValueError, OSError) as exc:
            raise ValueError(f"--video: {exc}") from exc
    if report:
        from geoaac_gym.harness.report import write_report

        reference = "geoaac" if "geoaac" in spec.methods else None
        paths = write_report(args.out, reference=reference)
        print(f"report: {paths['report']}")
    print(job.finish_line(time.perf_counter() - started, Path(args.out)))
    return 0
