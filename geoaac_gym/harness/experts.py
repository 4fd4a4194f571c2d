"""Evaluate the experts of :mod:`geoaac_gym.envs.experts` on seeded episodes
(``geoaac-gym evaluate-experts``).

Episode ``i`` is reset with seed ``i`` (``seed0`` shifts them) on the registry's envs, in the
one rollout loop (:func:`geoaac_gym.harness.evaluation.rollout`: the expert as a one-action
chunk policy, :class:`ExpertPolicy`, run with ``fixed-1``). MetaWorld episodes end at the
first success (success at any step); Fetch, Reacher-v5 and Pusher-v5 run full episodes and
succeed by the criterion on the last step. ``success_any_step`` is the criterion met at some
step; ``stop_on_success=True`` ends every family's episodes at the first success, as
:func:`~geoaac_gym.harness.evaluation.evaluate` does.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from geoaac_gym.envs.experts import Expert, expert_for
from geoaac_gym.envs.registry import METAWORLD_MT10, task_spec
from geoaac_gym.types import ChunkBatch, ChunkPrediction

#: The MT10 tasks, the three Fetch tasks with experts, Reacher and Pusher.
DEFAULT_TASKS = (
    *(f"metaworld/{n}" for n in METAWORLD_MT10),
    "robotics/FetchReach-v4",
    "robotics/FetchPush-v4",
    "robotics/FetchPickAndPlace-v4",
    "mujoco/Reacher-v5",
    "mujoco/Pusher-v5",
)


class ExpertPolicy:
    """An expert (:class:`geoaac_gym.envs.experts.Expert`) as a chunk policy of one action,
    so that :func:`geoaac_gym.harness.evaluation.rollout` runs it: with ``fixed-1`` every
    decision is one env step, the expert's action (the wrapper clips it to the action space,
    which the experts' actions are within)."""

    chunk_size = 1
    tasks: tuple[str, ...] = ()
    denoising_steps = None

    def __init__(self, expert: Expert, action_dim: int) -> None:
        self.expert = expert
        self.name = expert.name
        self.action_dim = int(action_dim)

    def reset(self, seed: int | None = None) -> None:
        """Reset the expert's state (``seed`` unused: the experts draw nothing)."""
        self.expert.reset()

    def predict(self, obs: npt.ArrayLike, **kwargs: Any) -> ChunkPrediction:
        """The expert's action for one observation, as a (1, D) chunk."""
        return self.predict_batch(np.asarray(obs)[None], **kwargs)[0]

    def predict_batch(
        self,
        obs: np.ndarray,
        *,
        tasks: str | Sequence[str] | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = 3,
        rngs: Sequence[np.random.Generator] | None = None,
    ) -> ChunkBatch:
        """One action per row of ``obs``, as a (B, 1, D) chunk (the noise arguments unused)."""
        actions = [np.asarray(self.expert(row), dtype=np.float64) for row in obs]
        return ChunkBatch(np.stack(actions)[:, None, :])


def expert_policy(task: str) -> ExpertPolicy:
    """``expert_for(task)`` as an :class:`ExpertPolicy`."""
    layout = task_spec(task).layout
    dims = (
        *layout.translation,
        *layout.rotation,
        *(() if layout.gripper is None else (layout.gripper,)),
    )
    return ExpertPolicy(expert_for(task), max(dims) + 1)


def evaluate_task(
    task: str,
    episodes: int,
    seed0: int = 0,
    seeds: Sequence[int] | None = None,
    stop_on_success: bool = False,
) -> dict[str, Any]:
    """Success rate, mean return and mean length of ``expert_for(task)`` over seeded episodes.

    Args:
        task: the task.
        episodes: how many episodes.
        seed0: episode ``i`` is reset with ``seed0 + i`` ...
        seeds: ... or with ``seeds[i]`` (e.g. ``episode_seed(run_seed, i)``).
        stop_on_success: end every episode at its first successful step, which counts as
            success (MetaWorld's always do).
    """
    from geoaac_gym.harness.evaluation import rollout

    family = task_spec(task).family
    policy = expert_policy(task)
    if seeds is None:
        seeds = range(seed0, seed0 + episodes)
    elif len(seeds) != episodes:
        raise ValueError(f"seeds must hold {episodes} seeds (one per episode), got {len(seeds)}")
    last_success: dict[int, bool] = {}  # the criterion on each episode's last step

    def observer(episode: int, obs: np.ndarray, info: dict[str, Any]) -> None:
        last_success[episode] = bool(info["success"])

    stops = family == "metaworld" or stop_on_success
    t0 = time.time()
    records = rollout(
        policy,
        task,
        "fixed-1",
        range(episodes),
        reset_seeds=lambda i: int(seeds[i]),
        stop_on_success=stops,
        observer=observer,
    ).records
    evers = [r.success for r in records]  # the wrapper's success: at any step
    successes = evers if stops else [last_success[r.episode] for r in records]
    return {
        "task": task,
        "expert": policy.name,
        "episodes": episodes,
        "seeds": [int(seeds[0]), int(seeds[-1])],
        "success_rate": float(np.mean(successes)),
        "n_success": int(np.sum(successes)),
        "success_any_step": float(np.mean(evers)),
        "mean_return": float(np.mean([r.episode_return for r in records])),
        "mean_length": float(np.mean([r.length for r in records])),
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
