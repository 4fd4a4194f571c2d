"""``geoaac-gym sweep``: the command line of :mod:`geoaac_gym.harness.sweep`."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.envs.collect import resolve_tasks
from geoaac_gym.harness.rundir import check_writable
from geoaac_gym.harness.sweep import (
    BACKENDS,
    DEFAULT_BLOCK_SIZE,
    EPISODES_FILE,
    SweepSpec,
    run_sweep_with_bar,
    success_table,
)
from geoaac_gym.policies.pretrained import resolve_checkpoint
from geoaac_gym.utils.validation import check_int

_EPILOG = """\
layout: RUN_DIR/run.json (spec, command, versions, git commit, times);
RUN_DIR/episodes.jsonl (one JSON object per episode: task, method, episode, seed, success,
episode_return, length, inferences, horizons, seconds).
Episode i of every selector is reset with the same seed (paired). Rerun the same command to
resume an interrupted sweep: only the missing episodes run.
"""


def add_sweep_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``sweep`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    from geoaac_gym.envs.registry import SUITES
    from geoaac_gym.selectors import SELECTOR_NAMES

    p = subparsers.add_parser(
        "sweep",
        help="evaluate a policy on tasks x selectors x seeded episodes (resumable)",
        description=(
            "Evaluate a policy with several horizon selectors on tasks, on paired seeded "
            "episodes; results go to RUN_DIR/episodes.jsonl, one line per episode."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    what = p.add_argument_group("what to evaluate")
    what.add_argument(
        "--policy", required=True, metavar="NAME",
        help="a bundled policy name or a checkpoint directory",
    )  # fmt: skip
    what.add_argument(
        "--suite", action="append", default=[], metavar="SUITE",
        help=f"a suite of tasks (repeatable): {', '.join(SUITES)}; '@perturbation' suffixes allowed",
    )  # fmt: skip
    what.add_argument(
        "--task", action="append", default=[], metavar="TASK",
        help="a task (repeatable), e.g. metaworld/push-v3, metaworld/push-v3@shift-0.2",
    )  # fmt: skip
    what.add_argument(
        "--selector", action="append", default=[], required=True, metavar="NAME",
        help=f"a horizon selector (repeatable): {', '.join(SELECTOR_NAMES)}",
    )  # fmt: skip
    what.add_argument(
        "--episodes", type=int, default=50, help="episodes per task and selector (default 50)"
    )
    what.add_argument("--seed", type=int, default=1000, help="the run seed (default 1000)")
    what.add_argument(
        "--max-episode-steps", type=int, default=None, metavar="N",
        help="episode limit (default: the task's)",
    )  # fmt: skip
    what.add_argument(
        "--no-stop-on-success", dest="stop_on_success", action="store_false",
        help="run episodes to the time limit instead of ending them at the first success",
    )  # fmt: skip
    how = p.add_argument_group("how to run")
    how.add_argument(
        "--num-envs", type=int, default=1, metavar="N",
        help="envs per evaluate call, with batched inference (default 1; same results)",
    )  # fmt: skip
    how.add_argument("--backend", choices=BACKENDS, default="inprocess", help="default inprocess")
    how.add_argument(
        "--workers", type=int, default=1, metavar="N",
        help="worker processes for --backend process/ray (default 1)",
    )  # fmt: skip
    how.add_argument(
        "--block-size", type=int, default=DEFAULT_BLOCK_SIZE, metavar="N",
        help=f"episodes per work unit (default {DEFAULT_BLOCK_SIZE}, at least --num-envs)",
    )  # fmt: skip
    how.add_argument(
        "--threads", type=int, default=1, metavar="N",
        help="torch threads of this process with --backend inprocess (default 1: torch's own "
        "default of one per core is 10-20x slower for these small models on a busy machine)",
    )  # fmt: skip
    how.add_argument("--out", required=True, metavar="RUN_DIR", help="the run directory")
    how.add_argument(
        "--overwrite", action="store_true",
        help="delete the episodes of an earlier sweep in RUN_DIR instead of resuming",
    )  # fmt: skip
    how.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=lambda args: _main(args, p))
    return p


def _main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from geoaac_gym.cli import command_line

    command = command_line(args)
    try:
        tasks = resolve_tasks(args.suite, args.task)
        spec = SweepSpec(
            policy=args.policy,
            tasks=tasks,
            selectors=args.selector,
            episodes=args.episodes,
            seed=args.seed,
            num_envs=args.num_envs,
            stop_on_success=args.stop_on_success,
            max_episode_steps=args.max_episode_steps,
        )
        check_int(args.workers, "--workers", 1)
        check_int(args.threads, "--threads", 1)
        check_int(args.block_size, "--block-size", 1)
        resolve_checkpoint(spec.policy)
    except ValueError as exc:  # an unknown task/selector, a bad number, no checkpoint
        parser.error(str(exc))  # exits with status 2
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            parser.error("--backend ray needs Ray: pip install 'geoaac-gym[ray]'")
    if args.backend == "inprocess" and args.workers != 1:
        parser.error("--workers > 1 needs --backend process or ray")
    problem = check_writable(Path(args.out))
    if problem:
        parser.error(problem)

    if args.backend == "inprocess":
        import torch

        torch.set_num_threads(args.threads)
    try:
        episodes = run_sweep_with_bar(
            spec,
            args.out,
            quiet=args.quiet,
            backend=args.backend,
            workers=args.workers,
            overwrite=args.overwrite,
            block_size=args.block_size,
            command=command,
        )
    except ValueError as exc:  # another spec in RUN_DIR, a bad checkpoint, a task mismatch
        parser.error(str(exc))
    print(success_table(spec, episodes))
    print(f"{len(episodes)} episodes -> {Path(args.out) / EPISODES_FILE}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``geoaac-gym sweep ARGS`` (for ``python -m geoaac_gym.harness.sweep ARGS``); the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="geoaac-gym")
    add_sweep_parser(parser.add_subparsers(dest="command"))
    try:
        args = parser.parse_args(["sweep", *argv])
        args._argv = ["sweep", *argv]
        return int(args.func(args) or 0)
    except SystemExit as exc:  # --help, usage errors, parser.error()
        return exc.code if isinstance(exc.code, int) else 1
