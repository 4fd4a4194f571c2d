"""The in-process stepping path of :func:`geoaac_gym.harness.evaluation.rollout`
(``vector="none"``): :class:`~geoaac_gym.ChunkedExecutionWrapper` envs stepped in this
process, filmed with ``video_dir``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.harness import video
from geoaac_gym.harness.env_factory import make_env
from geoaac_gym.harness.episode_bookkeeping import EpisodeBook, RolloutSettings, Slot
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.types import ChunkBatch, Decision
from geoaac_gym.utils.observations import observation_row, stack_observations

__all__ = ["run_inprocess"]


def run_inprocess(
    settings: RolloutSettings,
    selectors: list[HorizonSelector],
    make_kwargs: dict[str, Any],
    video_dir: str | Path | None,
    record: set[int],
) -> tuple[EpisodeBook, str]:
    """Build one env per selector (those of the episodes in ``record`` filmed into
    ``video_dir``) and run the settings' episodes on them: (the run's book, its label)."""
    task = settings.task
    kwargs = {**make_kwargs, **(video.render_kwargs(task) if video_dir is not None else {})}
    envs = [make_env(task, selector, kwargs) for selector in selectors]
    probe = envs[0].selector
    run = EpisodeBook(settings, probe, envs[0].delay_mode)
    recorders: list[Any] = [None] * len(envs)
    if video_dir is not None:  # (closes the envs if it fails)
        envs, recorders = video.with_video(envs, task, probe.label, Path(video_dir))
    _step_envs(run, envs, recorders, record)
    return run, probe.label


def _step_envs(run: EpisodeBook, envs: list[Any], recorders: list[Any], record: set[int]) -> None:
    """Step ``envs`` (ChunkedExecutionWrappers) in this process until the queue is empty."""
    policy = run.policy
    slots = [Slot(env=env, recorder=rec) for env, rec in zip(envs, recorders, strict=True)]

    def start(slot: Slot) -> bool:
        if not run.next_episode(slot):
            return False
        if slot.recorder is not None:
            slot.recorder.next_episode(slot.episode, slot.episode in record)
        # The ended episode's last observation is never read: dropped before the reset, its
        # camera images (rendered when read, geoaac_gym.envs.pixels) are never rendered.
        slot.obs = None
        slot.obs, _ = slot.env.reset(seed=slot.seed)
        slot.started = time.perf_counter()
        if len(slots) == 1 and hasattr(policy, "reset"):
            policy.reset()  # batched envs share the policy: it must keep no per-episode state
        return True

    shared = _shared_selector(envs)
    active = [s for s in slots if start(s)]
    try:
        while active:
            obs = stack_observations([s.obs for s in active])
            batch = run.predict(obs, active, [s.env.prefix for s in active] if run.guided else None)
            decisions = (
                _decide_round(shared, batch, [s.env for s in active]) if len(active) > 1 else None
            )
            still = []
            for i, slot in enumerate(active):
                # (unpacked at once: no name keeps the step's observation alive past a reset)
                slot.obs, reward, terminated, truncated, info = (
                    slot.env.step(batch[i])
                    if decisions is None
                    else slot.env.step_with_decision(batch[i], decisions[i])
                )
                row = observation_row(obs, i)
                ended = run.add_step(slot, row, reward, terminated, truncated, info)
                if not ended or start(slot):
                    still.append(slot)
            active = still
    finally:
        for slot in slots:
            slot.env.close()  # also writes a video still being recorded


def _shared_selector(envs: list[Any]) -> HorizonSelector | None:
    """``envs[0]``'s selector if it may decide a whole round with one ``select_batch``: there
    are several envs, it is not ``stateful``, every env holds the same configuration (type and
    label) and no env adds flow times of its own; else ``None``."""
    # One task and one set of arguments: the envs share one layout.
    probe = envs[0].selector
    if len(envs) < 2 or probe.stateful:
        return None
    same = all(
        type(env.selector) is type(probe)
        and env.selector.label == probe.label
        and env.times is None
        for env in envs
    )
    return probe if same else None


def _decide_round(
    selector: HorizonSelector | None, batch: ChunkBatch, envs: list[Any]
) -> list[Decision] | None:
    """The round's decisions from one ``select_batch``, with the envs' layout and decision
    steps: what each env's ``step`` would decide.

    ``None`` (each env decides in its ``step``) without a shared selector, or when a field of
    the batch does not have the shape the env's action space asks for (the env's ``step``
    then raises its own error, naming H, D and T)."""
    if selector is None:
        return None
    env = envs[0]
    for name, space in env.action_space.items():
        value = getattr(batch, name, None)
        if value is None or np.shape(value)[1:] != space.shape:
            return None
    steps = [e.decision_step() for e in envs]
    return selector.select_batch(batch, env.layout, steps)
