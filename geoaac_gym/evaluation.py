"""Seeded evaluation of a chunk policy with a horizon selector: :func:`evaluate`.

The data path, in one place: ``obs -> policy.predict_batch -> ChunkBatch -> one
ChunkedExecutionWrapper.step per env (selector picks h, h sub-steps run) -> next obs``.

Episode ``i`` of a run seeded ``seed`` resets its env with ``episode_seed(seed, i)`` and
draws the policy's noise from its own generator, seeded by that episode seed alone, so an
episode's record does not depend on which other episodes ran beside it: ``num_envs=4``
gives the records of ``num_envs=1`` exactly (tested; the reference policy's batched
inference is bit-identical to one-by-one).

>>> import numpy as np
>>> wilson_interval(8, 10)  # doctest: +ELLIPSIS
(0.49..., 0.94...)
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from geoaac_gym.selectors import make_selector
from geoaac_gym.selectors.base import HorizonSelector

__all__ = ["EpisodeRecord", "EvaluationResult", "evaluate", "policy_rng", "wilson_interval"]


def wilson_interval(
    successes: int, trials: int, z: float = 1.959963984540054
) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (default 95 %)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def policy_rng(reset_seed: int) -> np.random.Generator:
    """The policy-noise generator of the episode reset with ``reset_seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(reset_seed), 0x5EED]))


@dataclasses.dataclass
class EpisodeRecord:
    """What happened in one episode."""

    episode: int
    seed: int
    success: bool
    episode_return: float
    length: int
    inferences: int
    horizons: list[int]
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclasses.dataclass
class EvaluationResult:
    """Per-episode records and their summary."""

    task: str
    selector: str
    records: list[EpisodeRecord]

    @property
    def success_rate(self) -> float:
        return float(np.mean([r.success for r in self.records])) if self.records else float("nan")

    def summary(self) -> dict[str, Any]:
        n = len(self.records)
        successes = sum(r.success for r in self.records)
        horizons = [h for r in self.records for h in r.horizons]
        steps = sum(r.length for r in self.records)
        seconds = sum(r.seconds for r in self.records)
        return {
            "task": self.task,
            "selector": self.selector,
            "episodes": n,
            "successes": successes,
            "success_rate": successes / n if n else float("nan"),
            "success_ci95": list(wilson_interval(successes, n)),
            "mean_return": float(np.mean([r.episode_return for r in self.records]))
            if n
            else float("nan"),
            "mean_length": steps / n if n else float("nan"),
            "mean_horizon": float(np.mean(horizons)) if horizons else float("nan"),
            "median_horizon": float(np.median(horizons)) if horizons else float("nan"),
            "inferences_per_episode": float(np.mean([r.inferences for r in self.records]))
            if n
            else float("nan"),
            "env_steps_per_second": steps / seconds if seconds > 0 else float("nan"),
        }


@dataclasses.dataclass
class _Slot:
    env: Any
    episode: int = -1
    seed: int = 0
    rng: np.random.Generator | None = None
    obs: Any = None
    total: float = 0.0
    length: int = 0
    success: bool = False
    horizons: list[int] = dataclasses.field(default_factory=list)
    started: float = 0.0


def evaluate(
    policy: Any,
    task: str,
    selector: str | HorizonSelector | Callable[[], HorizonSelector] = "fixed-8",
    *,
    episodes: int = 10,
    seed: int = 1000,
    num_envs: int = 1,
    stop_on_success: bool = True,
    max_episode_steps: int | None = None,
    progress: Callable[[EpisodeRecord], None] | None = None,
    episode_ids: Sequence[int] | None = None,
) -> EvaluationResult:
    """Run ``episodes`` seeded episodes of ``task`` with ``policy`` and ``selector``.

    Args:
        policy: a chunk policy (:class:`geoaac_gym.policies.ChunkPolicy`); a multi-task
            policy is told the task.
        task: a task of :mod:`geoaac_gym.envs` (``"metaworld/push-v3@shift-0.2"``).
        selector: a name for :func:`~geoaac_gym.selectors.make_selector`, or a factory (a
            stateful selector needs one instance per env); an instance is used as is when
            ``num_envs == 1``.
        episodes: how many episodes; episode ``i`` is reset with ``episode_seed(seed, i)``.
        seed: the run seed. Keep evaluation seeds apart from the demonstration seed (0)
            and from any seeds used to tune.
        num_envs: envs stepped side by side, with one batched ``predict_batch`` per round;
            the policy is shared, so with ``num_envs > 1`` it must keep no per-episode state
            (``policy.reset()`` is called before each episode only when ``num_envs == 1``).
        stop_on_success: end an episode at its first successful step (LeRobot's MetaWorld
            evaluation does the same); success is "any step successful" either way.
        max_episode_steps: the episode limit; default the task's.
        progress: called with each finished record, as it finishes.
        episode_ids: run exactly these episode indices (e.g. the ones a resumed sweep still
            misses) instead of ``range(episodes)``; ``episodes`` is then ignored.
    """
    from geoaac_gym.envs.registry import episode_seed, task_layout
    from geoaac_gym.make import make

    if episode_ids is None:
        ids = list(range(_check_int(episodes, "episodes", 1)))
    else:
        ids = [_check_int(i, "episode_ids[]", 0) for i in episode_ids]
        if len(set(ids)) != len(ids) or not ids:
            raise ValueError(f"episode_ids must be distinct indices, at least one, got {ids!r}")
    _check_int(num_envs, "num_envs", 1)
    _check_int(seed, "seed", 0)
    new_selector = _selector_factory(selector, num_envs)
    layout = task_layout(task)
    env_kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    slots = [
        _Slot(
            make(
                task,
                selector=new_selector(),
                chunk_size=policy.chunk_size,
                layout=layout,
                **env_kwargs,
            )
        )
        for _ in range(min(num_envs, len(ids)))
    ]
    first = slots[0].env.selector
    num_samples = max(1, int(first.samples_per_decision))
    record_attention = "attention" in first.required_fields
    attention_step = getattr(first, "attention_step", 3)
    tasks = tuple(getattr(policy, "tasks", ()) or ())
    task_arg = task if tasks else None

    records: dict[int, EpisodeRecord] = {}
    queue = iter(ids)

    def start(slot: _Slot) -> bool:
        slot.episode = next(queue, -1)
        if slot.episode < 0:
            return False
        slot.seed = episode_seed(seed, slot.episode)
        slot.rng = policy_rng(slot.seed)
        slot.obs, _ = slot.env.reset(seed=slot.seed)
        slot.total, slot.length, slot.success, slot.horizons = 0.0, 0, False, []
        slot.started = time.perf_counter()
        if len(slots) == 1 and hasattr(policy, "reset"):
            policy.reset()  # batched envs share the policy: it must keep no per-episode state
        return True

    active = [s for s in slots if start(s)]
    try:
        while active:
            obs = np.stack([np.asarray(s.obs, dtype=np.float64) for s in active])
            batch = policy.predict_batch(
                obs,
                tasks=task_arg,
                num_samples=num_samples,
                record_attention=record_attention,
                attention_step=attention_step,
                rngs=[s.rng for s in active],
            )
            still = []
            for i, slot in enumerate(active):
                slot.obs, reward, terminated, truncated, info = slot.env.step(batch[i])
                slot.total += float(reward)
                slot.length += int(info["env_steps"])
                slot.horizons.append(int(info["horizon"]))
                slot.success = slot.success or bool(info.get("success", False))
                if terminated or truncated or (stop_on_success and slot.success):
                    record = EpisodeRecord(
                        episode=slot.episode,
                        seed=slot.seed,
                        success=slot.success,
                        episode_return=slot.total,
                        length=slot.length,
                        inferences=len(slot.horizons),
                        horizons=slot.horizons,
                        seconds=time.perf_counter() - slot.started,
                    )
                    records[slot.episode] = record
                    if progress is not None:
                        progress(record)
                    if start(slot):
                        still.append(slot)
                else:
                    still.append(slot)
            active = still
    finally:
        for slot in slots:
            slot.env.close()
    return EvaluationResult(task=task, selector=first.label, records=[records[i] for i in ids])


def _check_int(value: Any, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _selector_factory(selector: Any, num_envs: int) -> Callable[[], Any]:
    if isinstance(selector, str):
        make_selector(selector)  # fail early on an unknown name
        return lambda: make_selector(selector)
    if isinstance(selector, HorizonSelector):
        if num_envs > 1:
            raise ValueError(
                "selector must be a name or a factory when num_envs > 1 (one instance per env), "
                f"got the instance {selector!r}"
            )
        return lambda: selector
    if callable(selector):
        return selector
    raise ValueError(f"selector must be a selector name, instance or factory, got {selector!r}")
