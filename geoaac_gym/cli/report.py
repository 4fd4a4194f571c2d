"""``geoaac-gym report``: the command line of :mod:`geoaac_gym.harness.report`."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from geoaac_gym.cli.common import Subparsers, add_command_parser, set_command
from geoaac_gym.harness.report import (
    format_summary,
    load_episodes,
    method_order,
    write_report,
)

_DESCRIPTION = """\
A run directory holds episodes.jsonl — one JSON object per finished episode, with task,
method (the selector label), episode, seed, success, episode_return, length, inferences,
horizons and seconds — and optionally run.json (free metadata: command, versions,
commit). Episodes are *paired*: episode i of every method of a task starts from the same
reset seed, so methods are compared episode by episode with McNemar's exact test rather
than as two independent proportions.

geoaac-gym report RUN_DIR writes into RUN_DIR/report/:

* report.md — the tasks × methods success table (the paper's Table III; best per row in
  bold), every adaptive method against the run's best fixed horizon, fixed-8 and its own
  shuffled control (Holm-adjusted p-values, baseline_comparisons), the paired
  comparisons of the reference (default geoaac) against every other method, the
  per-method cost table (inferences, policy samples and measured policy seconds per
  episode) and the plots; methods are marked by kind: (ours), (control), (privileged)
  (method_kind);
* table.csv (success rates), comparisons.csv (paired counts and p-values);
* success.png, cost_benefit.png, horizon_over_time.png, horizon_distribution.png and,
  when the records carry motion primitives (geoaac_gym.harness.phases),
  horizon_by_primitive.png (the paper's Fig. 4 analogue)."""


def add_report_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``report`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    parser = add_command_parser(subparsers, "report", _DESCRIPTION)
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
