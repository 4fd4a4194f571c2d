"""Three contracts a record rests on, each pinned where a mutant of it passed every other fast
test: an episode's ``length`` under hold latency counts the held steps with the executed
ones; a sweep resumed while the method of a ``shuffled[of=M]`` control is partly done runs the
control only once M is complete, with M's full counts; and the seeding contract
(:mod:`geoaac_gym.seeding`): the seeds of different runs never overlap, and an episode's policy
noise is a stream of its own, apart from the env's.

They use public entry points only, on a stub env (a catalogue name with a counting env behind
it) and the tiny random-weight policy, plus one real MetaWorld episode.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.seeding import np_random
from tiny_policies import random_policy, saved_random_policy

from geoaac_gym.harness.evaluation import TIMING_FIELDS, evaluate
from geoaac_gym.harness.sweep import SweepSpec, run_sweep
from geoaac_gym.seeding import decision_rng, episode_seed, policy_rng

TASK = "metaworld/reach-v3"
#: The stub's episode limit: three decisions of fixed-4 under @delay-4 (4 held + 4 executed).
STUB_STEPS = 24

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class CountingEnv(gym.Env):
    """MetaWorld-shaped (obs 39, action 4), never successful; it counts its own ``step``
    calls per episode (by reset seed) and keeps the state of its ``np_random`` at reset."""

    observation_space = spaces.Box(-np.inf, np.inf, (39,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
    steps: dict[int, int] = {}
    reset_states: dict[int, dict[str, Any]] = {}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.seed = int(seed or 0)
        CountingEnv.steps[self.seed] = 0
        CountingEnv.reset_states[self.seed] = copy.deepcopy(self.np_random.bit_generator.state)
        self.obs = self.np_random.normal(size=39)
        return self.obs.copy(), {}

    def step(self, action):
        CountingEnv.steps[self.seed] += 1
        self.obs = 0.9 * self.obs
        self.obs[:4] += np.asarray(action, dtype=np.float64)
        return self.obs.copy(), float(np.sum(action)), False, False, {"success": False}


@pytest.fixture
def counting_env(monkeypatch: pytest.MonkeyPatch) -> str:
    """``TASK`` made as :class:`CountingEnv` (the catalogue name, another env behind it)."""
    CountingEnv.steps, CountingEnv.reset_states = {}, {}
    spec = gym.envs.registration.EnvSpec(
        TASK,
        entry_point=CountingEnv,
        max_episode_steps=STUB_STEPS,
        disable_env_checker=True,
        order_enforce=False,
    )
    monkeypatch.setitem(gym.registry, TASK, spec)
    return TASK


@pytest.fixture(scope="module")
def policy():
    return random_policy(TASK)


def strip(episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in e.items() if k not in TIMING_FIELDS} for e in episodes]


# --- an episode's length under hold latency ------------------------------------------------------


def test_the_length_under_hold_latency_counts_the_held_steps(policy, counting_env):
    result = evaluate(policy, f"{counting_env}@delay-4", "fixed-4", episodes=2, seed=3)
    for record in result.records:
        assert record.length == CountingEnv.steps[record.seed] == STUB_STEPS  # the env's count
        assert record.horizons == [4, 4, 4]  # each decision: 4 held steps, then 4 executed


def test_a_metaworld_episode_under_hold_latency_counts_held_and_executed_steps():
    from geoaac_gym.policies.pretrained import load

    result = evaluate(load("metaworld-mt10"), f"{TASK}@delay-4", "fixed-8", episodes=1, seed=1000)
    (record,) = result.records
    assert record.success  # ended by its success, before the limit: no decision was cut
    assert record.length == 4 * record.inferences + sum(record.horizons)


# --- resuming a sweep whose control waits on a partly done method -------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


def test_a_resumed_sweep_runs_a_control_only_once_its_method_is_complete(checkpoint, tmp_path):
    spec = SweepSpec(
        str(checkpoint), [TASK], ["geoaac", "shuffled[of=geoaac]"], episodes=4, seed=4,
        num_envs=2, max_episode_steps=40,
    )  # fmt: skip  # one argument per concern, as the other sweep tests
    whole = run_sweep(spec, tmp_path / "whole", block_size=2)

    seen: list[dict[str, Any]] = []

    def stop_after_two(episode: dict[str, Any]) -> None:
        seen.append(episode)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path / "resumed", block_size=2, progress=stop_after_two)
    assert [e["method"] for e in seen] == ["geoaac", "geoaac"]  # geoaac is 2/4 done
    resumed = run_sweep(spec, tmp_path / "resumed", block_size=2)
    assert strip(resumed) == strip(whole)  # the control drew from geoaac's 4 episodes


# --- the seeding contract --------------------------------------------------------------------------


def test_the_seeds_of_different_runs_never_overlap():
    runs = [0, 1, 2, 3, 7, 100, 999, 1000, 1001, 3000, 2**31 - 1]
    seeds = {(run, i): episode_seed(run, i) for run in runs for i in range(500)}
    assert len(set(seeds.values())) == len(seeds)


def test_the_policy_noise_is_a_stream_apart_from_the_envs(policy, counting_env, monkeypatch):
    first_seen: list[np.random.Generator] = []
    states: list[dict[str, Any]] = []
    predict_batch = policy.predict_batch

    def spy(obs: Any, *args: Any, rngs: Any = None, **kwargs: Any) -> Any:
        for generator in rngs:
            if not any(generator is g for g in first_seen):
                first_seen.append(generator)
                states.append(copy.deepcopy(generator.bit_generator.state))
        return predict_batch(obs, *args, rngs=rngs, **kwargs)

    monkeypatch.setattr(policy, "predict_batch", spy)
    result = evaluate(policy, counting_env, "fixed-8", episodes=3, seed=11, num_envs=1)
    assert [r.seed for r in result.records] == [episode_seed(11, i) for i in range(3)]
    assert len(states) == 3  # one noise generator per episode, in episode order
    for record, state in zip(result.records, states, strict=True):
        env_state = CountingEnv.reset_states[record.seed]
        assert env_state == np_random(record.seed)[0].bit_generator.state  # the env's stream
        assert state == policy_rng(record.seed).bit_generator.state  # the policy's
        assert state != env_state
        draws = policy_rng(record.seed).random(8)
        assert not np.array_equal(draws, np_random(record.seed)[0].random(8))
        assert not np.array_equal(draws, decision_rng(record.seed, 0).random(8))
