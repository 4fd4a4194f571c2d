"""What both stepping paths of :func:`geoaac_gym.harness.evaluation.rollout` share: the
episode queue, the seeds, the batched inference and the records (:class:`EpisodeBook`).

An env's current episode is a :class:`Slot`: :meth:`EpisodeBook.next_episode` gives it an
episode (reset seed and noise generator), :meth:`EpisodeBook.predict` runs one batched
inference for the active slots and :meth:`EpisodeBook.add_step` accounts a decision.
"""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, SupportsFloat

import numpy as np

from geoaac_gym.harness import phases
from geoaac_gym.harness.episode_records import EpisodeRecord
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.seeding import episode_seed, policy_rng
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.types import ActionLayout, ChunkBatch
from geoaac_gym.utils.observations import state_vector

__all__ = ["EpisodeBook", "Observer", "RolloutSettings", "Slot"]

#: ``observer(episode, obs, info)``: called after every decision with the run's episode
#: index, the state (float64) the decision was made on (``agent_pos`` of a dict observation
#: with camera images) and the wrapper's info.
Observer = Callable[[int, np.ndarray, dict[str, Any]], None]


@dataclasses.dataclass
class Slot:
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

    @property
    def generator(self) -> np.random.Generator:
        """The episode's noise generator (:meth:`EpisodeBook.next_episode` sets it)."""
        if self.rng is None:
            raise RuntimeError("a slot has no noise generator before its first episode")
        return self.rng


@dataclasses.dataclass
class RolloutSettings:
    """What :func:`~geoaac_gym.harness.evaluation.rollout` was asked, besides the envs."""

    policy: ChunkPolicy
    task: str
    episodes: Iterable[int]
    seed: int
    reset_seeds: Callable[[int], int] | None
    stop_on_success: bool
    progress: Callable[[EpisodeRecord], None] | None
    observer: Observer | None
    layout: ActionLayout | None


class EpisodeBook:
    """The episode queue, inference and the records of one rollout.

    Args:
        settings: what the rollout was asked.
        probe: the first env's selector (what each decision needs of the policy: samples,
            attention; the fields of the wrapper's action space).
        delay_mode: the envs' ``delay_mode`` (``"rtc"``: each generation is guided).
    """

    def __init__(self, settings: RolloutSettings, probe: HorizonSelector, delay_mode: str) -> None:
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

    def next_episode(self, slot: Slot) -> bool:
        """Give ``slot`` the next episode of the queue (``False`` when there is none); the
        caller resets the slot's env with ``slot.seed``."""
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
        self, obs: Any, slots: Sequence[Slot], prefixes: Sequence[Any] | None = None
    ) -> ChunkBatch:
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
            rngs=[s.generator for s in slots],
            **guidance,
        )
        share = (time.perf_counter() - started) / len(slots)
        for slot in slots:
            slot.policy_seconds += share
        return batch

    def add_step(
        self,
        slot: Slot,
        obs: Any,
        reward: SupportsFloat,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> bool:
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


def _scalar_diagnostics(diagnostics: Mapping[str, Any] | None) -> dict[str, float | int]:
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
