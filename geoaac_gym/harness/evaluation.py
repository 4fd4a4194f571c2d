"""Seeded evaluation of a chunk policy with a horizon selector: :func:`evaluate`, and
:func:`rollout`, the one rollout loop under it (calibration and expert evaluation use it too).

The data path, in one place: ``obs -> policy.predict_batch -> ChunkBatch -> one
ChunkedExecutionWrapper.step per env (selector picks h, h sub-steps run) -> next obs``.
An observation is a state vector or, for a policy whose ``make_kwargs`` asks for cameras, a
dict ``{"agent_pos", "pixels"}``; the envs' observations are batched key by key
(:mod:`geoaac_gym.utils.observations`: images stay ``uint8``, states are float64).
In-process with several envs and a selector that keeps no per-episode state, the round's
horizons come from one ``selector.select_batch`` on the ChunkBatch (the vectorised path,
equal to ``select`` one by one) and each env runs its own with
``ChunkedExecutionWrapper.step_with_decision``: the same records, fewer selector calls.

Episode ``i`` of a run seeded ``seed`` resets its env with ``episode_seed(seed, i)`` and
draws the policy's noise from its own generator, ``policy_rng`` of that episode seed alone
(:mod:`geoaac_gym.seeding`), so an episode's record does not depend on which other episodes
ran beside it: ``num_envs=4`` gives the records of ``num_envs=1`` exactly (tested; the
reference policy's batched inference is bit-identical to one-by-one).

The envs are stepped in this process (``vector="none"``, the default) or by a Gymnasium
vector env: ``vector="sync"`` (:class:`gymnasium.vector.SyncVectorEnv`, the same work in
the same process) or ``vector="async"`` (:class:`gymnasium.vector.AsyncVectorEnv`: one
worker process per env, started with ``forkserver`` (``spawn`` where there is none), so
that the envs step in parallel while this process runs inference). All three give the same
records. A script that uses ``vector="async"`` needs the ``if __name__ == "__main__":``
guard, as for any spawned process, and the selector (or its factory) must pickle.
``video_dir`` records episodes as MP4 files (in-process only; needs moviepy;
:mod:`geoaac_gym.harness.video`).

What a decision executed is the wrapper's to say: the motion primitives of a record
(:mod:`geoaac_gym.harness.phases`) are labelled from ``info["executed_chunk"]``, the chunk
the wrapper ran (with ``ms[executed_sample=mean]`` not the prediction's ``actions``).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import multiprocessing
import time
from collections.abc import Callable, Iterable, Mapping, Sequence, Sized
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.harness import phases, video
from geoaac_gym.harness.stats import wilson_interval
from geoaac_gym.policies.base import check_policy
from geoaac_gym.seeding import episode_seed, policy_rng
from geoaac_gym.selectors import make_selector
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.tasks import TaskName
from geoaac_gym.types import ActionLayout
from geoaac_gym.utils.observations import (
    assign_rows,
    observation_row,
    select_rows,
    stack_observations,
    state_vector,
)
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

#: ``observer(episode, obs, info)``: called after every decision with the run's episode
#: index, the state (float64) the decision was made on (``agent_pos`` of a dict observation
#: with camera images) and the wrapper's info.
Observer = Callable[[int, np.ndarray, dict[str, Any]], None]


#: The fields of an :class:`EpisodeRecord` that are measured times, not functions of the
#: seeds: the only ones two runs of the same episode may disagree on.
TIMING_FIELDS = ("seconds", "policy_seconds")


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
    #: The selector's scalar diagnostics at every decision, e.g. GeoAAC's ``k50``,
    #: ``k_motion``, ``k_hat``; MS's ``k_ent``, ``k_move``; SA's ``N_f``, ``N_b`` (4 decimals).
    diagnostics: dict[str, list[float | int]] = dataclasses.field(default_factory=dict)
    #: The motion primitive at every decision (:mod:`geoaac_gym.harness.phases`); empty for tasks
    #: whose actions have no gripper or no translation (torque control).
    phases: list[str] = dataclasses.field(default_factory=list)
    #: Wall seconds of the policy's inference for this episode: each batched
    #: ``predict_batch`` call's time shared equally among the episodes in its batch.
    policy_seconds: float = 0.0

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
            "mean_return": _mean([r.episode_return for r in self.records]),
            "mean_length": steps / n if n else float("nan"),
            "mean_horizon": _mean(horizons),
            "median_horizon": float(np.median(horizons)) if horizons else float("nan"),
            "inferences_per_episode": _mean([r.inferences for r in self.records]),
            "env_steps_per_second": steps / seconds if seconds > 0 else float("nan"),
        }


def _mean(values: list[Any]) -> float:
    return float(np.mean(values)) if values else float("nan")


@dataclasses.dataclass
class _Slot:
    """One env's current episode (the env itself lives in the list or the vector env)."""

    env: Any = None
    recorder: Any = None  # the slot's RecordVideo (video_dir only)
    episode: int = -1
    seed: int = 0
    rng: np.random.Generator | None = None
    obs: Any = None
    total: float = 0.0
    length: int = 0
    success: bool = False
    horizons: list[int] = dataclasses.field(default_factory=list)
    diagnostics: dict[str, list[float | int]] = dataclasses.field(default_factory=dict)
    phases: list[str] = dataclasses.field(default_factory=list)
    start_gripper: float = 0.0  # the mean gripper command of the episode's first chunk
    started: float = 0.0
    policy_seconds: float = 0.0


@dataclasses.dataclass
class _Settings:
    """What :func:`rollout` was asked, besides the envs: shared by both stepping paths."""

    policy: Any
    task: str
    episodes: Iterable[int]
    seed: int
    reset_seeds: Callable[[int], int] | None
    stop_on_success: bool
    progress: Callable[[EpisodeRecord], None] | None
    observer: Observer | None
    layout: ActionLayout | None


class _Episodes:
    """What both stepping paths share: the episode queue, inference and the records."""

    def __init__(self, settings: _Settings, probe: HorizonSelector, delay_mode: str) -> None:
        self.settings, self.policy = settings, settings.policy
        #: ``@rtc-<d>``: each generation is guided towards the env's ``prefix``.
        self.guided = delay_mode == "rtc"
        if (
            self.guided
            and "prefixes" not in inspect.signature(self.policy.predict_batch).parameters
        ):
            raise ValueError(
                f"task {settings.task!r} runs real-time chunking (@rtc-<d>), but policy "
                f"{type(self.policy).__name__}.predict_batch takes no prefixes= (guided "
                "generation, geoaac_gym.policies.base); use @async-<d> for plain async execution"
            )
        self.layout = settings.layout if phases.has_primitives(settings.layout) else None
        self.queue = iter(settings.episodes)
        self.order: list[int] = []  # the episodes in the order the queue gave them
        self.records: dict[int, EpisodeRecord] = {}
        self.num_samples = max(1, int(probe.samples_per_decision))
        self.record_attention = "attention" in probe.required_fields
        self.attention_step = getattr(probe, "attention_step", 3)  # a selector's own option
        #: The fields the wrapper's Dict action space holds (what a vector env batches).
        self.fields = ("actions", *(f for f in probe.required_fields if f != "actions"))
        self.task_arg = settings.task if self.policy.tasks else None

    def next_episode(self, slot: _Slot) -> bool:
        """Give ``slot`` the next episode of the queue (``False`` when there is none).

        The caller resets the slot's env with ``slot.seed``."""
        slot.episode = next(self.queue, -1)
        if slot.episode < 0:
            return False
        self.order.append(slot.episode)
        reset_seeds = self.settings.reset_seeds
        if reset_seeds is None:
            slot.seed = episode_seed(self.settings.seed, slot.episode)
        else:
            slot.seed = int(reset_seeds(slot.episode))
        slot.rng = policy_rng(slot.seed)
        slot.total, slot.length, slot.success, slot.horizons = 0.0, 0, False, []
        slot.diagnostics, slot.phases, slot.start_gripper = {}, [], 0.0
        slot.started, slot.policy_seconds = time.perf_counter(), 0.0
        return True

    def predict(
        self, obs: Any, slots: Sequence[_Slot], prefixes: Sequence[Any] | None = None
    ) -> Any:
        """One batched inference for ``slots`` (their observations are the rows of ``obs``, an
        array or a dict of arrays: :mod:`geoaac_gym.utils.observations`); ``prefixes``: the
        envs' :attr:`~geoaac_gym.ChunkedExecutionWrapper.prefix` when guided (``@rtc``)."""
        guidance = {} if prefixes is None else {"prefixes": list(prefixes)}
        started = time.perf_counter()
        batch = self.policy.predict_batch(
            obs,
            tasks=self.task_arg,
            num_samples=self.num_samples,
            record_attention=self.record_attention,
            attention_step=self.attention_step,
            rngs=[s.rng for s in slots],
            **guidance,
        )
        share = (time.perf_counter() - started) / len(slots)
        for slot in slots:
            slot.policy_seconds += share
        return batch

    def add_step(
        self, slot: _Slot, obs: Any, reward: Any, terminated: bool, truncated: bool,
        info: dict[str, Any],
    ) -> bool:  # fmt: skip
        """Account one decision of ``slot``, made on ``obs``, whose step returned ``reward``,
        ``terminated``, ``truncated`` and ``info`` (one env's); ``True`` (and the record kept)
        if its episode ended."""
        if self.settings.observer is not None:
            self.settings.observer(slot.episode, state_vector(obs), info)
        executed = info.get("executed_chunk")  # the wrapper's word on what ran, never re-derived
        if self.layout is not None and executed is not None:
            if not slot.horizons:
                slot.start_gripper = phases.mean_gripper(executed, self.layout)
            slot.phases.append(phases.motion_primitive(executed, self.layout, slot.start_gripper))
        slot.total += float(reward)
        slot.length += int(info["env_steps"])
        slot.horizons.append(int(info["horizon"]))
        for key, value in _scalar_diagnostics(info.get("diagnostics")).items():
            slot.diagnostics.setdefault(key, []).append(value)
        slot.success = slot.success or bool(info.get("success", False))
        if not (terminated or truncated or (self.settings.stop_on_success and slot.success)):
            return False
        record = EpisodeRecord(
            episode=slot.episode,
            seed=slot.seed,
            success=slot.success,
            episode_return=slot.total,
            length=slot.length,
            inferences=len(slot.horizons),
            horizons=slot.horizons,
            seconds=time.perf_counter() - slot.started,
            diagnostics=slot.diagnostics,
            phases=slot.phases,
            policy_seconds=slot.policy_seconds,
        )
        self.records[slot.episode] = record
        if self.settings.progress is not None:
            self.settings.progress(record)
        return True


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
        selector: a name for :func:`~geoaac_gym.selectors.make_selector`, or a factory (a
            stateful selector needs one instance per env); an instance is used as is when
            ``num_envs == 1``. In-process with several envs, one instance decides each
            round's chunks with one ``select_batch`` unless the selector declares
            ``stateful = True`` (then each env's own instance decides in its ``step``):
            a selector that remembers anything between decisions must declare it. With
            ``vector="async"`` the selector (or factory) is pickled into the worker
            processes (with cloudpickle).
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
        vector: ``"none"`` (a list of envs stepped in this process), ``"sync"``
            (``SyncVectorEnv``) or ``"async"`` (``AsyncVectorEnv``, one worker process per
            env); the records are the same (see the module docstring).
        video_dir: record episodes here as ``<task>-<selector>-episode-<i>.mp4`` (``i`` the
            run's episode index), every control step a frame (MetaWorld's ``corner`` camera,
            ``MUJOCO_GL=egl``). In-process only (``vector="none"``); rendering costs far more
            than stepping, so keep ``num_envs`` small. Needs moviepy (``geoaac-gym[video]``).
            The records are those of a run without video.
        video_episodes: how many episodes to record: the first ``video_episodes`` of the run
            (of ``episode_ids`` if given); 0 records none.
    """
    ids = _episode_ids(episodes, episode_ids)
    check_int(num_envs, "num_envs", 1)
    check_int(seed, "seed", 0)
    if vector not in VECTOR_MODES:
        raise ValueError(f"vector must be one of {list(VECTOR_MODES)}, got {vector!r}")
    if video_dir is not None:
        if vector != "none":
            raise ValueError(
                f"video_dir records in-process envs only: use vector='none', not {vector!r}"
            )
        check_int(video_episodes, "video_episodes", 0)
        video.require_moviepy()
    return rollout(
        policy, task, selector, ids, seed=seed, num_envs=num_envs,
        stop_on_success=stop_on_success, max_episode_steps=max_episode_steps,
        progress=progress, vector=vector, video_dir=video_dir, video_episodes=video_episodes,
    )  # fmt: skip


def rollout(
    policy: Any,
    task: str,
    selector: str | HorizonSelector | Callable[[], HorizonSelector],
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
    """The rollout loop: the episodes ``episodes`` gives, as :func:`evaluate` (which checks
    the arguments and calls this) runs them. ``episodes``: distinct indices, drawn lazily (with
    one in-process env the next only after the previous episode ended, so a generator can
    decide from what ``observer`` saw whether to go on; a vector env needs a sized sequence).
    ``reset_seeds(i)`` replaces ``episode_seed(seed, i)`` as episode ``i``'s reset seed (its
    noise is still ``policy_rng`` of it). The records come in the order they were drawn."""
    check_policy(policy)
    make_kwargs = env_kwargs(policy, task, max_episode_steps=max_episode_steps)
    first, new_selector = _selector_factory(selector, num_envs)
    if video_dir is not None:
        episodes = list(episodes)
    num_slots = min(num_envs, len(episodes)) if isinstance(episodes, Sized) else num_envs
    settings = _Settings(
        policy, task, episodes, seed, reset_seeds, stop_on_success, progress, observer,
        make_kwargs["layout"],
    )  # fmt: skip
    if vector == "none":
        record = set(list(episodes)[:video_episodes]) if video_dir is not None else set()
        selectors = [first, *(new_selector() for _ in range(num_slots - 1))]
        run, label = _inprocess(settings, selectors, make_kwargs, video_dir, record)
    else:
        if not isinstance(episodes, Sized):
            raise ValueError(f"vector={vector!r} needs a sized sequence of episodes")
        # The first instance for the label and the fields; the envs build their own.
        latency = TaskName.parse(task).latency
        delay_mode = make_kwargs.get("delay_mode", "hold") if latency is None else latency.mode
        run, label = _Episodes(settings, first, delay_mode), first.label
        sub_selector = selector if isinstance(selector, str) else new_selector
        _run_vector(run, vector, task, sub_selector, make_kwargs, num_slots)
    return EvaluationResult(task=task, selector=label, records=[run.records[i] for i in run.order])


#: The :func:`geoaac_gym.make` arguments :func:`env_kwargs` decides (and ``selector``, which
#: :func:`evaluate` passes): a policy's ``make_kwargs`` may not set them.
OWN_MAKE_KWARGS = (
    "selector", "chunk_size", "layout", "denoising_steps", "max_episode_steps", "flat_obs",
)  # fmt: skip


def env_kwargs(policy: Any, task: str, *, max_episode_steps: int | None = None) -> dict[str, Any]:
    """The :func:`geoaac_gym.make` arguments of ``task``'s env for ``policy``: the chunk size,
    the task's action layout, the velocity trace's T where the policy says, the episode limit
    if given, ``flat_obs=True`` for dict-observation tasks (Fetch: policies see
    ``[observation, desired_goal]``, as trained), and the policy's own ``make_kwargs`` if it
    has that optional member: what its observations need, e.g. ``{"cameras": ("corner2",),
    "image_size": (224, 224)}`` for camera images (:mod:`geoaac_gym.policies.base`).

    Raises:
        ValueError: ``policy.make_kwargs`` is no mapping of argument names, or sets one of
            :data:`OWN_MAKE_KWARGS`.
    """
    from geoaac_gym.tasks import task_layout, task_spec

    kwargs: dict[str, Any] = {"chunk_size": policy.chunk_size, "layout": task_layout(task)}
    steps = policy.denoising_steps
    if steps is not None:  # the velocity trace's T: the wrapper checks (and batches) that shape
        kwargs["denoising_steps"] = steps
    if max_episode_steps is not None:
        kwargs["max_episode_steps"] = max_episode_steps
    if task_spec(task).dict_obs:
        kwargs["flat_obs"] = True
    return {**kwargs, **_policy_make_kwargs(policy)}


def _policy_make_kwargs(policy: Any) -> dict[str, Any]:
    """``policy.make_kwargs`` (optional: ``{}`` without it), checked."""
    extra = getattr(policy, "make_kwargs", None)  # an optional member of the protocol
    if extra is None:
        return {}
    if not isinstance(extra, Mapping) or not all(isinstance(k, str) for k in extra):
        raise ValueError(
            f"policy.make_kwargs must be a mapping of geoaac_gym.make argument names, e.g. "
            f"{{'cameras': ('corner2',)}}, got {extra!r}"
        )
    clash = sorted(set(extra) & set(OWN_MAKE_KWARGS))
    if clash:
        raise ValueError(
            f"policy.make_kwargs sets {clash}, which the evaluation decides itself "
            f"({', '.join(OWN_MAKE_KWARGS)}); make_kwargs is for what the policy's observations "
            "need (cameras, image_size, ...)"
        )
    return dict(extra)


def _episode_ids(episodes: int, episode_ids: Sequence[int] | None) -> list[int]:
    if episode_ids is None:
        return list(range(check_int(episodes, "episodes", 1)))
    ids = [check_int(i, "episode_ids[]", 0) for i in episode_ids]
    if len(set(ids)) != len(ids) or not ids:
        raise ValueError(f"episode_ids must be distinct indices, at least one, got {ids!r}")
    return ids


# --- in-process ------------------------------------------------------------------------------


def _make_env(task: str, selector: Any, make_kwargs: dict[str, Any]) -> Any:
    """One env: in this process, or a vector env's sub-env (in the worker with ``"async"``)."""
    from geoaac_gym.make import make

    if callable(selector) and not isinstance(selector, (str, HorizonSelector)):
        selector = selector()  # a factory: one instance per sub-env
    return make(task, selector=selector, **make_kwargs)


def _inprocess(
    settings: _Settings,
    selectors: list[HorizonSelector],
    make_kwargs: dict[str, Any],
    video_dir: str | Path | None,
    record: set[int],
) -> tuple[_Episodes, str]:
    """Build one env per selector (recorded ones with ``video_dir``) and run them: (run, label)."""
    task = settings.task
    kwargs = {**make_kwargs, **(video.render_kwargs(task) if video_dir is not None else {})}
    envs = [_make_env(task, selector, kwargs) for selector in selectors]
    probe = envs[0].selector
    run = _Episodes(settings, probe, envs[0].delay_mode)
    recorders = [None] * len(envs)
    if video_dir is not None:  # (closes the envs if it fails)
        envs, recorders = video.with_video(envs, task, probe.label, Path(video_dir))
    _run_inprocess(run, envs, recorders, record)
    return run, probe.label


def _run_inprocess(run: _Episodes, envs: list[Any], recorders: list[Any], record: set[int]) -> None:
    """Step ``envs`` (ChunkedExecutionWrappers) in this process until the queue is empty."""
    policy = run.policy
    slots = [_Slot(env=env, recorder=rec) for env, rec in zip(envs, recorders, strict=True)]

    def start(slot: _Slot) -> bool:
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
    """The selector that may decide a whole round with one ``select_batch``: ``envs[0]``'s,
    when there are several envs, it keeps no per-episode state (a stateful one must see its
    own env's chunks, through the env's ``step``), every env holds the same configuration
    (type and label; a factory could return different ones) and no env has flow times of its
    own (what its ``step`` would add to a prediction before ``select``); else ``None``. The
    envs are built from one task with the same arguments: one layout."""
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


def _decide_round(selector: HorizonSelector | None, batch: Any, envs: list[Any]) -> list[Any] | None:
    """One ``select_batch`` for the round's predictions, with the envs' own layout (bounds
    included) and decision steps, as each env's ``step`` would call ``select``: the same
    decisions, one call.

    ``None`` (each env decides in its ``step``) without a shared selector, or when a field
    of the batch does not have the shape the env's action space asks for: then the env's
    ``step`` raises its own error, which names the env's H, D and T."""
    if selector is None:
        return None
    env = envs[0]
    for name, space in env.action_space.items():
        value = getattr(batch, name, None)
        if value is None or np.shape(value)[1:] != space.shape:
            return None
    steps = [e.decision_step() for e in envs]
    return selector.select_batch(batch, env.layout, steps)


# --- gymnasium.vector ------------------------------------------------------------------------


def _start_method() -> str:
    # MuJoCo's EGL context and fork do not mix; forkserver forks from a clean server process.
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def _vector_env(mode: str, task: str, selector: Any, make_kwargs: dict[str, Any], n: int) -> Any:
    import gymnasium as gym

    fns = [functools.partial(_make_env, task, selector, make_kwargs) for _ in range(n)]
    disabled = gym.vector.AutoresetMode.DISABLED
    if mode == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=disabled)
    return gym.vector.AsyncVectorEnv(fns, context=_start_method(), autoreset_mode=disabled)


def _run_vector(
    run: _Episodes,
    mode: str,
    task: str,
    selector: Any,
    make_kwargs: dict[str, Any],
    num_slots: int,
) -> None:
    """Step a Sync/AsyncVectorEnv of ``num_slots`` sub-envs until the queue is empty.

    Autoreset is off: each sub-env is reset by hand (a masked ``reset``) with its next
    episode's seed, as in-process. A sub-env left without an episode is still stepped (a
    vector env steps them all) with a copy of an active row's chunk, and reset when its
    episode ends; its results are dropped and, its env and selector its own, change nothing.
    """
    vec = _vector_env(mode, task, selector, make_kwargs, num_slots)
    policy = run.policy
    slots = [_Slot() for _ in range(num_slots)]
    try:
        for slot in slots:  # num_slots <= episodes: every sub-env starts with one
            run.next_episode(slot)
        obs, _ = vec.reset(seed=[s.seed for s in slots])
        for slot in slots:  # the reset itself is part of the episode's time, as in-process
            slot.started = time.perf_counter()
        if num_slots == 1 and hasattr(policy, "reset"):
            policy.reset()
        active = list(range(num_slots))
        while active:
            rows = select_rows(obs, active)
            prefixes = None
            if run.guided:  # one call: with AsyncVectorEnv each get_attr is a round trip
                every = vec.get_attr("prefix")
                prefixes = [every[i] for i in active]
            batch = run.predict(rows, [slots[i] for i in active], prefixes)
            obs, rewards, terms, truncs, infos = vec.step(
                _batched_action(batch, active, num_slots, run.fields)
            )
            reset_mask = np.zeros(num_slots, dtype=np.bool_)
            seeds: list[int | None] = [None] * num_slots  # None: an idle env's draw is unused
            still = []
            for i in range(num_slots):
                if i not in active:  # idle: only keep it steppable
                    reset_mask[i] = bool(terms[i] or truncs[i])
                    continue
                info = _info_row(infos, i)
                row = observation_row(rows, active.index(i))
                if not run.add_step(
                    slots[i], row, rewards[i], bool(terms[i]), bool(truncs[i]), info
                ):
                    still.append(i)
                elif run.next_episode(slots[i]):
                    reset_mask[i], seeds[i] = True, slots[i].seed
                    still.append(i)
                else:  # no episode left for it: idle from now on
                    reset_mask[i] = bool(terms[i] or truncs[i])
            if reset_mask.any():
                fresh, _ = vec.reset(seed=seeds, options={"reset_mask": reset_mask})
                assign_rows(obs, reset_mask, fresh)
                now = time.perf_counter()
                for i in np.flatnonzero(reset_mask):
                    slots[i].started = now
                if num_slots == 1 and still and hasattr(policy, "reset"):
                    policy.reset()
            active = still
    finally:
        vec.close()


def _info_row(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Sub-env ``i``'s info from a vector env's batched ``infos`` (the ``_key`` masks left out;
    nested dicts, such as the diagnostics, row by row too)."""
    return {
        key: _info_row(value, i) if isinstance(value, dict) else value[i]
        for key, value in infos.items()
        if not key.startswith("_")
    }


def _batched_action(
    batch: Any, active: list[int], num_slots: int, fields: tuple[str, ...]
) -> dict[str, np.ndarray]:
    """The vector env's Dict action: ``fields`` of ``batch`` (rows of the ``active`` sub-envs)
    stacked to ``num_slots`` rows, an idle sub-env getting a copy of the first active row.

    The arrays stay float64, as in-process: casting to the spaces' float32 would round the
    velocity trace and could move a GeoAAC boundary, so the records would differ."""
    out = {}
    for name in fields:
        values = np.asarray(getattr(batch, name))
        if len(active) == num_slots:
            out[name] = values
            continue
        full = np.empty((num_slots, *values.shape[1:]), dtype=values.dtype)
        full[:] = values[0]
        full[active] = values
        out[name] = full
    return out


# --- what the policy says ---------------------------------------------------------------------


def _scalar_diagnostics(diagnostics: Any) -> dict[str, float | int]:
    """The scalar numbers of a decision's diagnostics (arrays such as the profile are left out)."""
    out: dict[str, float | int] = {}
    for key, value in (diagnostics or {}).items():
        if isinstance(value, (bool, np.bool_)) or np.ndim(value) != 0:
            continue
        if isinstance(value, (int, np.integer)):
            out[key] = int(value)
        elif isinstance(value, (float, np.floating)) and np.isfinite(value):
            out[key] = round(float(value), 4)
    return out


def _selector_factory(
    selector: Any, num_envs: int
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
