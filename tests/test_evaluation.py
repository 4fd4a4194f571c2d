"""``geoaac_gym.evaluation.evaluate``: seeded, batched == serial, records add up."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from geoaac_gym.evaluation import evaluate, wilson_interval
from geoaac_gym.policies import FlowMatchingPolicy, FlowPolicyConfig
from geoaac_gym.policies.modeling_flow import FlowActionHead

TASK = "metaworld/reach-v3"


@pytest.fixture(scope="module")
def policy() -> FlowMatchingPolicy:
    """An untrained policy with random weights: it moves, so episodes differ by seed."""
    torch.manual_seed(0)
    model = FlowActionHead(
        FlowPolicyConfig(
            obs_dim=39,
            action_dim=4,
            tasks=(TASK,),
            d_model=16,
            num_layers=1,
            num_heads=2,
            obs_hidden=16,
        )
    )
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    return FlowMatchingPolicy(model)


def strip(records):
    return [{k: v for k, v in dataclasses.asdict(r).items() if k != "seconds"} for r in records]


def test_wilson_interval_known_values():
    # Reference values: Wilson (1927) score interval, z = 1.96 (e.g. statsmodels proportion_confint).
    np.testing.assert_allclose(wilson_interval(8, 10), (0.4901625, 0.9433178), atol=1e-6)
    np.testing.assert_allclose(wilson_interval(0, 10), (0.0, 0.2775328), atol=1e-6)
    np.testing.assert_allclose(wilson_interval(10, 10), (0.7224672, 1.0), atol=1e-6)
    np.testing.assert_allclose(wilson_interval(25, 50), (0.3664, 0.6336), atol=1e-4)


@pytest.mark.parametrize("selector", ["fixed-4", "geoaac", "ms", "sa"])
def test_batched_envs_give_the_serial_records(policy, selector):
    kwargs = dict(episodes=3, seed=7, max_episode_steps=24, stop_on_success=False)
    serial = evaluate(policy, TASK, selector, num_envs=1, **kwargs)
    batched = evaluate(policy, TASK, selector, num_envs=2, **kwargs)
    assert strip(serial.records) == strip(batched.records)
    for record in serial.records:
        # Every chunk runs whole except the last, which the time limit may cut.
        assert record.length == 24 and sum(record.horizons[:-1]) < 24 <= sum(record.horizons)
        assert record.inferences == len(record.horizons)
    assert len({r.episode_return for r in serial.records}) == 3  # the seeds give different episodes


def test_records_are_reproducible_and_seeded(policy):
    a = evaluate(policy, TASK, "fixed-8", episodes=2, seed=3, max_episode_steps=16)
    b = evaluate(policy, TASK, "fixed-8", episodes=2, seed=3, max_episode_steps=16)
    c = evaluate(policy, TASK, "fixed-8", episodes=2, seed=4, max_episode_steps=16)
    assert strip(a.records) == strip(b.records) != strip(c.records)
    summary = a.summary()
    assert summary["episodes"] == 2 and summary["mean_horizon"] == 8.0
    assert summary["inferences_per_episode"] == 2.0


def test_bad_arguments(policy):
    with pytest.raises(ValueError, match="episodes must be an integer >= 1, got 0"):
        evaluate(policy, TASK, episodes=0)
    with pytest.raises(ValueError, match="unknown selector"):
        evaluate(policy, TASK, "fixed-x")
    from geoaac_gym.selectors import Fixed

    with pytest.raises(ValueError, match="one instance per env"):
        evaluate(policy, TASK, Fixed(4), num_envs=2)


def test_episode_ids_run_exactly_those_episodes(policy):
    kwargs = dict(seed=5, max_episode_steps=16, stop_on_success=False)
    whole = evaluate(policy, TASK, "fixed-4", episodes=4, **kwargs)
    part = evaluate(policy, TASK, "fixed-4", episode_ids=[3, 1], num_envs=2, **kwargs)
    assert [r.episode for r in part.records] == [3, 1]
    assert strip(part.records) == [strip(whole.records)[3], strip(whole.records)[1]]
    with pytest.raises(ValueError, match="episode_ids must be distinct"):
        evaluate(policy, TASK, episode_ids=[1, 1])
