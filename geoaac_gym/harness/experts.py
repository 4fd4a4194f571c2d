"""Evaluate the experts of :mod:`geoaac_gym.envs.experts` on seeded episodes.

::

    python -m geoaac_gym.harness.experts --episodes 50 [--json PATH] [--tasks T ...]

Episode ``i`` is reset with seed ``i`` (``--seed0`` shifts them), on the registry's envs
(:func:`geoaac_gym.envs.make_env`: exact seeding, MetaWorld included, and a bool
``info["success"]`` with the registry's criteria):

* MetaWorld: success at any step; the episode ends at the first success (as MetaWorld's
  ``terminate_on_success`` does) or after 500 steps, so ``length`` is steps to success.
* Fetch, Reacher-v5, Pusher-v5: full episodes (50 / 50 / 100 steps); success is the criterion
  on the *last* step (the object is still on the goal, the fingertip still on the target).

Every row also gives ``success_any_step``: the criterion met at some step of the episode
(for MetaWorld the same as ``success``). ``evaluate_task(..., stop_on_success=True)`` ends
every family's episodes at the first success, as :func:`geoaac_gym.harness.evaluation.evaluate` does
by default, so that ``success`` and ``length`` compare with a policy's.

The default task list is the MT10 tasks, the three Fetch tasks with experts, Reacher and
Pusher.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from geoaac_gym.envs.experts import expert_for
from geoaac_gym.envs.registry import METAWORLD_MT10, make_env, task_spec

DEFAULT_TASKS = (
    *(f"metaworld/{n}" for n in METAWORLD_MT10),
    "robotics/FetchReach-v4",
    "robotics/FetchPush-v4",
    "robotics/FetchPickAndPlace-v4",
    "mujoco/Reacher-v5",
    "mujoco/Pusher-v5",
)


def evaluate_task(
    task: str,
    episodes: int,
    seed0: int = 0,
    seeds: Sequence[int] | None = None,
    stop_on_success: bool = False,
) -> dict[str, Any]:
    """Success rate, mean return and mean length of ``expert_for(task)`` over seeded episodes.

    Episode ``i`` is reset with ``seed0 + i``, or with ``seeds[i]`` when given (e.g. the
    ``episode_seed(run_seed, i)`` seeds of :func:`geoaac_gym.harness.evaluation.evaluate`).
    ``stop_on_success``: every episode ends at its first successful step, which counts as
    success (MetaWorld's always do); otherwise the module's criteria.
    """
    family = task_spec(task).family
    expert = expert_for(task)
    env = make_env(task)
    if seeds is None:
        seeds = range(seed0, seed0 + episodes)
    elif len(seeds) != episodes:
        raise ValueError(f"seeds must hold {episodes} seeds (one per episode), got {len(seeds)}")
    successes, evers, returns, lengths = [], [], [], []
    t0 = time.time()
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        expert.reset()
        ret, steps, success, ever = 0.0, 0, False, False
        while True:
            obs, reward, terminated, truncated, info = env.step(expert(obs))
            ret += float(reward)
            steps += 1
            ever = ever or info["success"]
            if (family == "metaworld" or stop_on_success) and info["success"]:
                success = True
                break
            if terminated or truncated:
                success = info["success"] if family != "metaworld" else ever
                break
        successes.append(success)
        evers.append(ever)
        returns.append(ret)
        lengths.append(steps)
    env.close()
    return {
        "task": task,
        "expert": expert.name,
        "episodes": episodes,
        "seeds": [int(seeds[0]), int(seeds[-1])],
        "success_rate": float(np.mean(successes)),
        "n_success": int(np.sum(successes)),
        "success_any_step": float(np.mean(evers)),
        "mean_return": float(np.mean(returns)),
        "mean_length": float(np.mean(lengths)),
        "wall_s": round(time.time() - t0, 1),
    }


def format_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of :func:`evaluate_task` results."""
    lines = [
        "| task | expert | success | success at any step | mean return | mean length |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['expert']} | {r['n_success']}/{r['episodes']} "
            f"({100 * r['success_rate']:.0f} %) | {100 * r['success_any_step']:.0f} % | "
            f"{r['mean_return']:.2f} | "
            f"{r['mean_length']:.1f} |"
        )
    return "\n".join(lines)
