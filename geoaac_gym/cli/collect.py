"""``geoaac-gym collect``: the command line of :mod:`geoaac_gym.envs.collect`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from geoaac_gym.envs.collect import (
    DEMO_STYLES,
    MANIFEST,
    CollectConfig,
    CollectError,
    collect,
    resolve_tasks,
)
from geoaac_gym.envs.registry import (
    SUITES,
)

_EPILOG = """\
layout: DIR/manifest.json; DIR/datasets/<family>/<env>/expert-v0/data/ (a Minari dataset:
open it with minari.load_dataset('<family>/<env>/expert-v0') after setting
MINARI_DATASETS_PATH=DIR/datasets, or geoaac_gym.envs.collect.load_demonstrations(DIR));
DIR/staging/<family>__<env>/ep_<i>.npz (finished episodes, for resuming).
Rerun the same command to resume an interrupted run. Details: envs/DEMONSTRATIONS.md.
"""


def add_collect_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``collect`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = subparsers.add_parser(
        "collect",
        help="collect expert demonstrations of tasks or suites as Minari datasets",
        description=(
            "Run the expert of each task on seeded episodes and write Minari datasets. "
            "Episode i of a task is reset with episode_seed(--seed, i); the run is "
            "deterministic and resumable."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_argument_group("what to collect")
    which.add_argument(
        "--suite", action="append", default=[], metavar="SUITE",
        help=f"a suite of tasks (repeatable): {', '.join(SUITES)}; '@perturbation' suffixes allowed",
    )  # fmt: skip
    which.add_argument(
        "--task", action="append", default=[], metavar="TASK",
        help="a task (repeatable), e.g. metaworld/push-v3, robotics/FetchReach-v4",
    )  # fmt: skip
    which.add_argument(
        "--episodes", type=int, default=50,
        help="episodes to keep per task: successful ones unless --include-failures (default 50)",
    )  # fmt: skip
    which.add_argument("--seed", type=int, default=0, help="the run seed (default 0)")
    which.add_argument("--out", required=True, metavar="DIR", help="the output directory")
    which.add_argument(
        "--include-failures", action="store_true",
        help="keep failed episodes too (then exactly --episodes attempts run per task)",
    )  # fmt: skip
    which.add_argument(
        "--max-attempts", type=int, default=None, metavar="N",
        help="attempts per task at most (default 3 x --episodes)",
    )  # fmt: skip
    which.add_argument(
        "--max-episode-steps", type=int, default=None, metavar="N",
        help="episode limit (default: the task's, MetaWorld 500, Fetch 50)",
    )  # fmt: skip
    which.add_argument(
        "--stop-on-success", action="store_true",
        help="end each episode at its first successful step (recorded as terminated)",
    )  # fmt: skip
    which.add_argument(
        "--flat-obs", action="store_true",
        help="dict-observation tasks (Fetch): record [observation, desired_goal] as one vector",
    )  # fmt: skip
    div = p.add_argument_group("diversity (off by default; see envs/DEMONSTRATIONS.md)")
    div.add_argument(
        "--dart-noise", type=float, default=0.0, metavar="STD",
        help="DART-style: execute the expert's action + N(0, STD^2) noise (clipped), record "
        "the expert's clean action as the label; the expert corrects from the visited states",
    )  # fmt: skip
    div.add_argument(
        "--speed-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
        help="scale the translation part of the expert's action by s ~ U(LO, HI) drawn per "
        "episode (end-effector delta tasks: MetaWorld, Fetch); the label is the scaled action",
    )  # fmt: skip
    div.add_argument(
        "--demo-style", choices=DEMO_STYLES, default="expert",
        help="expert: the expert as is (default); multimodal (MetaWorld only): per episode, "
        "one of several distinct paths (direct, detour-left, detour-right, high) and random "
        "pauses, drawn from the episode seed; the strategy is stored per episode",
    )  # fmt: skip
    run = p.add_argument_group("run")
    run.add_argument(
        "--overwrite", action="store_true",
        help="discard staged episodes of these tasks in DIR instead of resuming from them",
    )  # fmt: skip
    run.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=lambda args: _main(args, p))
    return p


def _main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from geoaac_gym.cli import command_line

    command = command_line(args)
    try:
        tasks = resolve_tasks(args.suite, args.task)
        config = CollectConfig(
            episodes=args.episodes,
            seed=args.seed,
            include_failures=args.include_failures,
            max_attempts=args.max_attempts,
            dart_noise=args.dart_noise,
            speed_range=None if args.speed_range is None else tuple(args.speed_range),
            flat_obs=args.flat_obs,
            max_episode_steps=args.max_episode_steps,
            stop_on_success=args.stop_on_success,
            demo_style=args.demo_style,
        )
    except ValueError as exc:  # an unknown suite or task, a bad option value
        parser.error(str(exc))  # exits with status 2
    try:
        manifest = collect(
            args.out,
            tasks,
            config,
            progress=not args.quiet,
            overwrite=args.overwrite,
            command=command,
        )
    except CollectError as exc:
        parser.error(str(exc))
    short = [t for t in tasks if not manifest["tasks"][t]["complete"]]
    if not args.quiet:
        for task in tasks:
            entry = manifest["tasks"][task]
            print(
                f"{task}: {entry['episodes']} episodes ({entry['successes']}/{entry['attempts']} "
                f"attempts successful) -> {Path(args.out) / entry['dataset_path']}"
            )
    if short:
        print(f"incomplete: {', '.join(short)} (see {Path(args.out) / MANIFEST})", file=sys.stderr)
        return 1
    return 0
