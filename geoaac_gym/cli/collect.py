"""``geoaac-gym collect``: the command line of :mod:`geoaac_gym.envs.collect`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    REQUIRED,
    Subparsers,
    add_command_parser,
    add_dataclass_options,
    add_run_options,
    add_task_options,
    config_from_args,
    resolve_task_options,
    set_command,
)
from geoaac_gym.envs.collect import (
    DEMO_STYLES,
    MANIFEST,
    STAGING,
    CollectConfig,
    collect,
)
from geoaac_gym.utils.progress import plural

_DESCRIPTION = """\
Run the expert of each task on seeded episodes and write Minari datasets. Episode i of a task
is reset with episode_seed(--seed, i); the run is deterministic and resumable."""

_EPILOG = """\
layout: DIR/manifest.json; DIR/datasets/<family>/<env>/expert-v0/data/ (a Minari dataset:
open it with minari.load_dataset('<family>/<env>/expert-v0') after setting
MINARI_DATASETS_PATH=DIR/datasets, or geoaac_gym.envs.collect.load_demonstrations(DIR));
DIR/staging/<family>__<env>/ep_<i>.npz (finished episodes, for resuming).
Rerun the same command to resume an interrupted run. Details: envs/DEMONSTRATIONS.md.
"""

#: Help of the options derived from :class:`CollectConfig`.
CONFIG_HELP = {
    "episodes": "episodes to keep per task: successful ones unless --include-failures",
    "seed": "the run seed",
    "include_failures": "keep failed episodes too (then exactly --episodes attempts run per task)",
    "max_attempts": "attempts per task at most (default 3 x --episodes)",
    "max_episode_steps": "episode limit (default: the task's, MetaWorld 500, Fetch 50)",
    "stop_on_success": "end each episode at its first successful step (recorded as terminated)",
    "flat_obs": "dict-observation tasks (Fetch): record [observation, desired_goal] as one vector",
    "dart_noise": "DART-style: execute the expert's action + N(0, STD^2) noise (clipped), record "
    "the expert's clean action as the label; the expert corrects from the visited states",
    "speed_range": "scale the translation part of the expert's action by s ~ U(LO, HI) drawn "
    "per episode (end-effector delta tasks: MetaWorld, Fetch); the label is the scaled action "
    "(default: off, s = 1)",
    "demo_style": "expert: the expert as is (the default); multimodal (MetaWorld only): per "
    "episode, one of several distinct paths (direct, detour-left, detour-right, high) and "
    "random pauses, drawn from the episode seed; the strategy is stored per episode",
}
_DIVERSITY = ("dart_noise", "speed_range", "demo_style")


def add_collect_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``collect`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "collect", _DESCRIPTION, epilog=_EPILOG)
    which = p.add_argument_group("what to collect")
    add_task_options(
        which, task_help="a task (repeatable), e.g. metaworld/push-v3, robotics/FetchReach-v4"
    )
    add_dataclass_options(which, CollectConfig, help=CONFIG_HELP, exclude=_DIVERSITY)
    add_run_options(
        which, out=REQUIRED, out_metavar="DIR", out_help="the output directory", quiet=None
    )
    div = p.add_argument_group("diversity (off by default; see envs/DEMONSTRATIONS.md)")
    add_dataclass_options(
        div,
        CollectConfig,
        help=CONFIG_HELP,
        only=_DIVERSITY,
        metavar={"dart_noise": "STD", "speed_range": ("LO", "HI")},
        choices={"demo_style": DEMO_STYLES},
    )
    run = p.add_argument_group("run")
    add_run_options(
        run,
        quiet="no progress output",
        overwrite="discard staged episodes of these tasks in DIR instead of resuming from them",
    )
    return set_command(p, _collect, saved=f"finished episodes are staged in {{out}}/{STAGING}")


def _collect(args: argparse.Namespace) -> int:
    tasks = resolve_task_options(args.suite, args.task)
    config = config_from_args(CollectConfig, args)
    manifest = collect(
        args.out,
        tasks,
        config,
        progress=not args.quiet,
        overwrite=args.overwrite,
        command=command_line(args),
    )
    short = [t for t in tasks if not manifest["tasks"][t]["complete"]]
    if not args.quiet:
        for task in tasks:
            entry = manifest["tasks"][task]
            print(
                f"{task}: {plural(entry['episodes'], 'episode')} "
                f"({entry['successes']}/{entry['attempts']} "
                f"attempts successful) -> {Path(args.out) / entry['dataset_path']}"
            )
    if short:
        print(f"incomplete: {', '.join(short)} (see {Path(args.out) / MANIFEST})", file=sys.stderr)
        return 1
    return 0
