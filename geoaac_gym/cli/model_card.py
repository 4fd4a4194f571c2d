"""``geoaac-gym model_card``: the command line of :mod:`geoaac_gym.harness.model_card`."""

from __future__ import annotations

import argparse
from pathlib import Path

from geoaac_gym.harness.model_card import (
    markdown_table,
    run,
)


def main(argv: list[str] | None = None) -> int:
    from geoaac_gym.envs.collect import resolve_tasks

    p = argparse.ArgumentParser(
        prog="python -m geoaac_gym.harness.model_card", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("policy", help="a bundled policy name or a checkpoint directory")
    p.add_argument("--suite", action="append", default=[])
    p.add_argument("--task", action="append", default=[])
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--num-envs", type=int, default=25)
    p.add_argument("--no-experts", action="store_true")
    p.add_argument("--out", type=Path, required=True, help="results JSON (a .jsonl log beside it)")
    args = p.parse_args(argv)
    try:
        tasks = resolve_tasks(args.suite, args.task)
    except ValueError as exc:
        p.error(str(exc))
    result = run(
        args.policy,
        tasks,
        args.horizons,
        args.episodes,
        args.seed,
        args.out,
        args.num_envs,
        not args.no_experts,
    )
    print(markdown_table(result))
    return 0
