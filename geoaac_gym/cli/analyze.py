"""``geoaac-gym analyze``: the command line of :mod:`geoaac_gym.harness.calibration`."""

from __future__ import annotations

import argparse
from pathlib import Path

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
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
from geoaac_gym.harness.calibration import (
    CACHE_DIR,
    DEFAULT_OUT,
    FIGURES,
    RESULT_FILE,
    CalibrationConfig,
    run_calibration,
    summary_table,
)
from geoaac_gym.harness.calibration import check as calibration_check
from geoaac_gym.utils.progress import plural

_DESCRIPTION = """\
Rank correlation of the prefix-wise denoising geometry with the leave-one-out prefix variance
of repeated sampling, per prefix length and per denoising stage, with 95% bootstrap intervals
(paper Sec. III-A/B, Figs. 3 and 5)."""

_EPILOG = f"""\
outputs: OUT/{RESULT_FILE} (every number, with 95% bootstrap intervals), OUT/{FIGURES["fig3"]},
OUT/{FIGURES["fig5a"]}, OUT/{FIGURES["fig5b"]}; traces cached in OUT/{CACHE_DIR}/<key>/ (a rerun
regenerates no finished task). Formulas: docs/calibration.md.
"""

#: Help of the options derived from :class:`CalibrationConfig`.
CONFIG_HELP = {
    "observations": "observations, spread evenly over the tasks",
    "samples": "independent generations per observation (at least 3)",
    "episodes": "rollouts per task the observations are taken from, at least",
    "rollout_horizon": "the rollouts run fixed-H",
    "max_episode_steps": "the rollouts' episode limit (default: the task's)",
    "seed": "seeds rollouts, generations and bootstrap (evaluation uses 1000, the "
    "demonstrations 0)",
    "bootstrap": "bootstrap resamples of the observations",
    "fidelity_tol": "refuse an observation whose chunks differ from their re-integrated "
    "traces by more than TOL",
}
_STATISTICS = ("bootstrap", "fidelity_tol")
_METAVARS = {"observations": "O", "samples": "N", "episodes": "E", "rollout_horizon": "H"}
_METAVARS.update(bootstrap="B", fidelity_tol="TOL")
#: The tasks when neither --suite nor --task is given.
DEFAULT_SUITE = "metaworld-mt10"


def add_analyze_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``analyze`` (with its analyses as sub-commands) to the ``geoaac-gym`` sub-parsers."""
    analyze = add_command_parser(
        subparsers, "analyze", "Analyses of the denoising geometry of a flow-matching chunk policy."
    )
    analyses = analyze.add_subparsers(
        dest="analysis", metavar="ANALYSIS", title="analyses", required=True
    )
    _add_calibration_parser(analyses)
    _add_check_parser(analyses)
    return analyze


def _add_calibration_parser(analyses: Subparsers) -> argparse.ArgumentParser:
    p = add_command_parser(
        analyses,
        "calibration",
        _DESCRIPTION,
        epilog=_EPILOG,
        help="prefix geometry U_k / corrected U~_k vs leave-one-out sampling variance R_k "
        "(Figs. 3, 5a, 5b)",
    )
    what = p.add_argument_group("what to measure")
    add_policy_option(what)
    add_task_options(what, suite_help=f"; default {DEFAULT_SUITE} unless --task")
    add_dataclass_options(
        what,
        CalibrationConfig,
        help=CONFIG_HELP,
        exclude=("policy", "tasks", *_STATISTICS),
        metavar=_METAVARS,
    )
    stats = p.add_argument_group("statistics")
    add_dataclass_options(
        stats, CalibrationConfig, help=CONFIG_HELP, only=_STATISTICS, metavar=_METAVARS
    )
    how = p.add_argument_group("how to run")
    add_run_options(
        how,
        out=DEFAULT_OUT,
        out_metavar="DIR",
        out_help="output directory",
        threads=1,
        threads_note=": fastest for this small model on a busy machine",
    )
    how.add_argument("--no-plots", dest="plots", action="store_false", help="write no PNGs")
    return set_command(
        p, _calibration, saved=f"the traces of finished tasks are cached in {{out}}/{CACHE_DIR}"
    )


def _calibration(args: argparse.Namespace) -> int:
    from geoaac_gym.policies.pretrained import resolve_checkpoint

    tasks = resolve_task_options(args.suite, args.task, default_suites=[DEFAULT_SUITE])
    config = config_from_args(CalibrationConfig, args, tasks=tasks)
    resolve_checkpoint(args.policy)
    check_out(args.out)
    result = run_calibration(
        config, args.out, quiet=args.quiet, command=command_line(args), plots=args.plots
    )
    counts, fidelity = result["counts"], result["fidelity"]
    print(summary_table(result))
    print(
        f"{plural(counts['observations_used'], 'observation')} x {config.samples} samples used, "
        f"{counts['observations_refused']} refused by the fidelity gate (max error "
        f"{fidelity['max_error']:.2g}, tol {fidelity['tol']:g}); "
        f"{len(result['cache']['tasks_loaded'])} of {len(config.tasks)} tasks from the cache"
    )
    print(f"{result['timings']['total_s']:.0f} s -> {Path(args.out) / RESULT_FILE}")
    return 0


#: Help of the options derived from :class:`~geoaac_gym.harness.calibration.check.CheckConfig`.
CHECK_HELP = {
    "observations_per_task": "observations per task and setting (fewer where a failed-only "
    "setting runs out of failed decisions)",
    "samples": CONFIG_HELP["samples"],
    "episodes": CONFIG_HELP["episodes"],
    "failed_episodes": "failed-only setting: run episodes until this many failed ...",
    "max_episodes": "... or this many ran, per task",
    "rollout_horizon": CONFIG_HELP["rollout_horizon"],
    "max_episode_steps": CONFIG_HELP["max_episode_steps"],
    "seed": CONFIG_HELP["seed"],
    "bootstrap": CONFIG_HELP["bootstrap"],
    "fidelity_tol": CONFIG_HELP["fidelity_tol"],
}


def _add_check_parser(analyses: Subparsers) -> argparse.ArgumentParser:
    settings = calibration_check.SETTINGS
    p = add_command_parser(
        analyses,
        "calibration-check",
        "Per setting (policy, tasks, T, episodes), from N generations of each observation: "
        "the share of the variance of GeoAAC's boundary k50 that lies between observations "
        "(vs noise redraws), and the Spearman rho of one generation's k50 with the k50 of the "
        "N-sample reference profile R_k, against a pre-registered criterion.",
        epilog=f"settings: {'; '.join(f'{n}: {s.description}' for n, s in settings.items())}. "
        f"outputs: OUT/{calibration_check.RESULT_FILE}, OUT/{calibration_check.TABLE_FILE}. "
        "Formulas and the criterion: docs/calibration.md.",
        help="between-observation share of k50's variance and rho(k50, reference k50), per setting",
    )
    what = p.add_argument_group("what to measure")
    what.add_argument(
        "--setting",
        action="append",
        default=[],
        choices=tuple(settings),
        metavar="NAME",
        help=f"a setting (repeatable; default all: {', '.join(settings)})",
    )
    add_task_options(
        what, suites=False, task_help=f"an unperturbed task (repeatable; default {DEFAULT_SUITE})"
    )
    add_dataclass_options(
        what,
        calibration_check.CheckConfig,
        help=CHECK_HELP,
        exclude=("tasks", "settings", *_STATISTICS),
        metavar=_METAVARS,
    )
    stats = p.add_argument_group("statistics")
    add_dataclass_options(
        stats,
        calibration_check.CheckConfig,
        help=CHECK_HELP,
        only=_STATISTICS,
        metavar=_METAVARS,
    )
    how = p.add_argument_group("how to run")
    add_run_options(
        how,
        out=calibration_check.DEFAULT_OUT,
        out_metavar="DIR",
        out_help="output directory",
        threads=1,
        threads_note=": fastest for this small model on a busy machine",
    )
    return set_command(p, _calibration_check)


def _calibration_check(args: argparse.Namespace) -> int:
    tasks = resolve_task_options([], args.task, default_suites=[DEFAULT_SUITE])
    settings = tuple(args.setting) or tuple(calibration_check.SETTINGS)
    config = config_from_args(calibration_check.CheckConfig, args, tasks=tasks, settings=settings)
    check_out(args.out)
    result = calibration_check.run_check(
        config, args.out, quiet=args.quiet, command=command_line(args)
    )
    print(calibration_check.check_table(result), end="")
    print(f"-> {Path(args.out) / calibration_check.RESULT_FILE}")
    return 0
