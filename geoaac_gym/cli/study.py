"""``geoaac-gym study``: the command line of :mod:`geoaac_gym.harness.study`."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    Subparsers,
    add_command_parser,
    add_run_options,
    did_you_mean,
    set_command,
)
from geoaac_gym.harness.study import Study, load_study, run_regime, write_summary
from geoaac_gym.utils.progress import plural


def add_study_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``study`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(
        subparsers,
        "study",
        "Run (resume, extend) regimes of a study and write their reports. The study is a "
        "Python file that defines STUDY, a geoaac_gym.harness.study.Study: its regimes, "
        "its results directory and its summary template.",
        epilog="Example: geoaac-gym study --config experiments/study/config.py --list",
    )
    p.add_argument(
        "--config",
        required=True,
        metavar="FILE",
        help="the study's configuration, a Python file defining STUDY "
        "(e.g. experiments/study/config.py)",
    )
    p.add_argument("regimes", nargs="*", metavar="REGIME", help="regimes to run (see --list)")
    p.add_argument("--all", action="store_true", help="run every regime, in the order listed")
    p.add_argument("--summary", action="store_true", help="only rewrite the summary")
    p.add_argument("--list", action="store_true", help="list the regimes and their sweeps")
    p.add_argument(
        "--rerun",
        action="append",
        default=[],
        metavar="METHOD",
        help="run METHOD's episodes again (a label, or a base name for all its "
        "configurations: 'ms'); an interrupted rerun resumes with the same command",
    )
    p.add_argument(
        "--results",
        default=None,
        metavar="DIR",
        help="the results directory (default: the configuration's)",
    )
    add_run_options(p, backend=True, threads=1)
    return set_command(
        p,
        _study,
        saved="finished episodes are saved (packed) in each regime's directory of {results}",
    )


def _load(args: argparse.Namespace) -> tuple[Study, Path]:
    """The study of ``--config`` and the results directory (``--results`` or the study's,
    set into ``args`` for the message of an interruption)."""
    try:
        study = load_study(args.config)
    except ValueError as exc:
        raise ValueError(f"--config {exc}") from None
    if args.results is None:
        args.results = str(study.results)
    return study, Path(args.results)


def _study(args: argparse.Namespace) -> int:
    study, results = _load(args)
    if args.list:
        for name, regime in study.regimes.items():
            command = shlex.join(regime.sweep_command(results / name))
            print(f"{name}: {regime.description}\n  {command}")
        return 0
    names = list(study.regimes) if args.all else list(args.regimes)
    for name in names:
        if name not in study.regimes:
            raise ValueError(
                f"REGIME {name}: unknown regime.{did_you_mean(name, study.regimes)} Regimes are "
                f"{', '.join(study.regimes)}"
            )
    if not names and not args.summary:
        raise ValueError("name a REGIME (or --all, --summary, --list)")
    for name in names:
        try:
            result = run_regime(
                study.regimes[name],
                results,
                quiet=args.quiet,
                backend=args.backend,
                workers=args.workers,
                ray_address=args.ray_address,
                command=command_line(args),
                rerun=args.rerun,
            )
        except ValueError as exc:
            raise ValueError(f"regime {name}: {exc}") from exc
        if result.get("complete"):  # nothing ran: every file of the regime left as it was
            print(f"{name}: complete: {plural(result['episodes'], 'episode')}, nothing to run")
            continue
        print(
            f"{name}: {plural(result['episodes'], 'episode')} ({result['ran']} run now, "
            f"{result['seconds']:.0f} s) -> {result['report']}"
        )
    path = write_summary(study, results)
    print(f"summary -> {path}")
    text = path.read_text()
    print(text.split(study.preview_until)[0] if study.preview_until else text)
    return 0
