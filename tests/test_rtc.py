"""Real-time chunking: the mask and weight, guided sampling in the reference policy, the
``rtc`` delay mode of the wrapper and the ``@rtc-<d>`` suffix."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoaac_gym import ChunkedExecutionWrapper, make
from geoaac_gym.guidance import RTCOptions, guidance_weight, prefix_weights
from geoaac_gym.harness.evaluation import TIMING_FIELDS
from geoaac_gym.policies import load
from geoaac_gym.policies.adapters import reintegrate
from geoaac_gym.tasks import split_latency, split_name
from geoaac_gym.types import ActionPrefix

# --- the mask and the weight, by hand ------------------------------------------------------


def test_prefix_weights_by_hand():
    # committed d = 2, overlap L = 6, H = 8: c_i = (6 - i) / 5 for i = 2..5
    c = np.array([0.8, 0.6, 0.4, 0.2])
    exp = c * (np.exp(c) - 1) / (math.e - 1)
    np.testing.assert_allclose(prefix_weights(2, 6, 8), [1, 1, *exp, 0, 0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(prefix_weights(2, 6, 8, "linear"), [1, 1, *c, 0, 0], atol=1e-15)
    assert prefix_weights(2, 6, 8, "ones").tolist() == [1, 1, 1, 1, 1, 1, 0, 0]
    assert prefix_weights(2, 6, 8, "zeros").tolist() == [1, 1, 0, 0, 0, 0, 0, 0]
    assert prefix_weights(0, 0, 3).tolist() == [0, 0, 0]
    assert prefix_weights(3, 3, 4).tolist() == [1, 1, 1, 0]


def test_guidance_weight_by_hand():
    assert guidance_weight(0.0, 5.0) == 5.0  # infinite, clipped
    # tau = 0.5: (0.5 / 0.5) * (0.25 + 0.25) / 0.25 = 2
    assert guidance_weight(0.5, 5.0) == pytest.approx(2.0, abs=1e-15)
    # tau = 0.75: (0.25 / 0.75) * (0.5625 + 0.0625) / 0.0625 = 10/3, clipped by 3
    assert guidance_weight(0.75, 3.0) == 3.0
    assert guidance_weight(0.75, 5.0) == pytest.approx(10 / 3, abs=1e-14)
    assert guidance_weight(0.3, 0.0) == 0.0


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: prefix_weights(3, 2, 8), r"committed must be <= overlap = 2, got 3"),
        (lambda: prefix_weights(1, 9, 8), r"overlap must be <= horizon = 8, got 9"),
        (lambda: prefix_weights(1, 2, 8, "cosine"), r"schedule must be one of .*'cosine'"),
        (lambda: guidance_weight(1.0, 5.0), r"tau must be in \[0, 1\), got 1.0"),
        (lambda: RTCOptions(max_guidance_weight=-1.0), r"max_guidance_weight"),
        (lambda: RTCOptions(jacobian="exact"), r"jacobian must be one of .*'exact'"),
        (lambda: ActionPrefix(np.zeros((3, 2)), committed=4), r"committed must be an integer"),
        (lambda: ActionPrefix(np.full((3, 2), np.nan), committed=1), r"prefix actions"),
    ],
)
def test_bad_arguments_are_named(call, message):
    with pytest.raises(ValueError, match=message):
        call()


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 32).flatmap(
        lambda h: st.tuples(st.just(h), st.integers(0, h)).flatmap(
            lambda hl: st.tuples(st.just(hl[0]), st.just(hl[1]), st.integers(0, hl[1]))
        )
    ),
    st.sampled_from(["exp", "linear", "ones", "zeros"]),
)
def test_prefix_weights_invariants(sizes, schedule):
    horizon, overlap, committed = sizes
    w = prefix_weights(committed, overlap, horizon, schedule)
    assert w.shape == (horizon,)
    assert (w[:committed] == 1).all() and (w[overlap:] == 0).all()
    assert ((w >= 0) & (w <= 1)).all()
    assert (np.diff(w) <= 0).all()  # never rises: later actions are trusted less


@given(st.floats(0.0, 0.999), st.floats(0.0, 50.0))
def test_guidance_weight_is_clipped_and_finite(tau, beta):
    w = guidance_weight(tau, beta)
    assert 0.0 <= w <= beta and math.isfinite(w)


# --- the guided velocity on a linear field, by hand ----------------------------------------


@pytest.mark.parametrize("network", [True, False])
def test_guided_velocity_on_a_linear_field_by_hand(network):
    import torch

    from geoaac_gym.policies.flow_guidance import Guide, guided_velocity

    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3))  # v(x) = x @ a per action row: dÂ/dx = I + (1 - tau) a^T per row
    x, target = rng.normal(size=(1, 4, 3)), rng.normal(size=(1, 4, 3))
    mask = np.array([1.0, 1.0, 0.5, 0.0])[None, :, None]
    tau, beta = 0.25, 5.0

    def velocity(z):
        return z @ torch.from_numpy(a), None

    guide = Guide(torch.from_numpy(target), torch.from_numpy(mask), beta, network)
    v, _ = guided_velocity(velocity, torch.from_numpy(x), tau, guide)
    plain = x @ a
    error = (target - (x + (1 - tau) * plain)) * mask
    correction = error + (1 - tau) * error @ a.T if network else error  # e^T (I + (1-tau) A)
    weight = min(beta, (1 - tau) / tau * (tau**2 + (1 - tau) ** 2) / (1 - tau) ** 2)
    np.testing.assert_allclose(v.numpy(), plain + weight * correction, rtol=0, atol=1e-12)


# --- guided sampling in the reference policy ------------------------------------------------


@pytest.fixture(scope="module")
def mt10():
    return load("metaworld-mt10")


def _case(policy, rows=6):
    """Observations, and prefixes taken from the policy's own chunks for other noise (what a
    previous chunk of a nearby state looks like): its tail from index 5, 4 of them committed."""
    obs = 0.1 * np.random.default_rng(0).normal(size=(rows, policy.config.obs_dim))
    other = policy.predict_batch(obs, tasks=policy.tasks[0], rngs=range(100, 100 + rows))
    return obs, [ActionPrefix(other.actions[i, 5:], committed=4) for i in range(rows)]


@pytest.mark.parametrize("sampler", ["fast", "reference"])
def test_zero_guidance_weight_is_plain_sampling_bit_for_bit(mt10, sampler):
    mt10.sampler, mt10.rtc = sampler, RTCOptions(max_guidance_weight=0.0)
    obs, prefixes = _case(mt10)
    try:
        plain = mt10.predict_batch(obs, tasks=mt10.tasks[0], rngs=range(6), record_attention=True)
        zero = mt10.predict_batch(
            obs, tasks=mt10.tasks[0], rngs=range(6), record_attention=True, prefixes=prefixes
        )
    finally:
        mt10.sampler, mt10.rtc = "fast", RTCOptions()
    for field in ("actions", "velocities", "attention", "noise"):
        assert np.array_equal(getattr(plain, field), getattr(zero, field)), field


@pytest.mark.parametrize(
    ("sampler", "jacobian"), [("fast", "network"), ("reference", "network"), ("fast", "identity")]
)
def test_guidance_pulls_the_committed_actions_as_the_weight_grows(mt10, sampler, jacobian):
    obs, prefixes = _case(mt10)
    errors = []
    mt10.sampler = sampler
    try:
        for beta in (0.0, 1.0, 2.0, 5.0, 10.0):
            mt10.rtc = RTCOptions(max_guidance_weight=beta, jacobian=jacobian)
            guided = mt10.predict_batch(obs, tasks=mt10.tasks[0], rngs=range(6), prefixes=prefixes)
            errors.append(
                np.mean(
                    [
                        np.abs(guided.actions[i, :4] - p.actions[:4]).mean()
                        for i, p in enumerate(prefixes)
                    ]
                )
            )
            # the recorded trace is the guided velocity: it integrates to the chunk
            np.testing.assert_allclose(reintegrate(guided), guided.actions, rtol=0, atol=1e-9)
    finally:
        mt10.sampler, mt10.rtc = "fast", RTCOptions()
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 0.4 * errors[0], errors


def test_guided_batch_equals_rows_one_by_one_and_is_seeded(mt10):
    obs, prefixes = _case(mt10)
    mixed = [prefixes[0], None, prefixes[2], None, prefixes[4], prefixes[5]]
    task = mt10.tasks[0]
    batch = mt10.predict_batch(obs, tasks=task, rngs=range(6), prefixes=mixed, num_samples=3)
    again = mt10.predict_batch(obs, tasks=task, rngs=range(6), prefixes=mixed, num_samples=3)
    plain = mt10.predict_batch(obs, tasks=task, rngs=range(6), num_samples=3)
    for i, prefix in enumerate(mixed):
        row = mt10.predict(obs[i], task=task, rng=i, prefix=prefix, num_samples=3)
        assert np.array_equal(row.samples, batch.samples[i])
        assert np.array_equal(row.velocities, batch.velocities[i])
        assert np.array_equal(again.samples[i], batch.samples[i])
        if prefix is None:  # a row without a prefix is not touched by the others' guidance
            assert np.array_equal(plain.samples[i], batch.samples[i])
        else:
            assert not np.array_equal(plain.samples[i], batch.samples[i])


def test_prefix_shape_is_checked(mt10):
    obs = np.zeros(mt10.config.obs_dim)
    with pytest.raises(
        ValueError, match=r"prefixes\[0\] must have at most H = 16 actions of D = 4"
    ):
        mt10.predict(obs, task=mt10.tasks[0], prefix=ActionPrefix(np.zeros((4, 3)), 2))
    with pytest.raises(ValueError, match=r"prefixes must be a sequence of 1 ActionPrefix"):
        mt10.predict_batch(obs[None], tasks=mt10.tasks[0], prefixes=[None, None])


# --- the wrapper and the suffix --------------------------------------------------------------


def _run(mode, chunks, delay=2):
    env = ChunkedExecutionWrapper(
        gym.make("Reacher-v5"), "fixed-4", chunk_size=8, inference_delay=delay, delay_mode=mode
    )
    env.reset(seed=0)
    out, prefixes = [], []
    for chunk in chunks:
        obs, reward, terminated, truncated, info = env.step({"actions": chunk})
        out.append((obs, reward, info["executed"], info["horizon"]))
        prefixes.append(env.prefix)
    return env, out, prefixes


def test_rtc_mode_runs_the_async_timeline_and_offers_the_tail():
    chunks = list(np.random.default_rng(0).uniform(-2, 2, size=(4, 8, 2)))
    _, async_steps, async_prefixes = _run("async", chunks)
    env, rtc_steps, prefixes = _run("rtc", chunks)
    for (o1, r1, e1, h1), (o2, r2, e2, h2) in zip(async_steps, rtc_steps, strict=True):
        assert np.array_equal(o1, o2) and r1 == r2 and e1 == e2 and h1 == h2
    assert all(p is None for p in async_prefixes)
    for chunk, prefix in zip(chunks, prefixes, strict=True):  # horizon 4: tail = chunk[4:]
        assert prefix.committed == 2
        # clipped to the bounds and cast to the action space's float32: what would run
        np.testing.assert_array_equal(prefix.actions, np.clip(chunk[4:], -1, 1).astype(np.float32))
    env.reset(seed=1)
    assert env.prefix is None


def test_rtc_suffix_parses_like_async():
    assert split_latency(split_name("metaworld/push-v3@rtc-4")[1])[1] == {
        "inference_delay": 4,
        "delay_mode": "rtc",
    }
    env = make("mujoco/Reacher-v5@rtc-3", selector="fixed-8", chunk_size=16)
    assert (env.inference_delay, env.delay_mode) == (3, "rtc")
    env = make("mujoco/Reacher-v5", selector="fixed-8", latency_ms=50.0, delay_mode="rtc")
    assert env.delay_mode == "rtc" and env.inference_delay >= 1
    with pytest.raises(ValueError, match=r"invalid latency suffix 'rtc-x'.*'rtc-<d>'"):
        make("mujoco/Reacher-v5@rtc-x")


# --- evaluation under @rtc-<d> -----------------------------------------------------------------


@pytest.mark.parametrize("vector", ["none", "sync"])
def test_rtc_evaluation_guides_and_zero_weight_is_async(mt10, vector):
    from geoaac_gym.harness.evaluation import evaluate

    def run(task, beta):
        mt10.rtc = RTCOptions(max_guidance_weight=beta)
        try:
            result = evaluate(
                mt10, f"metaworld/push-v3@{task}", "fixed-6", episodes=2, seed=3,
                max_episode_steps=60, num_envs=2, vector=vector,
            )  # fmt: skip
        finally:
            mt10.rtc = RTCOptions()
        return [r.to_dict() for r in result.records]

    plain, zero = run("async-4", 5.0), run("rtc-4", 0.0)
    guided, again = run("rtc-4", 5.0), run("rtc-4", 5.0)
    for records in (plain, zero, guided, again):
        for record in records:
            for field in TIMING_FIELDS:  # the only fields that are not functions of the seeds
                record.pop(field)
    assert zero == plain  # weight 0: plain async, bit for bit
    assert guided == again  # seeded and reproducible
    assert [r["episode_return"] for r in guided] != [r["episode_return"] for r in plain]


def test_rtc_needs_a_policy_that_takes_prefixes():
    from geoaac_gym.harness.evaluation import evaluate

    class NoGuidance:
        chunk_size, action_dim, tasks, denoising_steps = 16, 4, (), 8

        def predict_batch(self, obs, **kwargs):  # no prefixes=
            raise AssertionError("not reached")

    with pytest.raises(ValueError, match=r"@rtc-<d>.*NoGuidance.predict_batch takes no prefixes="):
        evaluate(NoGuidance(), "metaworld/push-v3@rtc-4", "fixed-6", episodes=1)
