"""``geoaac-gym sweep``: the command line of :mod:`geoaac_gym.harness.sweep`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    REQUIRED,
    add_command_parser,
    add_dataclass_options,
    add_policy_option,
    add_run_options,
    add_task_options,
    check_out,
    config_from_args,
    set_command,
)
from geoaac_gym.envs.collect import resolve_tasks
from geoaac_gym.harness.sweep import (
    DEFAULT_BLOCK_SIZE,
    EPISODES_FILE,
    SweepSpec,
    format_success_counts,
    run_sweep_with_bar,
)
from geoaac_gym.policies.pretrained import resolve_checkpoint
from geoaac_gym.utils.validation import check_int

_DESCRIPTION = """\
Evaluate a policy with several horizon selectors on tasks, on paired seeded episodes; results
go to RUN_DIR/episodes.jsonl, one line per episode."""

_EPILOG = """\
layout: RUN_DIR/run.json (spec, command, versions, git commit, times);
RUN_DIR/episodes.jsonl (one JSON object per episode: task, method, episode, seed, success,
episode_return, length, inferences, horizons, seconds).
Episode i of every selector is reset with the same seed (paired). Rerun the same command to
resume an interrupted sweep: only the missing episodes run.
"""

#: Help of the options derived from :class:`SweepSpec` (shared with ``eval`` and ``compare``).
SPEC_HELP = {
    "episodes": "episodes per task and selector",
    "seed": "the run seed",
    "num_envs": "envs per evaluate call, with batched inference; the same results as 1",
    "stop_on_success": "run episodes to the time limit instead of ending them at the first success",
    "max_episode_steps": "episode limit (default: the task's)",
}
#: ``sweep --episodes``: :class:`SweepSpec` has no default for it.
DEFAULT_EPISODES = 50


def add_sweep_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``sweep`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    from geoaac_gym.selectors import SELECTOR_NAMES

    p = add_command_parser(subparsers, "sweep", _DESCRIPTION, epilog=_EPILOG)
    what = p.add_argument_group("what to evaluate")
    add_policy_option(what, default=None)
    add_task_options(what, task_help="a task (repeatable), e.g. metaworld/push-v3@shift-0.2")
    what.add_argument(
        "--selector", action="append", default=[], required=True, metavar="NAME",
        help=f"a horizon selector (repeatable): {', '.join(SELECTOR_NAMES)}",
    )  # fmt: skip
    add_dataclass_options(
        what, SweepSpec, help=SPEC_HELP, defaults={"episodes": DEFAULT_EPISODES},
        only=("episodes", "seed", "max_episode_steps", "stop_on_success"),
    )  # fmt: skip
    how = p.add_argument_group("how to run")
    add_dataclass_options(how, SweepSpec, help=SPEC_HELP, only=("num_envs",))
    how.add_argument(
        "--block-size", type=int, default=DEFAULT_BLOCK_SIZE, metavar="N",
        help=f"episodes per work unit (default {DEFAULT_BLOCK_SIZE}, at least --num-envs)",
    )  # fmt: skip
    add_run_options(
        how, out=REQUIRED, backend=True, threads=1,
        threads_note="; torch's own choice, one per core, is 10-20x slower for these small "
        "models on a busy machine",
        overwrite="delete the episodes of an earlier sweep in RUN_DIR instead of resuming",
    )  # fmt: skip
    return set_command(p, _sweep)


def _sweep(args: argparse.Namespace) -> int:
    tasks = resolve_tasks(args.suite, args.task)
    spec = config_from_args(SweepSpec, args, tasks=tasks, selectors=args.selector)
    check_int(args.block_size, "--block-size", 1)
    resolve_checkpoint(spec.policy)
    episodes = run_spec(spec, args, block_size=args.block_size)
    print(f"{len(episodes)} episodes -> {Path(args.out) / EPISODES_FILE}")
    return 0


def run_spec(spec: SweepSpec, args: argparse.Namespace, **options: Any) -> list[dict[str, Any]]:
    """Run ``spec`` into ``--out`` with the run options of ``args`` (``--quiet``,
    ``--backend``, ``--workers``, ``--overwrite``) and ``options``, record the command line,
    print the success counts; returns the episodes (as ``sweep``, ``eval`` and ``compare`` do)."""
    check_out(args.out)
    episodes = run_sweep_with_bar(
        spec,
        args.out,
        quiet=args.quiet,
        backend=args.backend,
        workers=args.workers,
        overwrite=args.overwrite,
        command=command_line(args),
        **options,
    )
    print(format_success_counts(spec, episodes))
    return episodes
