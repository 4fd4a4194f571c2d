"""``geoaac-gym report``: the command line of :mod:`geoaac_gym.harness.report`."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path
from typing import Any

from geoaac_gym.harness import report as report_module
from geoaac_gym.harness.report import (
    _write_report,
    format_table,
    load_episodes,
    method_order,
    success_table,
)


def add_report_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``report`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    parser = subparsers.add_parser(
        "report",
        help="tables, paired tests and plots of an evaluation run",
        description="\n\n".join(report_module.__doc__.split("\n\n")[1:4]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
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
    parser.set_defaults(func=lambda args: _main(args, parser))
    return parser


def _main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    source = Path(args.run_dir)
    if not source.exists():
        parser.error(f"RUN_DIR {source}: no such directory or file")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            episodes = load_episodes(source)
    except (FileNotFoundError, ValueError) as exc:
        parser.error(f"RUN_DIR {source}: {exc}")
    methods = method_order(e["method"] for e in episodes)
    if args.reference not in methods:
        parser.error(
            f"--reference {args.reference}: not a method of the run; methods present: "
            f"{', '.join(methods)}"
        )
    for w in caught:
        print(f"warning: {w.message}")
    paths = _write_report(episodes, source, args.out, args.reference)
    print(format_table(success_table(episodes)))
    print()
    for path in paths.values():
        print(f"wrote {path}")
    return 0
