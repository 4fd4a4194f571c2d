"""Batched decisions (``select_batch``) equal one-by-one decisions (``select``) bit for bit.

GeoAAC, MS and SA decide for a whole batch in one vectorised pass; ``select`` is a batch of
one through the same code. These tests compare every horizon, every diagnostic (arrays
element by element, exactly) and MS's executed chunk, on hand cases (degenerate covariance,
H = 1, ties, run lengths, every layout kind) and on random batches (hypothesis), and check
``stateful``: the selectors that cannot decide for several envs at once say so.
"""

from __future__ import annotations

import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from geoaac_gym import ActionLayout, ChunkBatch
from geoaac_gym.selectors import Fixed, GeoAAC, HorizonSelector, MultiSample, SelfAttention
from geoaac_gym.selectors.self_attention import soft_pointer, soft_pointers

LAYOUTS = {
    "full": (ActionLayout(translation=(0, 1, 2), rotation=(3, 4, 5), gripper=6), 7),
    "bounded": (
        ActionLayout(
            translation=(0, 1, 2),
            rotation=(3, 4, 5),
            gripper=6,
            low=[-1.0, -1.0, -np.inf, -0.5, -0.5, -0.5, -1.0],
            high=[1.0, 2.0, np.inf, 0.5, 0.5, 0.5, 1.0],
        ),
        7,
    ),
    "translation": (ActionLayout(), 3),
    "gripper": (ActionLayout(translation=(0, 1, 2), gripper=3), 4),
    "one-dim": (ActionLayout(translation=(1,), rotation=(2, 3, 4)), 5),
    "scattered": (ActionLayout(translation=(0, 4), rotation=(5, 1, 3), gripper=2), 6),
    "gripper-only": (ActionLayout(translation=(), gripper=0), 1),
}


def assert_same(one, row):
    """The same decision: horizon, diagnostics (keys, types, values exactly), actions."""
    assert one.horizon == row.horizon
    assert one.diagnostics.keys() == row.diagnostics.keys()
    for key, value in one.diagnostics.items():
        other = row.diagnostics[key]
        assert type(value) is type(other), key
        np.testing.assert_array_equal(value, other, err_msg=key)
    if one.actions is None:
        assert row.actions is None
    else:
        np.testing.assert_array_equal(one.actions, row.actions)


def assert_batch_equals_loop(selector, batch, layout=None):
    batched = selector.select_batch(batch, layout)
    assert len(batched) == len(batch)
    for i, row in enumerate(batched):
        assert_same(selector.select(batch[i], layout), row)
    return batched


# --- MS ------------------------------------------------------------------------------------


def ms_batch(rng, batch, count, horizon, dim, spread=None):
    spread = np.linspace(0.05, 2.0, horizon)[:, None] if spread is None else spread
    samples = rng.normal(size=(batch, count, horizon, dim)) * spread
    return ChunkBatch(rng.normal(size=(batch, horizon, dim)) * 0.5, samples=samples)


@pytest.mark.parametrize("name", list(LAYOUTS))
@pytest.mark.parametrize("executed", ["first", "mean"])
def test_ms_batch_equals_loop_on_every_layout(name, executed):
    layout, dim = LAYOUTS[name]
    rng = np.random.default_rng(len(name))
    batch = ms_batch(rng, 5, 7, 16, dim)
    decisions = assert_batch_equals_loop(
        MultiSample(move_threshold=1.0, executed_sample=executed), batch, layout
    )
    if executed == "mean":
        assert all(d.actions is not None and "executed_sample" in d.diagnostics for d in decisions)
    else:
        assert all(d.actions is None for d in decisions)


def test_ms_batch_equals_loop_with_degenerate_covariances_and_ties():
    layout, dim = LAYOUTS["full"]
    rng = np.random.default_rng(11)
    samples = rng.normal(size=(4, 6, 12, dim))
    samples[0] = samples[0, :1]  # all samples equal: Σ = 0, entropy from the ridge alone
    samples[1, :, :6] = samples[1, :1, :6]  # degenerate for the first half of the chunk
    samples[2, :, :, :3] = 0.0  # no translational spread at all
    samples[3, 3:] = samples[3, :3]  # pairs of equal samples: ties for the mean's nearest
    batch = ChunkBatch(samples[:, 0], samples=samples)
    for executed in ("first", "mean"):
        decisions = assert_batch_equals_loop(MultiSample(executed_sample=executed), batch, layout)
        assert np.isfinite(decisions[0].diagnostics["entropy"]).all()


@pytest.mark.parametrize("horizon", [1, 2])
def test_ms_short_chunks(horizon):
    layout, dim = LAYOUTS["gripper"]
    batch = ms_batch(np.random.default_rng(horizon), 3, 4, horizon, dim)
    decisions = assert_batch_equals_loop(MultiSample(executed_sample="mean"), batch, layout)
    assert all(d.horizon <= horizon for d in decisions)
    if horizon == 1:
        assert all(d.diagnostics["k_ent"] == d.diagnostics["k_move"] == 1 for d in decisions)


def test_stateful_defaults_to_false():
    assert HorizonSelector.stateful is False
    for selector in (Fixed(4), GeoAAC(), GeoAAC(motion_bound=False), SelfAttention(),
                     MultiSample(executed_sample="backward")):  # fmt: skip  # a list of cases
        assert selector.stateful is False


# --- SA ------------------------------------------------------------------------------------


def attention_batch(rng, batch, horizon, sharpness=3.0, shift=2.0):
    centre = np.minimum(np.arange(horizon) + shift, horizon - 1)
    logits = rng.normal(size=(batch, horizon, horizon)) - sharpness * np.abs(
        np.arange(horizon)[None, :] - centre[:, None]
    )
    weights = np.exp(logits)
    return weights / weights.sum(axis=-1, keepdims=True)


@pytest.mark.parametrize("run_length", [1, 2, 3, 20])
@pytest.mark.parametrize("quantile", [0.0, 0.5, 0.9, 1.0])
def test_sa_batch_equals_loop(run_length, quantile):
    rng = np.random.default_rng(run_length)
    attention = attention_batch(rng, 6, 16)
    attention[1, :, :8] = 0.0  # rows with keys cut off
    attention[2, 5] = 0.0  # an all-zero row
    attention[3] = np.eye(16)[np.minimum(np.arange(16), 9)]  # one-hot rows that stop moving
    batch = ChunkBatch(np.zeros((6, 16, 3)), attention=attention)
    selector = SelfAttention(hold_threshold=0.3, run_length=run_length, entropy_quantile=quantile)
    assert_batch_equals_loop(selector, batch)


def test_sa_h1_and_h2():
    for horizon in (1, 2):
        attention = attention_batch(np.random.default_rng(horizon), 3, horizon)
        decisions = assert_batch_equals_loop(
            SelfAttention(), ChunkBatch(np.zeros((3, horizon, 3)), attention=attention)
        )
        if horizon == 1:
            assert all(d.horizon == 1 and "reason" in d.diagnostics for d in decisions)


def test_soft_pointers_are_soft_pointer_per_map():
    attention = attention_batch(np.random.default_rng(3), 5, 9)
    mu, stop = soft_pointers(attention, 0.4, 2, 0.8)
    for i in range(5):
        one_mu, one_stop = soft_pointer(attention[i], 0.4, 2, 0.8)
        np.testing.assert_array_equal(mu[i], one_mu)
        assert stop[i] == one_stop and type(one_stop) is int


# --- random batches ------------------------------------------------------------------------


@st.composite
def ms_inputs(draw):
    layout, dim = LAYOUTS[draw(st.sampled_from(sorted(LAYOUTS)))]
    batch, count, horizon = (
        draw(st.integers(1, 5)),
        draw(st.integers(2, 8)),
        draw(st.integers(1, 16)),
    )
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    samples = rng.normal(size=(batch, count, horizon, dim)) * rng.uniform(0.01, 3)
    if draw(st.booleans()):  # hypothesis-chosen values: repeats, zeros, round numbers
        values = st.sampled_from([0.0, 0.5, -0.5, 1.0, -1.0, 2.0])
        samples = draw(hnp.arrays(np.float64, samples.shape, elements=values))
    actions = rng.normal(size=(batch, horizon, dim))
    return ChunkBatch(actions, samples=samples), layout


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=ms_inputs(),
    threshold=st.floats(0, 5),
    executed=st.sampled_from(["first", "mean"]),
    weights=st.sampled_from([(1.0, 1.0, 1.0), (0.5, 2.0, 0.0)]),
)
def test_ms_batch_equals_loop_on_random_batches(data, threshold, executed, weights):
    batch, layout = data
    selector = MultiSample(move_threshold=threshold, executed_sample=executed, weights=weights)
    assert_batch_equals_loop(selector, batch, layout)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    batch=st.integers(1, 5),
    horizon=st.integers(1, 16),
    seed=st.integers(0, 2**32 - 1),
    hold=st.floats(-0.5, 2.0),
    run_length=st.integers(1, 5),
    quantile=st.floats(0.0, 1.0),
    sparse=st.booleans(),
)
def test_sa_batch_equals_loop_on_random_batches(
    batch, horizon, seed, hold, run_length, quantile, sparse
):
    rng = np.random.default_rng(seed)
    attention = attention_batch(rng, batch, horizon, rng.uniform(0, 5), rng.uniform(-2, 4))
    if sparse:
        attention = attention * (rng.uniform(size=attention.shape) < 0.5)
    selector = SelfAttention(hold_threshold=hold, run_length=run_length, entropy_quantile=quantile)
    assert_batch_equals_loop(
        selector, ChunkBatch(np.zeros((batch, horizon, 3)), attention=attention)
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    batch=st.integers(1, 12),
    steps=st.integers(1, 9),
    horizon=st.integers(1, 16),
    name=st.sampled_from(sorted(LAYOUTS)),
    seed=st.integers(0, 2**32 - 1),
    corrected=st.booleans(),
    per_row_times=st.booleans(),
)
def test_geoaac_batch_equals_loop_on_random_batches(
    batch, steps, horizon, name, seed, corrected, per_row_times
):
    # batches beyond a few traces take the envs-innermost route: the same bits
    layout, dim = LAYOUTS[name]
    rng = np.random.default_rng(seed)
    times = None
    if per_row_times:
        times = np.cumsum(rng.uniform(0.05, 1.0, (batch, steps)), axis=1)
    fields = ChunkBatch(
        rng.normal(size=(batch, horizon, dim)) * 0.3,
        velocities=rng.normal(size=(batch, steps, horizon, dim))
        * np.linspace(0.2, 2, horizon)[:, None],
        times=times,
    )
    assert_batch_equals_loop(GeoAAC(k_min=2, temporal_correction=corrected), fields, layout)
