"""The main job, ``geoaac-gym compare``, and ``geoaac-gym eval``.

``geoaac-gym compare`` with no arguments evaluates the bundled MT10 policy with fixed-{2, 4,
8, 12, 16}, MS, SA and GeoAAC on :data:`DEFAULT_TASKS` × :data:`DEFAULT_EPISODES` paired
episodes (sized to finish in under 10 minutes on 2 CPU cores), prints the success table and
writes the report (:mod:`geoaac_gym.harness.report`) into ``runs/compare/report/``.
``--suite metaworld-mt10 --episodes 50`` gives the full paper-style comparison. It is a
:mod:`geoaac_gym.harness.sweep` underneath, so an interrupted run resumes when rerun.

``geoaac-gym eval --policy NAME --task T --selector S`` is the everyday single evaluation:
the same machinery for one or a few selectors (default GeoAAC), 10 episodes; ``--video DIR``
also records the first episodes of each selector as MP4 files (needs moviepy).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from geoaac_gym.harness.compare import (
    DEFAULT_EPISODES,
    DEFAULT_RUN_DIR,
    DEFAULT_SELECTORS,
    DEFAULT_TASKS,
    record_videos,
)
from geoaac_gym.harness.rundir import check_writable


def _add_common(p: argparse.ArgumentParser, *, episodes: int, run_dir: str | None) -> None:
    from geoaac_gym.envs.registry import SUITES
    from geoaac_gym.harness.sweep import BACKENDS

    p.add_argument(
        "--policy", default="metaworld-mt10", metavar="NAME",
        help="a bundled policy name or a checkpoint directory (default metaworld-mt10)",
    )  # fmt: skip
    p.add_argument(
        "--suite", action="append", default=[], metavar="SUITE",
        help=f"a suite of tasks (repeatable): {', '.join(SUITES)}; '@' suffixes allowed "
        "(e.g. metaworld-mt10@shift-0.3, metaworld-mt10@delay-4)",
    )  # fmt: skip
    p.add_argument(
        "--task", action="append", default=[], metavar="TASK", help="a task (repeatable)"
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=episodes,
        help=f"episodes per task and method (default {episodes})",
    )
    p.add_argument("--seed", type=int, default=1000, help="the run seed (default 1000)")
    p.add_argument(
        "--num-envs", type=int, default=10, metavar="N",
        help="envs stepped together with batched inference (default 10; same results as 1)",
    )  # fmt: skip
    p.add_argument("--backend", choices=BACKENDS, default="inprocess", help="default inprocess")
    p.add_argument("--workers", type=int, default=1, metavar="N", help="workers for process/ray")
    p.add_argument(
        "--threads", type=int, default=1, metavar="N",
        help="torch threads per process (default 1: fastest for these small models on a busy machine)",
    )  # fmt: skip
    p.add_argument(
        "--out", default=run_dir, required=run_dir is None, metavar="RUN_DIR",
        help="the run directory" + (f" (default {run_dir})" if run_dir else ""),
    )  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="start over instead of resuming")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_compare_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``compare`` to the ``geoaac-gym`` sub-parsers."""
    p = subparsers.add_parser(
        "compare",
        help="the main job: fixed horizons, MS, SA and GeoAAC on paired episodes, with a report",
        description=__doc__.split("\n\n")[1],
    )
    _add_common(p, episodes=DEFAULT_EPISODES, run_dir=DEFAULT_RUN_DIR)
    p.add_argument(
        "--selector", action="append", default=[], metavar="NAME",
        help=f"methods (repeatable; default {' '.join(DEFAULT_SELECTORS)})",
    )  # fmt: skip
    p.set_defaults(func=lambda args: _run(args, p, DEFAULT_SELECTORS, DEFAULT_TASKS, report=True))
    return p


def add_eval_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``eval`` to the ``geoaac-gym`` sub-parsers."""
    p = subparsers.add_parser(
        "eval",
        help="evaluate a policy with one or a few selectors on seeded episodes",
        description=__doc__.split("\n\n")[2],
    )
    _add_common(p, episodes=10, run_dir=None)
    p.add_argument(
        "--selector", action="append", default=[], metavar="NAME",
        help="horizon selector(s) (repeatable; default geoaac)",
    )  # fmt: skip
    p.add_argument("--report", action="store_true", help="also write the report")
    p.add_argument(
        "--video", default=None, metavar="DIR",
        help="also record episodes as MP4 files in DIR (<task>-<selector>-episode-<i>.mp4; "
        "needs moviepy: pip install 'geoaac-gym[video]')",
    )  # fmt: skip
    p.add_argument(
        "--video-episodes", type=int, default=3, metavar="N",
        help="with --video: record the first N episodes of each task and selector (default 3)",
    )  # fmt: skip
    p.set_defaults(func=lambda args: _run(args, p, ("geoaac",), (), report=args.report))
    return p


def _run(
    args: argparse.Namespace,
    parser: argparse.ArgumentParser,
    default_selectors: tuple[str, ...],
    default_tasks: tuple[str, ...],
    *,
    report: bool,
) -> int:
    import torch

    from geoaac_gym.envs.collect import resolve_tasks
    from geoaac_gym.harness.sweep import (
        SweepSpec,
        run_sweep_with_bar,
        success_table,
    )

    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    video = getattr(args, "video", None)
    if video is not None:
        from geoaac_gym.harness.evaluation import require_moviepy

        if args.video_episodes < 1:
            parser.error(f"--video-episodes must be >= 1, got {args.video_episodes}")
        try:
            require_moviepy()  # before the sweep, not after it
        except ImportError as exc:
            parser.error(f"--video: {exc}")
    torch.set_num_threads(args.threads)
    from geoaac_gym.cli import command_line

    command = command_line(args)
    try:
        tasks = (
            resolve_tasks(args.suite, args.task)
            if (args.suite or args.task)
            else list(default_tasks)
        )
        if not tasks:
            raise ValueError("name the tasks: --task TASK or --suite SUITE")
        spec = SweepSpec(
            policy=args.policy,
            tasks=tasks,
            selectors=args.selector or list(default_selectors),
            episodes=args.episodes,
            seed=args.seed,
            num_envs=args.num_envs,
        )
    except ValueError as exc:
        parser.error(str(exc))
    problem = check_writable(Path(args.out))
    if problem:
        parser.error(problem)
    started = time.perf_counter()
    try:
        episodes = run_sweep_with_bar(
            spec,
            args.out,
            quiet=args.quiet,
            backend=args.backend,
            workers=args.workers,
            overwrite=args.overwrite,
            command=command,
        )
    except (ValueError, OSError) as exc:
        parser.error(str(exc))
    print(success_table(spec, episodes))
    if video is not None:
        try:
            record_videos(spec, episodes, Path(video), args.video_episodes)
        except (ValueError, OSError) as exc:
            parser.error(f"--video: {exc}")
    if report:
        from geoaac_gym.harness.report import write_report

        reference = "geoaac" if "geoaac" in spec.methods else None
        paths = write_report(args.out, reference=reference)
        print(f"report: {paths['report']}")
    print(f"{len(episodes)} episodes in {time.perf_counter() - started:.0f} s -> {Path(args.out)}")
    return 0
