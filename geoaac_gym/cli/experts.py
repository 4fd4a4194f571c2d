"""``geoaac-gym evaluate-experts``: the command line of :mod:`geoaac_gym.harness.experts`."""

from __future__ import annotations

import argparse
import platform
import time

from geoaac_gym.cli.common import Subparsers, add_command_parser, add_episode_options, set_command
from geoaac_gym.harness.experts import DEFAULT_TASKS, evaluate_task, format_table
from geoaac_gym.utils.io_utils import write_json
from geoaac_gym.utils.validation import check_int

_DESCRIPTION = """\
Episode i is reset with seed i (--seed0 shifts them), on the registry's envs (exact
seeding, MetaWorld included, and a bool info["success"] with the registry's criteria),
in the one rollout loop (geoaac_gym.harness.evaluation.rollout: the expert as a
one-action chunk policy, ExpertPolicy, executed with fixed-1):

* MetaWorld: success at any step; the episode ends at the first success (as MetaWorld's
  terminate_on_success does) or after 500 steps, so length is steps to success.
* Fetch, Reacher-v5, Pusher-v5: full episodes (50 / 50 / 100 steps); success is the
  criterion on the *last* step (the object is still on the goal, the fingertip still on
  the target).

Every row also gives success_any_step: the criterion met at some step of the episode
(for MetaWorld the same as success). evaluate_task(..., stop_on_success=True) ends every
family's episodes at the first success, as geoaac_gym.harness.evaluation.evaluate does
by default, so that success and length compare with a policy's.

The default task list is the MT10 tasks, the three Fetch tasks with experts, Reacher and
Pusher."""

#: Episodes per task (envs/EXPERTS.md reports 50).
EPISODES = 50


def add_evaluate_experts_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``evaluate-experts`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "evaluate-experts", _DESCRIPTION)
    add_episode_options(p, episodes=EPISODES)
    p.add_argument(
        "--seed0", type=int, default=0, metavar="N", help="episode i is reset with seed0 + i"
    )
    p.add_argument(
        "--tasks",
        nargs="+",
        default=list(DEFAULT_TASKS),
        metavar="TASK",
        help="the tasks (default: the MT10 tasks, the Fetch tasks with experts, Reacher, Pusher)",
    )
    p.add_argument("--json", default=None, metavar="PATH", help="also write the results here")
    return set_command(p, _evaluate_experts)


def _evaluate_experts(args: argparse.Namespace) -> int:
    check_int(args.episodes, "--episodes", 1)
    check_int(args.seed0, "--seed0", 0)
    rows = []
    for task in args.tasks:
        r = evaluate_task(task, args.episodes, args.seed0)
        print(
            f"{task:40s} success {r['n_success']:3d}/{r['episodes']}  return "
            f"{r['mean_return']:9.2f}  length {r['mean_length']:6.1f}  ({r['wall_s']} s)",
            flush=True,
        )
        rows.append(r)
    print()
    print(format_table(rows))
    if args.json:
        meta = {
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "machine": f"{platform.node()} {platform.machine()} {platform.processor()}".strip(),
            "python": platform.python_version(),
            "episodes": args.episodes,
            "seed0": args.seed0,
        }
        write_json(args.json, {"meta": meta, "results": rows})
    return 0
