"""``geoaac-gym sweep``: the command line of :mod:`geoaac_gym.harness.sweep`."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    NUM_ENVS,
    REQUIRED,
    Subparsers,
    add_command_parser,
    add_dataclass_options,
    add_policy_option,
    add_run_options,
    add_task_options,
    check_out,
    config_from_args,
    resolve_task_options,
    set_command,
)
from geoaac_gym.harness.sweep import (
    DEFAULT_BLOCK_SIZE,
    EPISODES_FILE,
    SweepProgress,
    SweepSpec,
    check_policy_tasks,
    format_success_counts,
    run_sweep,
)
from geoaac_gym.policies.pretrained import resolve_checkpoint
from geoaac_gym.utils.progress import JobCount, track
from geoaac_gym.utils.validation import check_int

_DESCRIPTION = """\
Evaluate a policy with several horizon selectors on tasks, on paired seeded episodes; results
go to RUN_DIR/episodes.jsonl, one line per episode."""

_EPILOG = """\
layout: RUN_DIR/run.json (spec, command, versions, git commit, times);
RUN_DIR/episodes.jsonl (one JSON object per episode: task, method, episode, seed, success,
episode_return, length, inferences, horizons, seconds).
Episode i of every selector is reset with the same seed (paired). Rerun the same command to
resume an interrupted sweep (Ctrl-C keeps every finished episode): only the missing episodes
run.
"""

#: What an interrupted sweep (``sweep``, ``eval``, ``compare``) keeps.
SAVED = "finished episodes are saved in {out}"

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


def add_sweep_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``sweep`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    from geoaac_gym.selectors import SELECTOR_NAMES

    p = add_command_parser(subparsers, "sweep", _DESCRIPTION, epilog=_EPILOG)
    what = p.add_argument_group("what to evaluate")
    add_policy_option(what)
    add_task_options(what, task_help="a task (repeatable), e.g. metaworld/push-v3@shift-0.2")
    what.add_argument(
        "--selector",
        action="append",
        default=[],
        required=True,
        metavar="NAME",
        help=f"a horizon selector (repeatable): {', '.join(SELECTOR_NAMES)}, with options "
        "NAME[key=value,...], package.module:Class[...] or an installed plugin",
    )
    add_dataclass_options(
        what,
        SweepSpec,
        help=SPEC_HELP,
        defaults={"episodes": DEFAULT_EPISODES},
        only=("episodes", "seed", "max_episode_steps", "stop_on_success"),
    )
    how = p.add_argument_group("how to run")
    add_dataclass_options(
        how, SweepSpec, help=SPEC_HELP, only=("num_envs",), defaults={"num_envs": NUM_ENVS}
    )
    how.add_argument(
        "--block-size",
        type=int,
        default=DEFAULT_BLOCK_SIZE,
        metavar="N",
        help=f"episodes per work unit (default {DEFAULT_BLOCK_SIZE}, at least --num-envs)",
    )
    add_run_options(
        how,
        out=REQUIRED,
        backend=True,
        threads=1,
        threads_note="; torch's own choice, one per core, is far slower for these small "
        "models on a busy machine",
        overwrite="delete the episodes of an earlier sweep in RUN_DIR instead of resuming",
    )
    return set_command(p, _sweep, saved=SAVED)


def _sweep(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    tasks = resolve_task_options(args.suite, args.task)
    spec = config_from_args(SweepSpec, args, tasks=tasks, selectors=args.selector)
    check_int(args.block_size, "--block-size", 1)
    resolve_checkpoint(spec.policy)
    _, job = run_spec(spec, args, block_size=args.block_size)
    print(job.finish_line(time.perf_counter() - started, Path(args.out) / EPISODES_FILE))
    return 0


def run_spec(
    spec: SweepSpec, args: argparse.Namespace, *, block_size: int = DEFAULT_BLOCK_SIZE
) -> tuple[list[dict[str, Any]], JobCount]:
    """Run ``spec`` into ``--out`` as ``sweep``, ``eval`` and ``compare`` do: with the run
    options of ``args`` (``--quiet``, ``--backend``, ``--workers``, ``--ray-address``,
    ``--overwrite``), saying first how much was done already and printing the success counts
    at the end.

    Returns:
        The episodes and the :class:`~geoaac_gym.utils.progress.JobCount` of this run.
    """
    check_policy_tasks(spec.policy, spec.tasks)  # before --out is made
    check_out(args.out)
    job = JobCount(spec.total_episodes, done=None)
    bar = SweepProgress(spec, enabled=not args.quiet)
    track(job)  # after the bar's own: what an interrupt reports

    def on_start(done: list[dict[str, Any]]) -> None:
        bar.start(done)
        job.done = len(done)
        line = job.resume_line()
        if line:
            bar.bar.write(line)

    def progress(episode: dict[str, Any]) -> None:
        bar(episode)
        job.update()

    try:
        episodes = run_sweep(
            spec,
            args.out,
            backend=args.backend,
            workers=args.workers,
            ray_address=args.ray_address,
            overwrite=args.overwrite,
            command=command_line(args),
            progress=progress,
            on_start=on_start,
            block_size=block_size,
        )
    except KeyboardInterrupt:
        # The file is the truth: Ctrl-C may land between a write and its count.
        if job.done is not None:
            job.ran = max(job.ran, _episodes_written(Path(args.out)) - job.done)
        raise
    finally:
        bar.close()
    print(format_success_counts(spec, episodes))
    return episodes, job


def _episodes_written(run_dir: Path) -> int:
    """The episodes in ``run_dir``'s ``episodes.jsonl`` (0 when it cannot be read)."""
    from geoaac_gym.harness.rundir import read_episodes

    try:
        return len(read_episodes(run_dir / EPISODES_FILE, duplicates="first"))
    except (OSError, ValueError):
        return 0
