"""Seeded evaluation of a chunk policy with a horizon selector: :func:`evaluate`, and
:func:`rollout`, the one rollout loop under it (calibration and expert evaluation use it too).

Each round, ``policy.predict_batch`` predicts one chunk per active env and each env's
:class:`~geoaac_gym.ChunkedExecutionWrapper` executes the horizon its selector picks.
Episode ``i`` resets with ``episode_seed(seed, i)`` and draws its policy noise from
``policy_rng`` of that seed alone (:mod:`geoaac_gym.seeding`), so its record does not depend
on which episodes ran beside it: ``num_envs`` and ``vector`` never change the records.
The pieces: :mod:`~geoaac_gym.harness.episode_records`, :mod:`~geoaac_gym.harness.env_factory`,
:mod:`~geoaac_gym.harness.episode_bookkeeping`, :mod:`~geoaac_gym.harness.inprocess_rollout`
and :mod:`~geoaac_gym.harness.vector_rollout`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence, Sized
from pathlib import Path

from geoaac_gym.harness import video
from geoaac_gym.harness.env_factory import OWN_MAKE_KWARGS, SelectorSource, env_kwargs
from geoaac_gym.harness.episode_bookkeeping import EpisodeBook, Observer, RolloutSettings
from geoaac_gym.harness.episode_records import TIMING_FIELDS, EpisodeRecord, EvaluationResult
from geoaac_gym.harness.inprocess_rollout import run_inprocess
from geoaac_gym.harness.stats import wilson_interval
from geoaac_gym.harness.vector_rollout import run_vector
from geoaac_gym.policies.base import ChunkPolicy, check_policy
from geoaac_gym.selectors import make_selector
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.tasks import TaskName
from geoaac_gym.utils.validation import check_int

__all__ = [
    "VECTOR_MODES",
    "EpisodeRecord",
    "EvaluationResult",
    "OWN_MAKE_KWARGS",
    "TIMING_FIELDS",
    "Observer",
    "env_kwargs",
    "evaluate",
    "rollout",
    "wilson_interval",
]

#: How :func:`evaluate` steps its envs: in-process list, ``SyncVectorEnv``, ``AsyncVectorEnv``.
VECTOR_MODES = ("none", "sync", "async")


def evaluate(
    policy: ChunkPolicy,
    task: str,
    selector: SelectorSource = "fixed-8",
    *,
    episodes: int = 10,
    seed: int = 1000,
    num_envs: int = 1,
    stop_on_success: bool = True,
    max_episode_steps: int | None = None,
    progress: Callable[[EpisodeRecord], None] | None = None,
    episode_ids: Sequence[int] | None = None,
    vector: str = "none",
    video_dir: str | Path | None = None,
    video_episodes: int = 3,
) -> EvaluationResult:
    """Run ``episodes`` seeded episodes of ``task`` with ``policy`` and ``selector``.

    Args:
        policy: a chunk policy (:class:`geoaac_gym.policies.ChunkPolicy`); a multi-task
            policy is told the task.
        task: a task of :mod:`geoaac_gym.envs` (``"metaworld/push-v3@shift-0.2"``). A task
            with dict observations (Fetch) is built with ``flat_obs=True``: the policy sees
            ``[observation, desired_goal]``, what ``geoaac-gym collect --flat-obs`` records.
        selector: a name for :func:`~geoaac_gym.selectors.make_selector`, or a factory (one
            instance per env); an instance only when ``num_envs == 1``. In-process with
            several envs, one instance decides each round with one ``select_batch`` unless
            the selector declares ``stateful = True``. With ``vector="async"`` it must pickle
            (cloudpickle).
        episodes: how many episodes; episode ``i`` is reset with ``episode_seed(seed, i)``.
        seed: the run seed (keep it apart from the demonstration seed 0 and tuning seeds).
        num_envs: envs stepped side by side, with one batched ``predict_batch`` per round;
            the policy is shared, so with ``num_envs > 1`` it must keep no per-episode state
            (``policy.reset()`` is called before each episode only when ``num_envs == 1``).
        stop_on_success: end an episode at its first successful step; success is "any step
            successful" either way.
        max_episode_steps: the episode limit; default the task's.
        progress: called with each finished record, as it finishes.
        episode_ids: run exactly these episode indices (e.g. the ones a resumed sweep still
            misses) instead of ``range(episodes)``; ``episodes`` is then ignored.
        vector: ``"none"`` (envs stepped in this process), ``"sync"`` (``SyncVectorEnv``) or
            ``"async"`` (``AsyncVectorEnv``, one worker process per env; a script needs the
            ``if __name__ == "__main__":`` guard); the records are the same.
        video_dir: record episodes here as ``<task>-<selector>-episode-<i>.mp4``, every
            control step a frame (:mod:`~geoaac_gym.harness.video`); in-process only, needs
            moviepy (``geoaac-gym[video]``). The records are those of a run without video.
        video_episodes: how many episodes to record: the first ``video_episodes`` of the run
            (of ``episode_ids`` if given); 0 records none.

    Raises:
        ValueError: a bad argument (naming it).
    """
    ids = _episode_ids(episodes, episode_ids)
    check_int(num_envs, "num_envs", 1)
    check_int(seed, "seed", 0)
    _check_stepping(vector, video_dir, video_episodes)
    return rollout(
        policy,
        task,
        selector,
        ids,
        seed=seed,
        num_envs=num_envs,
        stop_on_success=stop_on_success,
        max_episode_steps=max_episode_steps,
        progress=progress,
        vector=vector,
        video_dir=video_dir,
        video_episodes=video_episodes,
    )


def rollout(
    policy: ChunkPolicy,
    task: str,
    selector: SelectorSource,
    episodes: Iterable[int],
    *,
    seed: int = 1000,
    reset_seeds: Callable[[int], int] | None = None,
    num_envs: int = 1,
    stop_on_success: bool = True,
    max_episode_steps: int | None = None,
    progress: Callable[[EpisodeRecord], None] | None = None,
    observer: Observer | None = None,
    vector: str = "none",
    video_dir: str | Path | None = None,
    video_episodes: int = 0,
) -> EvaluationResult:
    """The rollout loop under :func:`evaluate` (which checks the arguments), on the episodes
    ``episodes`` gives; the records come in the order they were drawn.

    Args:
        episodes: distinct episode indices, drawn lazily: with one in-process env the next
            only after the previous episode ended, so a generator may decide from what
            ``observer`` saw whether to go on. A vector env needs a sized sequence.
        reset_seeds: ``reset_seeds(i)`` replaces ``episode_seed(seed, i)`` as episode ``i``'s
            reset seed (its noise is still ``policy_rng`` of it).
        observer: called after every decision (:data:`Observer`).

    The other arguments are :func:`evaluate`'s.
    """
    check_policy(policy)
    make_kwargs = env_kwargs(policy, task, max_episode_steps=max_episode_steps)
    first, new_selector = _selector_factory(selector, num_envs)
    if video_dir is not None:
        episodes = list(episodes)
    num_slots = min(num_envs, len(episodes)) if isinstance(episodes, Sized) else num_envs
    settings = RolloutSettings(
        policy=policy,
        task=task,
        episodes=episodes,
        seed=seed,
        reset_seeds=reset_seeds,
        stop_on_success=stop_on_success,
        progress=progress,
        observer=observer,
        layout=make_kwargs["layout"],
    )
    if vector == "none":
        record = set(list(episodes)[:video_episodes]) if video_dir is not None else set()
        selectors = [first, *(new_selector() for _ in range(num_slots - 1))]
        run, label = run_inprocess(settings, selectors, make_kwargs, video_dir, record)
    else:
        if not isinstance(episodes, Sized):
            raise ValueError(f"vector={vector!r} needs a sized sequence of episodes")
        # The first instance for the label and the fields; the envs build their own.
        latency = TaskName.parse(task).latency
        delay_mode = make_kwargs.get("delay_mode", "hold") if latency is None else latency.mode
        run, label = EpisodeBook(settings, first, delay_mode), first.label
        sub_selector = selector if isinstance(selector, str) else new_selector
        run_vector(run, vector, task, sub_selector, make_kwargs, num_slots)
    return EvaluationResult(task=task, selector=label, records=[run.records[i] for i in run.order])


def _check_stepping(vector: str, video_dir: str | Path | None, video_episodes: int) -> None:
    """``vector`` is one of :data:`VECTOR_MODES`; ``video_dir`` goes with in-process envs,
    ``video_episodes`` >= 0 and moviepy installed."""
    if vector not in VECTOR_MODES:
        raise ValueError(f"vector must be one of {list(VECTOR_MODES)}, got {vector!r}")
    if video_dir is not None:
        if vector != "none":
            raise ValueError(
                f"video_dir records in-process envs only: use vector='none', not {vector!r}"
            )
        check_int(video_episodes, "video_episodes", 0)
        video.require_moviepy()


def _episode_ids(episodes: int, episode_ids: Sequence[int] | None) -> list[int]:
    if episode_ids is None:
        return list(range(check_int(episodes, "episodes", 1)))
    ids = [check_int(i, "episode_ids[]", 0) for i in episode_ids]
    if len(set(ids)) != len(ids) or not ids:
        raise ValueError(f"episode_ids must be distinct indices, at least one, got {ids!r}")
    return ids


def _selector_factory(
    selector: SelectorSource, num_envs: int
) -> tuple[HorizonSelector, Callable[[], HorizonSelector]]:
    """The first env's selector (built now: a bad name fails before any env is made) and a
    factory of the others' (one instance per env)."""
    if isinstance(selector, str):
        return make_selector(selector), lambda: make_selector(selector)
    if isinstance(selector, HorizonSelector):
        if num_envs > 1:
            raise ValueError(
                "selector must be a name or a factory when num_envs > 1 (one instance per env), "
                f"got the instance {selector!r}"
            )
        return selector, lambda: selector
    if callable(selector):
        return selector(), selector
    raise ValueError(f"selector must be a selector name, instance or factory, got {selector!r}")
