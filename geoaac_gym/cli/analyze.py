"""``geoaac-gym analyze``: the command line of :mod:`geoaac_gym.harness.calibration`."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.calibration import (
    CACHE_DIR,
    DEFAULT_OUT,
    FIGURES,
    RESULT_FILE,
    CalibrationConfig,
    run_calibration,
    summary_table,
)
from geoaac_gym.utils.validation import check_int

_EPILOG = f"""\
outputs: OUT/{RESULT_FILE} (every number, with 95% bootstrap intervals), OUT/{FIGURES["fig3"]},
OUT/{FIGURES["fig5a"]}, OUT/{FIGURES["fig5b"]}; traces cached in OUT/{CACHE_DIR}/<key>/ (a rerun
regenerates no finished task). Formulas: docs/calibration.md.
"""


def add_analyze_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``analyze`` (with its analyses as sub-commands) to the ``geoaac-gym`` sub-parsers."""
    analyze = subparsers.add_parser(
        "analyze",
        help="analyses of the denoising geometry: calibration against sampling uncertainty "
        "(paper Figs. 3, 5)",
        description="Analyses of the denoising geometry of a flow-matching chunk policy.",
    )
    analyses = analyze.add_subparsers(
        dest="analysis", metavar="ANALYSIS", title="analyses", required=True
    )
    _add_calibration_parser(analyses)
    return analyze


def _add_calibration_parser(analyses: Any) -> argparse.ArgumentParser:
    from geoaac_gym.envs.registry import SUITES

    p = analyses.add_parser(
        "calibration",
        help="prefix geometry U_k / corrected U~_k vs leave-one-out sampling variance R_k "
        "(Figs. 3, 5a, 5b)",
        description=(
            "Rank correlation of the prefix-wise denoising geometry with the leave-one-out "
            "prefix variance of repeated sampling, per prefix length and per denoising stage, "
            "with 95% bootstrap intervals (paper Sec. III-A/B, Figs. 3 and 5)."
        ),
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    what = p.add_argument_group("what to measure")
    what.add_argument(
        "--policy", default="metaworld-mt10", metavar="NAME",
        help="a bundled policy name or a checkpoint directory (default metaworld-mt10)",
    )  # fmt: skip
    what.add_argument(
        "--suite", action="append", default=[], metavar="SUITE",
        help=f"a suite of tasks (repeatable; default metaworld-mt10 unless --task): {', '.join(SUITES)}",
    )  # fmt: skip
    what.add_argument(
        "--task", action="append", default=[], metavar="TASK", help="a task (repeatable)"
    )
    what.add_argument(
        "--observations", type=int, default=200, metavar="O",
        help="observations, spread evenly over the tasks (default 200)",
    )  # fmt: skip
    what.add_argument(
        "--samples", type=int, default=32, metavar="N",
        help="independent generations per observation (default 32, at least 3)",
    )  # fmt: skip
    what.add_argument(
        "--episodes", type=int, default=4, metavar="E",
        help="rollouts per task the observations are taken from, at least (default 4)",
    )  # fmt: skip
    what.add_argument(
        "--rollout-horizon", type=int, default=8, metavar="H",
        help="the rollouts run fixed-H (default 8)",
    )  # fmt: skip
    what.add_argument(
        "--max-episode-steps", type=int, default=None, metavar="N",
        help="the rollouts' episode limit (default: the task's)",
    )  # fmt: skip
    what.add_argument(
        "--seed", type=int, default=3000,
        help="seeds rollouts, generations and bootstrap (default 3000; evaluation uses 1000, "
        "the demonstrations 0)",
    )  # fmt: skip
    stats = p.add_argument_group("statistics")
    stats.add_argument(
        "--bootstrap", type=int, default=1000, metavar="B",
        help="bootstrap resamples of the observations (default 1000)",
    )  # fmt: skip
    stats.add_argument(
        "--fidelity-tol", type=float, default=1e-9, metavar="TOL",
        help="refuse an observation whose chunks differ from their re-integrated traces by "
        "more than TOL (default 1e-9)",
    )  # fmt: skip
    how = p.add_argument_group("how to run")
    how.add_argument(
        "--threads", type=int, default=1, metavar="N",
        help="torch threads (default 1: fastest for this small model on a busy machine)",
    )  # fmt: skip
    how.add_argument(
        "--out",
        default=DEFAULT_OUT,
        metavar="DIR",
        help=f"output directory (default {DEFAULT_OUT})",
    )
    how.add_argument("--no-plots", dest="plots", action="store_false", help="write no PNGs")
    how.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=lambda args: _main(args, p))
    return p


def _main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from geoaac_gym.cli import command_line
    from geoaac_gym.envs.collect import resolve_tasks
    from geoaac_gym.harness.rundir import check_writable
    from geoaac_gym.policies.pretrained import resolve_checkpoint

    command = command_line(args)
    try:
        for name, low in (
            ("observations", 3), ("samples", 3), ("episodes", 1), ("rollout_horizon", 1),
            ("seed", 0), ("bootstrap", 1), ("threads", 1),
        ):  # fmt: skip
            check_int(getattr(args, name), "--" + name.replace("_", "-"), low)
        if args.max_episode_steps is not None:
            check_int(args.max_episode_steps, "--max-episode-steps", 1)
        if not (0.0 <= args.fidelity_tol < math.inf):
            raise ValueError(
                f"--fidelity-tol must be a finite number >= 0, got {args.fidelity_tol!r}"
            )
        suites = args.suite or ([] if args.task else ["metaworld-mt10"])
        tasks = resolve_tasks(suites, args.task)
        if args.observations < len(tasks):
            raise ValueError(
                f"--observations must be at least the number of tasks ({len(tasks)}), one per "
                f"task, got {args.observations}"
            )
        resolve_checkpoint(args.policy)
        config = CalibrationConfig(
            policy=args.policy,
            tasks=tasks,
            observations=args.observations,
            samples=args.samples,
            episodes=args.episodes,
            rollout_horizon=args.rollout_horizon,
            max_episode_steps=args.max_episode_steps,
            seed=args.seed,
            bootstrap=args.bootstrap,
            fidelity_tol=args.fidelity_tol,
        )
    except ValueError as exc:
        parser.error(str(exc))
    problem = check_writable(Path(args.out))
    if problem:
        parser.error(problem)

    import torch

    torch.set_num_threads(args.threads)
    try:
        result = run_calibration(
            config, args.out, quiet=args.quiet, command=command, plots=args.plots
        )
    except ValueError as exc:  # a task the policy does not know, a horizon > H, the gate
        parser.error(str(exc))
    counts, fidelity = result["counts"], result["fidelity"]
    print(summary_table(result))
    print(
        f"{counts['observations_used']} observations x {config.samples} samples used, "
        f"{counts['observations_refused']} refused by the fidelity gate (max error "
        f"{fidelity['max_error']:.2g}, tol {fidelity['tol']:g}); "
        f"{len(result['cache']['tasks_loaded'])} of {len(config.tasks)} tasks from the cache"
    )
    print(f"{result['timings']['total_s']:.0f} s -> {Path(args.out) / RESULT_FILE}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``geoaac-gym analyze ARGS`` (for ``python -m geoaac_gym.harness.calibration calibration ...``)."""
    from geoaac_gym.cli import main as cli_main

    return cli_main(["analyze", *(sys.argv[1:] if argv is None else argv)])
