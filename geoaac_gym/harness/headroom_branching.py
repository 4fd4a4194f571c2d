"""Counterfactual branching of one task's episodes: the env-level half of
:mod:`geoaac_gym.harness.headroom`.

A :class:`TaskBrancher` holds one :class:`~geoaac_gym.ChunkedExecutionWrapper` of a task, run by
the base rule, and the policy call of :func:`~geoaac_gym.harness.evaluation.evaluate` (the same
:class:`~geoaac_gym.harness.episode_bookkeeping.EpisodeBook` inference: one env, the episode's
own noise generator). :meth:`TaskBrancher.count` runs an episode with the base rule alone;
:meth:`TaskBrancher.branch_episode` replays it and, at each chosen decision, saves the state
(:func:`geoaac_gym.snapshot`, the noise generator with it), runs every candidate horizon on the
decision's prediction and continues with the base rule, ``K`` times, then restores the state
and goes on with the base rule as before.

Continuation ``k`` of a decision draws its policy noise from :func:`continuation_rng` of
(episode seed, decision, k) alone: the same noise whatever the candidate (common random
numbers), and a continuation of the base's own horizon is exactly the run of the base rule from
that state with that noise.

>>> picks = branch_points("metaworld/reach-v3", 7, count=10, decisions=3)
>>> picks == branch_points("metaworld/reach-v3", 7, count=10, decisions=3)
True
>>> set(picks) <= set(branch_points("metaworld/reach-v3", 7, count=10, decisions=4))
True
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import time
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from geoaac_gym.harness.env_factory import env_kwargs, make_env
from geoaac_gym.harness.episode_bookkeeping import EpisodeBook, RolloutSettings, Slot
from geoaac_gym.harness.headroom_features import decision_features
from geoaac_gym.planner import clamp_horizon
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.seeding import policy_rng
from geoaac_gym.snapshot import Snapshot, restore, snapshot
from geoaac_gym.types import ChunkPrediction, Decision
from geoaac_gym.utils.observations import stack_observations

__all__ = [
    "BRANCH_TAG",
    "CONTINUATION_TAG",
    "Branches",
    "EpisodeRun",
    "TaskBrancher",
    "branch_points",
    "continuation_rng",
]

#: SeedSequence tag of the choice of an episode's branch points.
BRANCH_TAG = 0xB4A2C4
#: SeedSequence tag of the continuations' policy noise.
CONTINUATION_TAG = 0xC0271

#: The attention step SA reads by default (its features use it).
_SA_STEP = 3


def branch_points(task: str, reset_seed: int, count: int, decisions: int) -> tuple[int, ...]:
    """The decisions (indices, ascending) branched at in ``task``'s episode of ``count``
    decisions reset with ``reset_seed``: the first ``decisions`` of a random permutation of
    ``range(count)`` seeded by the task's name and the reset seed, so each decision is equally
    likely, the tasks of a suite (whose episodes share their reset seeds) draw apart, and asking
    for more keeps these."""
    name = int.from_bytes(hashlib.sha256(task.encode()).digest()[:8], "little")
    rng = np.random.default_rng(np.random.SeedSequence([int(reset_seed), name, BRANCH_TAG]))
    return tuple(sorted(int(i) for i in rng.permutation(int(count))[: int(decisions)]))


def continuation_rng(reset_seed: int, decision: int, k: int) -> np.random.Generator:
    """The policy-noise generator of continuation ``k`` from decision ``decision`` of the
    episode reset with ``reset_seed``: the same for every candidate horizon."""
    sequence = np.random.SeedSequence([int(reset_seed), int(decision), int(k), CONTINUATION_TAG])
    return np.random.default_rng(sequence)


@dataclasses.dataclass(frozen=True)
class EpisodeRun:
    """An episode run with the base rule: its decisions, success and control steps."""

    decisions: int
    success: bool
    env_steps: int


@dataclasses.dataclass(frozen=True)
class Branches:
    """What branching at one decision found.

    ``outcomes[c][k]``: continuation k's success after candidate c; ``horizons[c]``: the
    horizon candidate c ran (clamped under async latency); ``base_outcomes``, ``base_horizon``:
    the same for the base rule's own decision; ``runs``: the continuations run (a horizon that
    two candidates share, or that the base chose, runs once); ``env_steps``: their control steps.
    """

    decision: int
    env_step: int
    horizons: tuple[int, ...]
    outcomes: tuple[tuple[bool, ...], ...]
    base_horizon: int
    base_outcomes: tuple[bool, ...]
    features: dict[str, Any]
    runs: int
    env_steps: int
    seconds: float


class TaskBrancher:
    """One task's env run by the base rule, and branching on its episodes (see the module).

    Args:
        policy: the chunk policy; it must keep no state between calls that a snapshot would
            miss (the reference policy keeps none).
        task: the task name (latency suffix included).
        base: the base rule, a selector name.
        num_samples: N of the MS features (0: none).
        max_episode_steps: the episode limit; ``None``: the task's.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        task: str,
        base: str,
        num_samples: int,
        max_episode_steps: int | None = None,
    ) -> None:
        kwargs = env_kwargs(policy, task, max_episode_steps=max_episode_steps)
        self.policy, self.num_samples = policy, int(num_samples)
        self.env = make_env(task, base, kwargs)
        settings = RolloutSettings(
            policy=policy,
            task=task,
            episodes=(),
            seed=0,
            reset_seeds=None,
            stop_on_success=True,
            progress=None,
            observer=None,
            layout=kwargs["layout"],
        )
        self.book = EpisodeBook(settings, self.env.selector, self.env.delay_mode)
        self.slot = Slot()
        self.attention = True  # whether the feature call asks for attention maps

    def close(self) -> None:
        self.env.close()

    # --- the base rule -------------------------------------------------------------------------

    def predict(self, obs: Any, rng: np.random.Generator) -> ChunkPrediction:
        """The policy's prediction on ``obs`` with noise from ``rng``, as the evaluation calls it."""
        self.slot.rng = rng
        prefixes = [self.env.prefix] if self.book.guided else None
        return self.book.predict(stack_observations([obs]), [self.slot], prefixes)[0]

    def reset(self, reset_seed: int) -> Any:
        """Start the episode reset with ``reset_seed``; its first observation."""
        reset = getattr(self.policy, "reset", None)
        if reset is not None:
            reset()
        obs, _ = self.env.reset(seed=int(reset_seed))
        return obs

    def run_base(self, obs: Any, rng: np.random.Generator) -> EpisodeRun:
        """Run the base rule from ``obs`` until the episode ends or succeeds."""
        decisions = steps = 0
        while True:
            obs, _, terminated, truncated, info = self.env.step(self.predict(obs, rng))
            decisions, steps = decisions + 1, steps + int(info["env_steps"])
            if info.get("success"):
                return EpisodeRun(decisions, True, steps)
            if terminated or truncated:
                return EpisodeRun(decisions, False, steps)

    def count(self, reset_seed: int) -> EpisodeRun:
        """The episode reset with ``reset_seed``, run by the base rule with its own noise."""
        return self.run_base(self.reset(reset_seed), policy_rng(reset_seed))

    # --- branching -----------------------------------------------------------------------------

    def branch_episode(
        self,
        reset_seed: int,
        decisions: Sequence[int],
        candidates: Sequence[int],
        continuations: int,
    ) -> Iterator[Branches]:
        """Replay the episode reset with ``reset_seed`` with the base rule and branch at each of
        ``decisions`` (ascending indices), yielding one :class:`Branches` per decision as it is
        done. Raises ``RuntimeError`` if the replay ends before a decision (a policy or env that
        does not repeat itself)."""
        wanted = sorted(set(decisions))
        rng = policy_rng(reset_seed)
        obs, index, first_chunk = self.reset(reset_seed), 0, None
        while wanted:
            here = index == wanted[0]
            before = copy.deepcopy(rng) if here else rng  # the noise the prediction starts from
            pred = self.predict(obs, rng)
            first_chunk = pred.actions if first_chunk is None else first_chunk
            if here:
                wanted.pop(0)
                extra = self._feature_prediction(obs, before)
                features = decision_features(self.env, pred, extra, first_chunk)
                yield self._branch(
                    reset_seed, index, pred, rng, candidates, continuations, features
                )
            obs, _, terminated, truncated, info = self.env.step(pred)
            index += 1
            if wanted and (terminated or truncated or info.get("success")):
                raise RuntimeError(
                    f"the replay of the episode reset with {reset_seed} ended after {index} "
                    f"decisions, before decision {wanted[0]}: the policy or env does not repeat "
                    "an episode exactly"
                )

    def _branch(
        self,
        reset_seed: int,
        decision: int,
        pred: ChunkPrediction,
        rng: np.random.Generator,
        candidates: Sequence[int],
        continuations: int,
        features: dict[str, Any],
    ) -> Branches:
        """Branch at this decision (``pred`` drawn from ``rng``); the env and ``rng`` are left
        as they were."""
        env, started = self.env, time.perf_counter()
        step = env.decision_step()
        snap = snapshot(env, rngs=(rng,))
        counter = [0, 0]  # continuations run, their control steps
        try:

            def run(chosen: Decision | None) -> tuple[tuple[bool, ...], int]:
                results = [
                    self._continuation(snap, reset_seed, decision, k, pred, chosen, counter)
                    for k in range(continuations)
                ]
                return tuple(ok for ok, _ in results), results[0][1]

            horizons = tuple(self._clamped(h) for h in candidates)
            found = {h: run(Decision(h))[0] for h in dict.fromkeys(horizons)}
            own = None if env.selector.stateful else env.selector.select(pred, env.layout, step)
            if own is not None and own.actions is None and self._clamped(own.horizon) in found:
                base_horizon = self._clamped(own.horizon)
                base_outcomes = found[base_horizon]
            else:  # the base's own step: its decision, its state, its actions
                base_outcomes, base_horizon = run(None)
        finally:
            restore(env, snap)
        return Branches(
            decision=decision,
            env_step=step.env_steps,
            horizons=horizons,
            outcomes=tuple(found[h] for h in horizons),
            base_horizon=base_horizon,
            base_outcomes=base_outcomes,
            features=features,
            runs=counter[0],
            env_steps=counter[1],
            seconds=time.perf_counter() - started,
        )

    def _clamped(self, horizon: int) -> int:
        """The horizon a step of ``horizon`` runs in this env (async latency clamps it)."""
        env = self.env
        return clamp_horizon(
            horizon, size=env.chunk_size, delay=env.inference_delay, mode=env.delay_mode
        )

    def _continuation(
        self,
        snap: Snapshot,
        reset_seed: int,
        decision: int,
        k: int,
        pred: ChunkPrediction,
        chosen: Decision | None,
        counter: list[int],
    ) -> tuple[bool, int]:
        """From the snapshot: run ``pred`` with ``chosen`` (``None``: the base's own step), then
        the base rule with continuation ``k``'s noise; (success, the horizon the step ran)."""
        env = self.env
        restore(env, snap)
        step = env.step(pred) if chosen is None else env.step_with_decision(pred, chosen)
        obs, _, terminated, truncated, info = step
        counter[0] += 1
        counter[1] += int(info["env_steps"])
        if info.get("success") or terminated or truncated:
            return bool(info.get("success")), int(info["horizon"])
        rest = self.run_base(obs, continuation_rng(reset_seed, decision, k))
        counter[1] += rest.env_steps
        return rest.success, int(info["horizon"])

    def _feature_prediction(self, obs: Any, rng: np.random.Generator) -> ChunkPrediction | None:
        """The features' own generation on ``obs`` from the noise state ``rng`` (a copy: the
        episode's noise is not touched): N samples for MS (the first is the executed chunk's
        noise) and SA's attention map when the policy records one; ``None`` when neither is
        wanted or possible."""
        samples = self.num_samples
        if samples < 2 and not self.attention:
            return None
        guidance = {"prefixes": [self.env.prefix]} if self.book.guided else {}
        call = {
            "tasks": self.book.task_arg,
            "num_samples": max(samples, 1),
            "attention_step": _SA_STEP,
            **guidance,
        }
        obs_batch = stack_observations([obs])
        if self.attention:
            try:
                return self.policy.predict_batch(
                    obs_batch, record_attention=True, rngs=[copy.deepcopy(rng)], **call
                )[0]
            except ValueError:  # a policy that records no attention: MS features alone
                self.attention = False
        if samples < 2:
            return None
        return self.policy.predict_batch(obs_batch, record_attention=False, rngs=[rng], **call)[0]
