"""In-process ``evaluate`` with several envs decides a round with one ``select_batch``.

The round's B predictions go to the selector at once and each env runs its decision with
``ChunkedExecutionWrapper.step_with_decision``; the records must be those of the one-by-one
path, on a real MuJoCo task, for the bundled selectors and for a user selector without a
vectorised path. The one-by-one reference with the very same predictions is
``vector="sync"`` with as many envs (the same rows in every round's batch, each sub-env
deciding in its own ``step``); ``num_envs=1`` is the reference too where the policy's rows
do not depend on their batch. A selector that keeps per-episode state (``stateful``) is
left to each env's ``step``. Which path ran is read off the wrapper: how often each of its
two step methods was called.
"""

from __future__ import annotations

import dataclasses
import itertools
from typing import Any

import numpy as np
import pytest
from tiny_policies import random_policy

from geoaac_gym import ChunkedExecutionWrapper, ChunkPrediction, Decision
from geoaac_gym.harness.evaluation import TIMING_FIELDS, evaluate
from geoaac_gym.policies import FlowMatchingPolicy
from geoaac_gym.selectors import Fixed, HorizonSelector

TASK = "metaworld/reach-v3"
#: Episodes of one length (no success stop), so that all envs are active in every round.
KWARGS = dict(episodes=3, seed=7, max_episode_steps=24, stop_on_success=False)


@pytest.fixture(scope="module")
def policy() -> FlowMatchingPolicy:
    return random_policy(TASK)


@pytest.fixture
def calls(monkeypatch) -> dict[str, int]:
    """How often ``step`` and ``step_with_decision`` of the wrapper were called."""
    counts = {"step": 0, "step_with_decision": 0}
    for name in counts:
        original = getattr(ChunkedExecutionWrapper, name)

        def counting(self, *args: Any, _original=original, _name=name, **kwargs: Any) -> Any:
            counts[_name] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(ChunkedExecutionWrapper, name, counting)
    return counts


def strip(records) -> list[dict[str, Any]]:
    return [
        {k: v for k, v in dataclasses.asdict(r).items() if k not in TIMING_FIELDS} for r in records
    ]


class ByMotion(HorizonSelector):
    """A user selector with no ``_select_batch`` (the base loops): the horizon follows how far
    the chunk's translation moves, so that it changes from decision to decision."""

    name = "by-motion"

    def _select(self, pred, layout, step):
        moves = np.abs(np.diff(pred.actions[:, list(layout.translation)], axis=0)).sum()
        return Decision(1 + int(7 * moves) % pred.horizon, {"moves": float(moves)})


class Countdown(HorizonSelector):
    """A stateful selector: its horizon depends on how many decisions it made this episode,
    so one instance shared by several envs would give other records."""

    name = "countdown"
    stateful = True

    def __init__(self) -> None:
        self.decisions = 0

    def reset(self, seed=None) -> None:
        self.decisions = 0

    def _select(self, pred, layout, step):
        self.decisions += 1
        return Decision(1 + self.decisions % 5, {"decisions": self.decisions})


SELECTORS = ["geoaac", "ms", "sa", ByMotion]


@pytest.mark.parametrize("selector", SELECTORS)
def test_one_select_batch_per_round_gives_the_one_by_one_records(policy, calls, selector):
    # The one-by-one reference with the same predictions (the same batches of 3 rows per
    # round): SyncVectorEnv, where every sub-env decides in its own step.
    alone = evaluate(policy, TASK, selector, num_envs=3, vector="sync", **KWARGS)
    assert calls["step_with_decision"] == 0  # (idle sub-envs are stepped too: more steps)
    calls["step"] = 0
    batched = evaluate(policy, TASK, selector, num_envs=3, **KWARGS)
    # The three episodes start side by side; a round is batched while two or more still run.
    decisions = [r.inferences for r in batched.records]
    second = sorted(decisions)[-2]
    assert calls == {
        "step": max(decisions) - second,
        "step_with_decision": sum(min(n, second) for n in decisions),
    }
    assert strip(batched.records) == strip(alone.records)  # horizons, diagnostics, returns
    horizons = [h for r in batched.records for h in r.horizons]
    assert len(set(horizons)) > 1  # the selector's choice moves: a wrong decision would show
    assert all(r.diagnostics for r in batched.records)


@pytest.mark.parametrize("selector", SELECTORS)
def test_batched_rounds_give_the_serial_records(policy, selector):
    """``num_envs=3`` (batched rounds) against ``num_envs=1`` (one decision per step): the
    records of any ``num_envs``, as long as the policy's rows do not depend on the batch."""
    serial = evaluate(policy, TASK, selector, num_envs=1, **KWARGS)
    batched = evaluate(policy, TASK, selector, num_envs=3, **KWARGS)
    assert strip(batched.records) == strip(serial.records)


def test_a_round_with_one_env_left_goes_through_step(policy, calls):
    # 4 episodes on 3 envs, 6 decisions each: 3 side by side, then the last one alone.
    result = evaluate(policy, TASK, "fixed-4", num_envs=3, **{**KWARGS, "episodes": 4})
    assert [r.inferences for r in result.records] == [6] * 4
    assert calls == {"step": 6, "step_with_decision": 18}


def test_a_selector_that_keeps_state_decides_in_each_env(policy, calls):
    # The reference: SyncVectorEnv, one selector instance per sub-env. One instance shared by
    # the three envs would count the decisions of all three: other horizons.
    alone = evaluate(policy, TASK, Countdown, num_envs=3, vector="sync", **KWARGS)
    calls["step"] = 0
    batched = evaluate(policy, TASK, Countdown, num_envs=3, **KWARGS)
    assert calls["step_with_decision"] == 0
    assert calls["step"] == sum(r.inferences for r in batched.records)
    assert strip(batched.records) == strip(alone.records)
    assert len({h for r in batched.records for h in r.horizons}) > 1


def test_ms_backward_batches_with_each_envs_tail(policy, calls):
    # Each env's step carries its own previous tail: one select_batch per round gives the
    # records of one selector per sub-env.
    selector = "ms[executed_sample=backward]"
    alone = evaluate(policy, TASK, selector, num_envs=3, vector="sync", **KWARGS)
    batched = evaluate(policy, TASK, selector, num_envs=3, **KWARGS)
    assert calls["step_with_decision"] > 0
    assert strip(batched.records) == strip(alone.records)
    assert len({d for r in batched.records for d in r.diagnostics["executed_sample"]}) > 1


def test_an_old_style_selector_still_runs_with_a_deprecation_warning():
    with pytest.warns(DeprecationWarning, match="keeps_state is deprecated"):

        class Old(HorizonSelector):
            name = "old"
            keeps_state = True

            def reset(self):
                pass

            def _select(self, pred, layout):
                return Decision(2)

    assert Old.stateful and Old().select(ChunkPrediction(np.zeros((4, 3)))).horizon == 2


def test_selectors_of_different_configurations_each_decide(policy, calls):
    # A factory may hand each env another configuration: no shared select_batch then.
    cycle = itertools.cycle([Fixed(4), Fixed(8)])
    result = evaluate(policy, TASK, lambda: next(cycle), num_envs=2, **{**KWARGS, "episodes": 2})
    assert calls["step_with_decision"] == 0
    assert [set(r.horizons) for r in result.records] == [{4}, {8}]


class DropsADim:
    """Forwards to a policy but predicts one action dim too few (a policy for another task)."""

    def __init__(self, policy: FlowMatchingPolicy) -> None:
        self._policy = policy

    def predict_batch(self, *args: Any, **kwargs: Any) -> Any:
        batch = self._policy.predict_batch(*args, **kwargs)
        cut = {
            name: value[..., :-1]
            for name in ("actions", "velocities", "samples", "noise")
            if (value := getattr(batch, name)) is not None
        }
        return dataclasses.replace(batch, **cut)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)


def test_a_batch_of_the_wrong_shape_gets_the_wrappers_error(policy, calls):
    # The selector would fail first, on its layout (gripper index 3 of 3 dims); the env's
    # step names what the env expects.
    message = r"this env's actions have D=4 dims \(chunk_size=16\): actions must have shape"
    with pytest.raises(ValueError, match=message):
        evaluate(DropsADim(policy), TASK, "geoaac", num_envs=2, **KWARGS)
