"""``geoaac-gym evaluate-policy``: the command line of :mod:`geoaac_gym.harness.model_card`."""

from __future__ import annotations

import argparse
from pathlib import Path

from geoaac_gym.cli.common import (
    REQUIRED,
    Subparsers,
    add_command_parser,
    add_episode_options,
    add_policy_option,
    add_run_options,
    add_task_options,
    resolve_task_options,
    set_command,
)
from geoaac_gym.harness.model_card import markdown_table, run
from geoaac_gym.utils.validation import check_int

_DESCRIPTION = """\
geoaac-gym evaluate-policy POLICY --suite metaworld-mt10 --horizons 1 2 4 8 16 --episodes 50
--out results.json evaluates the policy (a bundled name or a checkpoint directory) with
fixed-h for every h on the same seeded episodes (run seed --seed, apart from the
demonstrations' 0), and the task's expert on those episodes too: the results of a model card.
Each (task, method) result is appended to results.json.jsonl as it finishes, so an
interrupted run resumes; the JSON summary and a Markdown table are written at the end."""

#: The defaults of a model card's evaluation.
HORIZONS, EPISODES, SEED, NUM_ENVS = (1, 2, 4, 8, 16), 50, 1000, 25


def add_evaluate_policy_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``evaluate-policy`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "evaluate-policy", _DESCRIPTION)
    add_policy_option(p, positional=True)
    add_task_options(p)
    p.add_argument(
        "--horizons",
        type=int,
        nargs="+",
        default=list(HORIZONS),
        metavar="H",
        help=f"the fixed horizons (default {' '.join(map(str, HORIZONS))})",
    )
    add_episode_options(
        p, episodes=EPISODES, seed=SEED, episodes_help="episodes per task and horizon"
    )
    p.add_argument(
        "--num-envs",
        type=int,
        default=NUM_ENVS,
        metavar="N",
        help=f"envs stepped together with batched inference (default {NUM_ENVS})",
    )
    p.add_argument("--no-experts", action="store_true", help="leave out the experts' column")
    add_run_options(
        p,
        out=REQUIRED,
        out_metavar="JSON",
        quiet=None,
        out_help="the results JSON (a .jsonl log of finished results beside it)",
    )
    return set_command(p, _evaluate_policy, saved="finished results are logged in {out}.jsonl")


def _evaluate_policy(args: argparse.Namespace) -> int:
    tasks = resolve_task_options(args.suite, args.task)
    check_int(args.episodes, "--episodes", 1)
    check_int(args.num_envs, "--num-envs", 1)
    for horizon in args.horizons:
        check_int(horizon, "--horizons", 1)
    result = run(
        args.policy,
        tasks,
        args.horizons,
        args.episodes,
        args.seed,
        Path(args.out),
        args.num_envs,
        not args.no_experts,
    )
    print(markdown_table(result))
    return 0
