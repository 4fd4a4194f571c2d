"""``geoaac-gym report``: the command line of :mod:`geoaac_gym.harness.report`."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path
from typing import Any

from geoaac_gym.cli.common import add_command_parser, set_command
from geoaac_gym.harness import report as report_module
from geoaac_gym.harness.report import (
    format_summary,
    load_episodes,
    method_order,
    write_report,
)


def add_report_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``report`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    # the module docstring less its title line and its closing notes: what a run holds and
    # what the report writes
    parser = add_command_parser(
        subparsers, "report", "\n\n".join(report_module.__doc__.split("\n\n")[1:4])
    )
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (or its .jsonl)")
    parser.add_argument(
        "--out", metavar="DIR", default=None, help="output directory (default RUN_DIR/report)"
    )
    parser.add_argument(
        "--reference",
        default="geoaac",
        metavar="METHOD",
        help="the method compared against every other (default geoaac)",
    )
    return set_command(parser, _report)


def _report(args: argparse.Namespace) -> int:
    source = Path(args.run_dir)
    if not source.exists():
        raise ValueError(f"RUN_DIR {source}: no such directory or file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            episodes = load_episodes(source)
        except (FileNotFoundError, ValueError) as exc:
            raise ValueError(f"RUN_DIR {source}: {exc}") from exc
        load_warnings = list(caught)  # write_report reads the run again: its warnings repeat
        methods = method_order(e["method"] for e in episodes)
        if args.reference not in methods:
            raise ValueError(
                f"--reference {args.reference}: not a method of the run; methods present: "
                f"{', '.join(methods)}"
            )
        for w in load_warnings:
            print(f"warning: {w.message}")
        paths = write_report(source, args.out, reference=args.reference)
    print(format_summary(episodes))
    print()
    for path in paths.values():
        print(f"wrote {path}")
    return 0
