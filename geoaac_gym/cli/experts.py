"""``geoaac-gym experts``: the command line of :mod:`geoaac_gym.harness.experts`."""

from __future__ import annotations

import argparse
import json
import platform
import time

from geoaac_gym.harness.experts import (
    DEFAULT_TASKS,
    evaluate_task,
    format_table,
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Evaluate the experts on seeded episodes.")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed0", type=int, default=0, help="episode i is reset with seed0 + i")
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    p.add_argument("--json", type=str, default=None, help="write the results here")
    args = p.parse_args(argv)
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
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "results": rows}, f, indent=2)
            f.write("\n")
    return 0
