"""``geoaac_gym.harness.evaluation.evaluate``: seeded, batched == serial, records add up."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tiny_policies import random_policy

from geoaac_gym.harness.evaluation import TIMING_FIELDS, evaluate
from geoaac_gym.harness.stats import wilson_interval
from geoaac_gym.policies import FlowMatchingPolicy

TASK = "metaworld/reach-v3"


@pytest.fixture(scope="module")
def policy() -> FlowMatchingPolicy:
    """An untrained policy with random weights: it moves, so episodes differ by seed."""
    return random_policy(TASK)


def strip(records):
    return [
        {k: v for k, v in dataclasses.asdict(r).items() if k not in TIMING_FIELDS} for r in records
    ]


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


# --- gymnasium.vector ------------------------------------------------------------------------


@pytest.mark.parametrize("vector", ["sync", "async"])
@pytest.mark.parametrize("selector", ["fixed-4", "geoaac", "ms", "sa"])
def test_vector_envs_give_the_serial_records(policy, selector, vector):
    # 3 episodes on 2 sub-envs: the last round leaves one sub-env idle (truncated, reset and
    # stepped with a discarded chunk), which must change nothing.
    kwargs = dict(episodes=3, seed=7, max_episode_steps=24, stop_on_success=False)
    serial = evaluate(policy, TASK, selector, num_envs=1, **kwargs)
    vec = evaluate(policy, TASK, selector, num_envs=2, vector=vector, **kwargs)
    assert vec.selector == serial.selector
    assert strip(vec.records) == strip(serial.records)
    if selector == "ms":  # N samples really reached the selector through the Dict action
        assert len(set(h for r in serial.records for h in r.horizons)) > 1


@pytest.fixture(scope="module")
def bundled():
    from geoaac_gym.policies import load

    return load("metaworld-mt10")


@pytest.mark.parametrize("vector", ["sync", "async"])
def test_vector_envs_with_episodes_of_different_lengths(bundled, vector):
    # The trained policy succeeds after different numbers of steps, so sub-envs finish in
    # different rounds: masked resets while others run, and an idle sub-env that is not done.
    kwargs = dict(episodes=4, seed=11, max_episode_steps=60)
    serial = evaluate(bundled, TASK, "geoaac", num_envs=1, **kwargs)
    assert len({r.length for r in serial.records}) > 1
    vec = evaluate(bundled, TASK, "geoaac", num_envs=3, vector=vector, **kwargs)
    assert strip(vec.records) == strip(serial.records)
    part = evaluate(
        bundled, TASK, "geoaac", episode_ids=[3, 0], num_envs=2, vector=vector, **kwargs
    )
    assert strip(part.records) == [strip(serial.records)[3], strip(serial.records)[0]]


def test_vector_argument_errors(policy, tmp_path):
    with pytest.raises(ValueError, match=r"vector must be one of \['none', 'sync', 'async'\]"):
        evaluate(policy, TASK, vector="subproc")
    with pytest.raises(ValueError, match="in-process envs only"):
        evaluate(policy, TASK, vector="sync", video_dir=tmp_path)


# --- video -----------------------------------------------------------------------------------


def test_video_records_every_control_step(policy, tmp_path):
    pytest.importorskip("moviepy")
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    kwargs = dict(episodes=2, seed=3, max_episode_steps=10, stop_on_success=False)
    plain = evaluate(policy, TASK, "fixed-4", **kwargs)
    filmed = evaluate(policy, TASK, "fixed-4", video_dir=tmp_path, video_episodes=1, **kwargs)
    assert strip(filmed.records) == strip(plain.records)  # rendering changes nothing
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "metaworld-reach-v3-fixed-4-episode-0.mp4"
    ]
    frames, _ = imageio_ffmpeg.count_frames_and_secs(
        str(tmp_path / "metaworld-reach-v3-fixed-4-episode-0.mp4")
    )
    # reset + 10 control steps (not 3 decisions); the encoder may add a frame at the end.
    assert 11 <= frames <= 12


def test_video_without_moviepy_names_the_extra(policy, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "moviepy", None)  # import moviepy -> ImportError
    with pytest.raises(ImportError, match=r"pip install 'geoaac-gym\[video\]'"):
        evaluate(policy, TASK, video_dir=tmp_path)
    assert not any(tmp_path.iterdir())


# --- pinning the loop: seeds, noise, success, order ------------------------------------------


class _NoiseLog:
    """Records the first draw of each call's generator and moves like ``inner``: what an
    episode's noise stream is, checked against the pairing contract."""

    def __init__(self, inner):
        self.inner, self.draws = inner, []
        self.chunk_size, self.action_dim = inner.chunk_size, inner.action_dim
        self.tasks, self.denoising_steps = inner.tasks, inner.denoising_steps

    def predict_batch(self, obs, *, rngs, **kwargs):
        self.draws.append([float(_copy(r).random()) for r in rngs])  # leaves ``rngs`` as they are
        return self.inner.predict_batch(obs, rngs=rngs, **kwargs)


def _copy(rng: np.random.Generator) -> np.random.Generator:
    twin = np.random.Generator(type(rng.bit_generator)())
    twin.bit_generator.state = rng.bit_generator.state
    return twin


def test_episodes_use_the_pairing_contract_seeds_and_noise(policy):
    from geoaac_gym.seeding import episode_seed, policy_rng

    logged = _NoiseLog(policy)
    result = evaluate(logged, TASK, "fixed-8", episodes=3, seed=21, max_episode_steps=8)
    assert [r.seed for r in result.records] == [episode_seed(21, i) for i in range(3)]
    # One decision per episode: its first draw is that of policy_rng(reset seed), fresh.
    expected = [float(policy_rng(episode_seed(21, i)).random()) for i in range(3)]
    assert [d[0] for d in logged.draws] == expected


class _ReachThenLeave:
    """Steers the MetaWorld hand to the goal (obs[36:39]); once there, drives it away for
    good, so an episode succeeds at some step but not at its last one."""

    chunk_size, action_dim, tasks, denoising_steps = 4, 4, (), None

    def reset(self, seed=None):
        self.leaving = False

    def predict_batch(self, obs, *, rngs, **kwargs):
        from geoaac_gym.types import ChunkBatch

        (row,) = obs
        gap = row[36:39] - row[0:3]
        self.leaving = self.leaving or np.linalg.norm(gap) < 0.02
        move = np.array([0.0, 0.0, 1.0]) if self.leaving else np.clip(10 * gap, -1, 1)
        return ChunkBatch(np.tile(np.append(move, -1.0), (1, 4, 1)))


def test_success_is_any_step_and_stop_on_success_ends_the_episode():
    steps = 120
    kwargs = dict(episodes=1, seed=2, max_episode_steps=steps)
    stopped = evaluate(_ReachThenLeave(), TASK, "fixed-4", **kwargs).records[0]
    last = {}
    from geoaac_gym.harness.evaluation import rollout

    full = rollout(
        _ReachThenLeave(), TASK, "fixed-4", [0], seed=2, max_episode_steps=steps,
        stop_on_success=False, observer=lambda e, o, info: last.update(success=info["success"]),
    ).records[0]  # fmt: skip
    assert stopped.success and stopped.length < steps  # ended at the first success
    assert full.length == steps and full.inferences == steps // 4  # ran on to the limit
    assert full.success and not last["success"]  # successful at some step, not the last
    assert full.horizons[: stopped.inferences] == stopped.horizons


def test_records_come_in_episode_order_not_finish_order(bundled):
    # Different lengths on 2 in-process envs: episode 1 may finish before episode 0.
    ids, finished = [2, 0, 3, 1], []
    result = evaluate(
        bundled, TASK, "geoaac", episode_ids=ids, num_envs=2, seed=11, max_episode_steps=60,
        progress=lambda record: finished.append(record.episode),
    )  # fmt: skip
    assert sorted(finished) == sorted(ids) and finished != ids  # the case that tells them apart
    assert [r.episode for r in result.records] == ids
