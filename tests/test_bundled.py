"""The bundled checkpoints: they ship with the package, load, and solve an easy task."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geoaac_gym.envs.registry import make_env, suite_tasks
from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.policies import available, load
from geoaac_gym.policies.pretrained import BUNDLED_DIR

MT10 = ["metaworld-mt10", "metaworld-mt10-multimodal"]
BUNDLED = [*MT10, "fetch"]
#: The Fetch tasks with a scripted expert (FetchSlide has none).
FETCH = ("robotics/FetchReach-v4", "robotics/FetchPush-v4", "robotics/FetchPickAndPlace-v4")


def test_the_bundled_policies_are_there_and_small():
    assert set(BUNDLED) <= set(available())
    total = sum(p.stat().st_size for p in Path(BUNDLED_DIR).rglob("*") if p.is_file())
    assert total <= 20 * 2**20, f"bundled checkpoints take {total / 2**20:.1f} MB > 20 MB"
    for name in BUNDLED:
        card = (BUNDLED_DIR / name / "README.md").read_text()
        assert "geoaac-gym train" in card and "geoaac-gym collect" in card, name
        size = sum(p.stat().st_size for p in (BUNDLED_DIR / name).iterdir() if p.is_file())
        assert size <= 3 * 2**20, f"{name} takes {size / 2**20:.1f} MB > 3 MB"


def test_every_study_regime_has_its_policy_bundled():
    from geoaac_gym.harness.study import import_config

    config = import_config(
        Path(__file__).resolve().parents[1] / "experiments" / "study" / "config.py"
    )
    assert {r.policy for r in config.REGIMES.values()} <= set(available())


@pytest.mark.parametrize("name", MT10)
def test_the_mt10_policies_load_and_predict(name):
    policy = load(name)
    assert policy.tasks == suite_tasks("metaworld-mt10")
    assert (policy.chunk_size, policy.config.denoising_steps, policy.action_dim) == (16, 8, 4)
    env = make_env("metaworld/push-v3")
    obs, _ = env.reset(seed=0)
    env.close()
    pred = policy.predict(
        obs, task="metaworld/push-v3", num_samples=3, record_attention=True, rng=0
    )
    assert pred.actions.shape == (16, 4) and pred.velocities.shape == (8, 16, 4)
    assert np.abs(pred.actions).max() < 3.0  # in (about) the [-1, 1] action box


def test_the_mt10_policy_solves_reach_in_a_short_seeded_rollout():
    policy = load("metaworld-mt10")
    result = evaluate(policy, "metaworld/reach-v3", "fixed-8", episodes=4, seed=1000, num_envs=4)
    assert sum(r.success for r in result.records) >= 3, result.summary()
    assert all(r.length < 500 for r in result.records if r.success)


def test_the_fetch_policy_loads_and_predicts_on_both_observation_sizes():
    policy = load("fetch")
    assert policy.tasks == FETCH
    assert (policy.chunk_size, policy.config.denoising_steps, policy.action_dim) == (16, 8, 4)
    # FetchReach's flat observation has 13 entries, Push's and PickAndPlace's 28: zero-padded.
    assert policy.config.obs_dim == 28 and policy.config.pad_obs
    for task, size in zip(FETCH, (13, 28, 28), strict=True):
        env = make_env(task, flat_obs=True)
        obs, _ = env.reset(seed=0)
        env.close()
        assert obs.shape == (size,)
        pred = policy.predict(obs, task=task, num_samples=3, record_attention=True, rng=0)
        assert pred.actions.shape == (16, 4) and pred.velocities.shape == (8, 16, 4)
        assert np.abs(pred.actions).max() < 3.0, task


def test_the_fetch_policy_solves_reach_in_a_short_seeded_rollout():
    result = evaluate(load("fetch"), FETCH[0], "geoaac", episodes=4, seed=1000, num_envs=4)
    assert sum(r.success for r in result.records) >= 3, result.summary()


@pytest.mark.slow
@pytest.mark.parametrize("task", ["metaworld/drawer-close-v3", "metaworld/button-press-topdown-v3"])
def test_the_mt10_policy_solves_more_tasks(task):
    result = evaluate(load("metaworld-mt10"), task, "fixed-8", episodes=10, seed=1000, num_envs=10)
    assert result.success_rate >= 0.7, result.summary()


@pytest.mark.slow
@pytest.mark.parametrize("task", FETCH[1:])
def test_the_fetch_policy_solves_push_and_pick_and_place(task):
    result = evaluate(load("fetch"), task, "fixed-8", episodes=10, seed=1000, num_envs=10)
    assert result.success_rate >= 0.7, result.summary()
