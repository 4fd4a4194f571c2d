"""``geoaac-gym study``: the command line of :mod:`geoaac_gym.harness.study`."""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path
from typing import Any

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import add_command_parser, add_run_options, did_you_mean, set_command
from geoaac_gym.harness.study import (
    REGIMES,
    RESULTS_DIR,
    run_regime,
    write_summary,
)
from geoaac_gym.utils.progress import plural


def add_study_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``study`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(
        subparsers,
        "study",
        "Run (resume, extend) regimes of the study and write their reports.",
        epilog="Regimes:\n" + "\n".join(f"  {n:<18} {r.description}" for n, r in REGIMES.items()),
    )
    p.add_argument("regimes", nargs="*", metavar="REGIME", help="regimes to run (see below)")
    p.add_argument("--all", action="store_true", help="run every regime, in the order listed")
    p.add_argument("--summary", action="store_true", help="only rewrite the summary")
    p.add_argument("--list", action="store_true", help="list the regimes and their sweeps")
    p.add_argument(
        "--rerun", action="append", default=[], metavar="METHOD",
        help="run METHOD's episodes again (a label, or a base name for all its "
        "configurations: 'ms'); an interrupted rerun resumes with the same command",
    )  # fmt: skip
    p.add_argument(
        "--results", default=str(RESULTS_DIR), metavar="DIR",
        help=f"the results directory (default {RESULTS_DIR})",
    )  # fmt: skip
    add_run_options(p, backend=True, threads=1)
    return set_command(
        p,
        _study,
        saved="finished episodes are saved (packed) in each regime's directory of {results}",
    )


def _study(args: argparse.Namespace) -> int:
    if args.list:
        for name, regime in REGIMES.items():
            command = shlex.join(regime.sweep_command(Path(args.results) / name))
            print(f"{name}: {regime.description}\n  {command}")
        return 0
    names = list(REGIMES) if args.all else list(args.regimes)
    for name in names:
        if name not in REGIMES:
            raise ValueError(
                f"REGIME {name}: unknown regime.{did_you_mean(name, REGIMES)} Regimes are "
                f"{', '.join(REGIMES)}"
            )
    if not names and not args.summary:
        raise ValueError("name a REGIME (or --all, --summary, --list)")
    for name in names:
        try:
            result = run_regime(
                name, args.results, quiet=args.quiet, backend=args.backend,
                workers=args.workers, command=command_line(args), rerun=args.rerun,
            )  # fmt: skip
        except ValueError as exc:
            raise ValueError(f"regime {name}: {exc}") from exc
        if result.get("complete"):  # nothing ran: every file of the regime left as it was
            print(f"{name}: complete: {plural(result['episodes'], 'episode')}, nothing to run")
            continue
        print(
            f"{name}: {plural(result['episodes'], 'episode')} ({result['ran']} run now, "
            f"{result['seconds']:.0f} s) -> {result['report']}"
        )
    path = write_summary(args.results)
    print(f"summary -> {path}")
    print(path.read_text().split("## GeoAAC against")[0])
    return 0
