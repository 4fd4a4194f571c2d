"""The ``geoaac-gym`` command line: one subcommand per job (``collect``, ``train``, ``report``, ...).

Each subcommand's module defines ``add_<name>_parser(subparsers)`` (:func:`parser_function`),
which adds its parser and sets the command with :func:`geoaac_gym.cli.common.set_command`.
To add a command, add one line to :data:`COMMANDS`. The modules are imported lazily:
``geoaac-gym --help`` lists the commands from :data:`COMMANDS` alone.

>>> main(["--help"])  # doctest: +ELLIPSIS
usage: geoaac-gym [-h] [--version] COMMAND ...
...
0
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

__all__ = ["COMMANDS", "build_parser", "command_line", "main", "parser_function"]

#: Subcommands: name -> (module defining ``add_<name>_parser``, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    "collect": (
        "geoaac_gym.cli.collect",
        "collect expert demonstrations of tasks or suites as Minari datasets",
    ),
    "train": (
        "geoaac_gym.cli.train",
        "train the reference flow-matching policy on collected demonstrations",
    ),
    "sweep": (
        "geoaac_gym.cli.sweep",
        "paired tasks x selectors x seeds sweeps that resume (in-process, process pool or Ray)",
    ),
    "eval": (
        "geoaac_gym.cli.compare",
        "evaluate a policy with one or a few horizon selectors on seeded episodes",
    ),
    "compare": (
        "geoaac_gym.cli.compare",
        "the main job: fixed horizons, MS, SA and GeoAAC on paired episodes, with a report",
    ),
    "study": (
        "geoaac_gym.cli.study",
        "a study of a configuration file (--config): its regimes' sweeps, resumable, with a summary",
    ),
    "report": (
        "geoaac_gym.cli.report",
        "tables (paper Table III style), paired McNemar tests and plots of a results directory",
    ),
    "analyze": (
        "geoaac_gym.cli.analyze",
        "analyses of the denoising geometry: calibration against sampling uncertainty (paper Figs. 3, 5)",
    ),
    "evaluate-experts": (
        "geoaac_gym.cli.experts",
        "success, return and length of the bundled experts on seeded episodes (envs/EXPERTS.md)",
    ),
    "evaluate-policy": (
        "geoaac_gym.cli.model_card",
        "a policy's model-card results: success per task at fixed horizons, beside the experts",
    ),
    "train-sac-expert": (
        "geoaac_gym.cli.sac_expert",
        "train a Stable-Baselines3 SAC expert for a MuJoCo task and export its NumPy actor",
    ),
    "train-horizon": (
        "geoaac_gym.cli.train_horizon",
        "train a horizon rule with Stable-Baselines3 PPO and export it for learned[path=DIR]",
    ),
    "pace-thresholds": (
        "geoaac_gym.cli.pace_thresholds",
        "calibrate the pace selector's threshold of each task from its demonstrations",
    ),
    "headroom": ("geoaac_gym.cli.headroom", "headroom of a horizon rule by branching at decisions"),
}


def parser_function(name: str) -> str:
    """The name of the function that adds command ``name``'s parser: ``add_<name>_parser``,
    dashes as underscores (``parser_function("evaluate-policy") == "add_evaluate_policy_parser"``)."""
    return f"add_{name.replace('-', '_')}_parser"


def _requested_command(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv``: its first argument that is not an option."""
    for arg in argv:
        if arg == "--":
            return None
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser; the module of the subcommand named in ``argv`` is imported, no other."""
    from geoaac_gym import __version__

    parser = argparse.ArgumentParser(
        prog="geoaac-gym",
        description="geoaac-gym: demonstrations, evaluation and tools for chunked-action policies.",
        epilog="Run 'geoaac-gym COMMAND --help' for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"geoaac-gym {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", title="commands")
    wanted = _requested_command(argv)
    for name, (module, help_text) in COMMANDS.items():
        if name == wanted:
            add_parser = getattr(importlib.import_module(module), parser_function(name))
            add_parser(subparsers)
        else:  # a placeholder: listed in --help, replaced when the command is requested
            subparsers.add_parser(name, help=help_text, add_help=False)
    return parser


def command_line(args: argparse.Namespace) -> list[str]:
    """The command that produced ``args``, as run records store it (``["geoaac-gym", ...]``)."""
    argv = getattr(args, "_argv", None)  # set by main(); absent when a parser is used directly
    return ["geoaac-gym", *(sys.argv[1:] if argv is None else argv)]


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``geoaac-gym`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser(argv)  # imports the command's module
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    except KeyboardInterrupt:  # Ctrl-C while starting: nothing ran yet (exit status 130)
        print("interrupted while starting: nothing ran", file=sys.stderr)
        return 130
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    args._argv = argv  # the command line, for commands that record it
    try:
        return int(args.func(args) or 0)
    except SystemExit as exc:  # a command's parser.error()
        return exc.code if isinstance(exc.code, int) else 1
