"""Success of a policy at fixed horizons, per task, beside the scripted experts: the model card's
table (``geoaac-gym evaluate-policy``).

:func:`run` evaluates the policy with ``fixed-h`` for every h, and the task's expert, on the
same seeded episodes; each (task, method) result is appended to ``OUT.jsonl`` as it finishes,
so an interrupted run resumes.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.policies.base import ChunkPolicy

__all__ = [
    "EVAL_EPISODES",
    "EVAL_HORIZON",
    "EVAL_SEED",
    "evaluate_expert",
    "markdown_table",
    "run",
    "training_evaluation",
]

#: The evaluation at the end of ``geoaac-gym train``: episodes per task, fixed horizon, run seed.
EVAL_EPISODES, EVAL_HORIZON, EVAL_SEED = 10, 8, 1000


def evaluate_expert(task: str, episodes: int, seed: int) -> dict[str, Any]:
    """The task's expert on the evaluation episodes (``episode_seed(seed, i)``), ending at success."""
    from geoaac_gym.harness.experts import evaluate_task
    from geoaac_gym.seeding import episode_seed

    seeds = [episode_seed(seed, i) for i in range(episodes)]
    row = evaluate_task(task, episodes, seeds=seeds, stop_on_success=True)  # as evaluate()
    return {**row, "successes": row["n_success"]}


def run(
    policy_name: str,
    tasks: list[str],
    horizons: list[int],
    episodes: int,
    seed: int,
    out: Path,
    num_envs: int = 25,
    experts: bool = True,
) -> dict[str, Any]:
    """Evaluate ``policy_name`` at ``fixed-h`` for each of ``horizons`` (and the experts) on
    ``tasks``; write ``out`` (JSON) and ``out.jsonl`` (one line per finished cell, read back on
    a rerun with the same ``episodes`` and ``seed``). Returns the content of ``out``."""
    from geoaac_gym.harness.evaluation import evaluate
    from geoaac_gym.policies import load

    policy = load(policy_name)
    log = out.with_name(out.name + ".jsonl")
    done: dict[tuple[str, str], dict[str, Any]] = {}
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:  # a line cut by an interruption
                continue
            if row.get("episodes") == episodes and row.get("seed") == seed:
                done[(row["task"], row["method"])] = row
    methods = [f"fixed-{h}" for h in horizons] + (["expert"] if experts else [])
    with log.open("a") as handle:
        for task in tasks:
            for method in methods:
                if (task, method) in done:
                    continue
                started = time.perf_counter()
                if method == "expert":
                    summary = evaluate_expert(task, episodes, seed)
                else:
                    summary = evaluate(
                        policy, task, method, episodes=episodes, seed=seed, num_envs=num_envs
                    ).summary()
                row = {
                    "task": task,
                    "method": method,
                    "episodes": episodes,
                    "seed": seed,
                    "success_rate": summary["success_rate"],
                    "successes": summary["successes"],
                    "mean_length": summary["mean_length"],
                    "inferences_per_episode": summary.get("inferences_per_episode"),
                    "seconds": round(time.perf_counter() - started, 1),
                }
                done[(task, method)] = row
                handle.write(json.dumps(row) + "\n")
                handle.flush()
                print(
                    f"{task} {method}: {row['success_rate']:.2f} ({row['seconds']} s)",
                    file=sys.stderr,
                )
    table = {task: {m: done[(task, m)]["success_rate"] for m in methods} for task in tasks}
    mean = {m: float(np.mean([table[t][m] for t in tasks])) for m in methods}
    result = {
        "policy": str(policy_name),
        "episodes": episodes,
        "seed": seed,
        "methods": methods,
        "success": table,
        "mean": mean,
        "cells": list(done.values()),
    }
    out.write_text(json.dumps(result, indent=1))
    return result


def markdown_table(result: dict[str, Any]) -> str:
    """Tasks × methods success table, best fixed horizon per row in bold, mean row last."""
    methods = result["methods"]
    lines = ["| task | " + " | ".join(methods) + " |", "|---" * (len(methods) + 1) + "|"]
    rows = [*result["success"].items(), ("**mean**", result["mean"])]
    for task, rates in rows:
        policy_best = max(v for m, v in rates.items() if m != "expert")
        cells = [
            f"**{rates[m]:.2f}**"
            if m != "expert" and rates[m] == policy_best
            else f"{rates[m]:.2f}"
            for m in methods
        ]
        lines.append(f"| {task.removeprefix('metaworld/')} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def training_evaluation(
    episodes: int = EVAL_EPISODES,
    horizon: int = EVAL_HORIZON,
    seed: int = EVAL_SEED,
    *,
    verbose: bool = False,
) -> Callable[[ChunkPolicy, Sequence[str]], dict[str, Any]] | None:
    """The ``evaluate_fn`` of :func:`geoaac_gym.policies.train.train`: ``episodes`` episodes
    per task at the fixed horizon ``horizon`` from run seed ``seed``; ``None`` when
    ``episodes`` is 0."""
    if episodes <= 0:
        return None

    def evaluate_tasks(policy: ChunkPolicy, tasks: Sequence[str]) -> dict[str, Any]:
        from geoaac_gym.harness.evaluation import evaluate

        selector = f"fixed-{horizon}"
        success = {}
        for name in tasks:
            result = evaluate(
                policy, name, selector, episodes=episodes, seed=seed, num_envs=min(episodes, 10)
            )
            success[name] = result.success_rate
            if verbose:
                print(f"eval {name} {selector}: {result.success_rate:.2f}", file=sys.stderr)
        return {
            "selector": selector,
            "episodes": episodes,
            "seed": seed,
            "success": success,
            "mean_success": float(np.mean(list(success.values()))),
        }

    return evaluate_tasks
