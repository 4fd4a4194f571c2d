"""``geoaac-gym headroom``: the command line of :mod:`geoaac_gym.harness.headroom`."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    add_command_parser,
    add_dataclass_options,
    add_policy_option,
    add_run_options,
    check_out,
    config_from_args,
    set_command,
)
from geoaac_gym.harness.headroom import (
    DECISIONS_FILE,
    ORACLE_FILES,
    REPORT_FILE,
    HeadroomConfig,
    decisions_path,
    read_decisions,
    report_text,
    run_headroom,
)
from geoaac_gym.harness.headroom_analysis import (
    best_fixed_horizon,
    markdown_table,
    oracle_summary,
    oracle_table,
    summarize,
)
from geoaac_gym.utils.io_utils import atomic_write_text, write_json
from geoaac_gym.utils.progress import current_job

_DESCRIPTION = """\
Counterfactual headroom of a base horizon rule. Episodes run with the base rule; at decisions
drawn uniformly from each episode the state is saved, every candidate horizon runs on the
decision's prediction and the base rule continues to the end of the episode, K times with
common random numbers. This estimates Q(s, h), the success probability of choosing h now, and
the headroom, the mean of max_h Q(s, h) - Q(s, h_base), with cluster-bootstrap intervals over
episodes and a split-half estimate free of the max's upward bias. Each decision is one JSON
line in OUT/decisions.jsonl, with the strategies' features (GeoAAC's profile, k50 and q; MS's
entropy curve; SA's pointers; time, phase, latency).

With --oracle it runs the oracle reference instead: a privileged, greedy rule that branches at
every decision of each episode and runs the horizon of highest estimated Q (a tie keeps the
base's horizon, else the smallest), one JSON line per episode in OUT/oracle.jsonl; the report
puts its success next to the base rule's on the same episodes. --probe DIR asks whether the
strategies' features predict the best horizon at a decision better than time, task and
latency alone (DIR/probe.md, DIR/probe.json)."""

_EPILOG = """\
examples:
  geoaac-gym headroom --task metaworld-mt10@delay-4 --base fixed-8 --episodes 10 \\
      --decisions 5 --continuations 4 --out results/headroom/hold-4
  geoaac-gym headroom --base-from results/study/tuning-async-4 \\
      --task metaworld-mt10@async-4 --out results/headroom/async-4
  geoaac-gym headroom --report results/headroom/hold-4
  geoaac-gym headroom --oracle --task metaworld-mt10@async-4 --episodes 2 --continuations 2 \\
      --out results/headroom/async-4
  geoaac-gym headroom --probe results/headroom/async-4
Rerun the same command to resume (Ctrl-C keeps every finished decision); more --episodes or
--decisions extend a run. Cost: about episodes x decisions x candidates x K continuation
episodes per task; the oracle's: about episodes x (decisions of an episode) x candidates x K.
Formulas and the record's fields: docs/headroom.md.
"""

#: Help of the options derived from :class:`HeadroomConfig`.
CONFIG_HELP = {
    "task": "a task or a suite with its suffixes, e.g. metaworld-mt10@delay-4 (no default: "
    "required to run)",
    "out": "the output directory (no default: required to run)",
    "base": "the base rule, a selector name (see also --base-from)",
    "candidates": "the horizons tried at each decision (clamped under async latency)",
    "episodes": "episodes per task",
    "decisions": "decisions branched per episode, drawn uniformly from its decisions",
    "continuations": "K, continuations of each candidate (common random numbers)",
    "seed": "the run seed (the evaluation regimes' seed branches the study's episodes)",
    "num_samples": "samples of MS's entropy features (0: none)",
    "max_episode_steps": "episode limit (default: the task's)",
}
_METAVARS = {"task": "TASK", "out": "DIR", "base": "NAME", "candidates": "H", "continuations": "K"}


def add_headroom_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``headroom`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "headroom", _DESCRIPTION, epilog=_EPILOG)
    what = p.add_argument_group("what to measure")
    add_policy_option(what)
    add_dataclass_options(
        what,
        HeadroomConfig,
        help=CONFIG_HELP,
        exclude=("policy", "out"),
        defaults={"task": None},
        metavar=_METAVARS,
    )
    what.add_argument(
        "--base-from",
        metavar="RUN_DIR",
        help="take the base rule from a tuning run: its fixed horizon of highest success "
        "(a tie goes to the larger horizon), e.g. results/study/tuning-hold-4",
    )
    what.add_argument(
        "--oracle",
        action="store_true",
        help="run the oracle reference instead (privileged: it branches at every decision and "
        "runs the best h; --decisions and --num-samples play no part) into DIR/oracle.jsonl",
    )
    how = p.add_argument_group("how to run")
    add_dataclass_options(
        how,
        HeadroomConfig,
        help=CONFIG_HELP,
        only=("out",),
        defaults={"out": None},
        metavar=_METAVARS,
    )
    add_run_options(
        how,
        overwrite="delete the decisions (with --oracle: the oracle's episodes) of an earlier "
        "run in DIR instead of resuming",
        threads=1,
        threads_note="; fastest for these small models on a busy machine",
    )
    p.add_argument(
        "--report",
        metavar="DIR",
        help="run nothing: recompute the headroom table (and the oracle's, where DIR holds "
        "an oracle run) from DIR's records (DIR/report.md)",
    )
    p.add_argument(
        "--probe",
        metavar="DIR",
        help="run nothing: do the strategies' features predict the best h at DIR's decisions "
        "better than time, task and latency? (DIR/probe.md, DIR/probe.json; on a busy "
        "machine run it with OMP_NUM_THREADS=1, which keeps NumPy's BLAS to one thread)",
    )
    # What an interrupted run keeps: the oracle sets its own records (see _headroom).
    p.set_defaults(records="decisions", records_file=DECISIONS_FILE)
    return set_command(p, _headroom, saved="finished {records} are saved in {out}/{records_file}")


def _headroom(args: argparse.Namespace) -> int:
    if args.report is not None:
        return _report(Path(args.report))
    if args.probe is not None:
        return _probe(Path(args.probe))
    if args.task is None or args.out is None:
        raise ValueError("--task and --out are required to run (or pass --report DIR)")
    base = args.base
    if args.base_from is not None:
        base = _tuned_base(Path(args.base_from))
    from geoaac_gym.policies.pretrained import resolve_checkpoint

    config = config_from_args(HeadroomConfig, args, base=base)
    resolve_checkpoint(config.policy)
    check_out(config.out)
    started, options = time.perf_counter(), {"quiet": args.quiet, "command": command_line(args)}
    if args.oracle:
        from geoaac_gym.harness.headroom_oracle import run_oracle

        args.records, args.records_file = "oracle episodes", ORACLE_FILES.records
        records = run_oracle(config, overwrite=args.overwrite, **options)
        print(oracle_table(oracle_summary(records)), end="")
    else:
        records = run_headroom(config, overwrite=args.overwrite, **options)
        print(markdown_table(summarize(records)), end="")
    job = current_job()
    if job is not None:
        print(job.finish_line(time.perf_counter() - started, Path(config.out) / args.records_file))
    return 0


def _tuned_base(run_dir: Path) -> str:
    """The best fixed horizon of the tuning run in ``run_dir``, said in one line."""
    from geoaac_gym.harness.rundir import episodes_path, read_episodes

    if not run_dir.is_dir():
        raise ValueError(f"--base-from {run_dir}: no such directory")
    episodes = read_episodes(episodes_path(run_dir), duplicates="last", bad_lines="skip")
    try:
        label, rate, count = best_fixed_horizon(episodes)
    except ValueError as exc:
        raise ValueError(f"--base-from {run_dir}: {exc}") from None
    print(
        f"base: {label}, the best fixed horizon of {run_dir} (success {rate:.3f}, {count} episodes)"
    )
    return label


def _report(directory: Path) -> int:
    if directory.is_dir():
        if (
            not decisions_path(directory).is_file()
            and not (directory / ORACLE_FILES.records).is_file()
        ):
            raise ValueError(
                f"--report {directory}: no {DECISIONS_FILE} (or .gz) and no "
                f"{ORACLE_FILES.records} there"
            )
        text = report_text(directory)
        atomic_write_text(directory / REPORT_FILE, text)
    elif directory.is_file():
        text = markdown_table(summarize(read_decisions(directory)))
    else:
        raise ValueError(f"--report {directory}: no {DECISIONS_FILE} (or .gz) there")
    print(text, end="")
    return 0


def _probe(directory: Path) -> int:
    from geoaac_gym.harness.headroom_probe import (
        PROBE_JSON,
        PROBE_MD,
        probe_decisions,
        probe_markdown,
    )

    records = read_decisions(decisions_path(directory)) if directory.is_dir() else []
    if not records:
        raise ValueError(
            f"--probe {directory}: no directory with {DECISIONS_FILE} (or .gz) records"
        )
    probe = probe_decisions(records)
    text = probe_markdown(probe)
    write_json(directory / PROBE_JSON, probe)
    atomic_write_text(directory / PROBE_MD, text)
    print(text, end="")
    return 0
