"""Properties of the rules on random inputs (hypothesis), and agreement with tests/reference.py.

Shapes are kept small (T <= 5, H <= 8, N <= 4) so that the naive reference stays fast.
Comparisons that two correct implementations can only meet up to rounding are made with a
tolerance; discrete outcomes (k50, k_motion, horizon) must be identical, except where the
reference reports that a threshold sits within floating-point noise (``fragile``).
"""

from __future__ import annotations

import math

import hypothesis.extra.numpy as hnp
import numpy as np
import reference as ref  # tests/reference.py, on sys.path through conftest.py
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from geoaac_gym import ActionLayout, ChunkBatch, ChunkPrediction, geometry
from geoaac_gym.selectors import Fixed, GeoAAC, MultiSample, SelfAttention
from geoaac_gym.selectors.self_attention import soft_pointer

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FULL = ActionLayout(translation=(0, 1, 2), rotation=(3, 4, 5), gripper=6)  # D = 7
LAYOUTS = st.sampled_from(
    [
        (FULL, 7),
        (ActionLayout(), 3),
        (ActionLayout(translation=(0, 1, 2), gripper=3), 4),
        (ActionLayout(translation=(1,), rotation=(2, 3, 4)), 5),
        (ActionLayout(translation=(), gripper=0), 1),
        (ActionLayout(translation=(0, 1), low=[-1.0, -np.inf], high=[1.0, 2.0]), 2),
    ]
)
# Within ±10, and either 0 or at least 1e-100 in magnitude: squares of |x| < ~1e-154 fall into
# float64's subnormal range, where every norm (ours and the reference's) loses relative
# precision, so comparisons there would test rounding of underflow, not the equations.
values = st.one_of(st.just(0.0), st.floats(1e-100, 10), st.floats(-10, -1e-100))


def arrays(shape, elements=values):
    return hnp.arrays(np.float64, shape, elements=elements)


@st.composite
def monotone_times(draw, steps):
    """None (default t/T), or τ with positive steps, ascending or descending."""
    if draw(st.booleans()):
        return None
    steps_ = draw(arrays((steps,), st.floats(1e-3, 1.0)))
    times = np.cumsum(steps_) - steps_[0] + draw(st.floats(-1, 1))
    return -times if draw(st.booleans()) else times


@st.composite
def predictions(draw, horizon=None, dim=None, steps=None, samples=None):
    """Every field of a ChunkPrediction with hypothesis-chosen values (within ±10)."""
    layout, d = draw(LAYOUTS) if dim is None else (None, dim)
    h = draw(st.integers(1, 8)) if horizon is None else horizon
    t = draw(st.integers(1, 5)) if steps is None else steps
    n = draw(st.integers(2, 4)) if samples is None else samples
    fields = {
        "actions": draw(arrays((h, d))),
        "velocities": draw(arrays((t, h, d))),
        "times": draw(monotone_times(t)),
        "samples": draw(arrays((n, h, d))),
        "attention": draw(arrays((h, h), st.floats(0, 1))),
    }
    seed = draw(st.none() | st.integers(0, 2**32 - 1))
    if seed is not None:
        # Generic floats as well: hypothesis favours round values, whose sums are exact in
        # any order and so hide differences in rounding.
        rng = np.random.default_rng(seed)
        for name in ("actions", "velocities", "samples"):
            fields[name] = rng.normal(size=fields[name].shape) * rng.uniform(0.1, 3)
        fields["attention"] = rng.uniform(size=(h, h)) ** 3
    return fields, layout


def selectors():
    return st.one_of(
        st.integers(1, 20).map(Fixed),
        st.builds(
            GeoAAC,
            k_min=st.integers(1, 10),
            alpha=st.floats(1e-3, 100),
            temporal_correction=st.booleans(),
            motion_bound=st.booleans(),
        ),
        st.builds(
            MultiSample,
            move_threshold=st.floats(0, 10),
            executed_sample=st.sampled_from(["first", "mean"]),  # backward: stateful, own tests
        ),
        st.builds(
            SelfAttention,
            hold_threshold=st.floats(-1, 2),
            run_length=st.integers(1, 10),
            entropy_quantile=st.floats(0, 1),
        ),
    )


# --- range ---------------------------------------------------------------------------------


@FAST
@given(data=predictions(), selector=selectors())
def test_horizon_within_1_and_H(data, selector):
    fields, layout = data
    decision = selector.select(ChunkPrediction(**fields), layout)
    assert type(decision.horizon) is int
    assert 1 <= decision.horizon <= fields["actions"].shape[0]


# --- GeoAAC invariances --------------------------------------------------------------------


@st.composite
def continuous_traces(draw, max_h=8):
    """A trace from a continuous distribution (no accidental ties), with some structure:
    later actions varying more across steps, actions frozen over t (no variation), zero actions."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    steps, horizon = draw(st.integers(2, 5)), draw(st.integers(1, max_h))
    ramp = np.linspace(1.0, draw(st.floats(0.2, 5.0)), horizon)[None, :, None]
    v = rng.normal(size=(1, horizon, 3)) + ramp * rng.normal(size=(steps, horizon, 3))
    frozen = draw(st.lists(st.integers(0, horizon - 1), max_size=2))
    v[:, frozen] = v[:1, frozen]
    zero = draw(st.lists(st.integers(1, max(horizon - 1, 1)), max_size=2))
    v[:, [z for z in zero if z < horizon]] = 0.0
    actions = draw(st.floats(0.0, 0.5)) * rng.normal(size=(horizon, 7))
    return actions, v


def _scale_safe(v, weights, c):
    """Whether c·v must give the same k50 as v, from a bound on what ε can do (see below).

    Ũ_k(c·v) = c·N_k / (c·S_k + ε) with N_k = T·Σ w b (exactly c-homogeneous: b scales with
    c, the ε next to |Δτ| does not involve v) and S_k = Σ_t ‖v^(t)_{1:k}‖. So
    Ũ_k(c·v) / Ũ_k(v) = 1 + δ_k with |δ_k| <= |c - 1|·ε / (c·S_k) — at most 1e-5 / S_k for c in
    [1e-3, 1e3] — plus rounding (~1e-15). Each r_k then moves by at most 2δ(1 + |r_k|), F by
    at most 4δ(1 + H/Σe), and k_hat by that over the F step it interpolates in. k50 is a step
    function of k_hat: it can only change if k_hat is that close to a half-integer, or if
    some r_k is within 2δ(1 + |r_k|) of 0 (then ε can create or remove evidence). The
    scale invariance of the spec ("unchanged up to ε") holds exactly outside these bands,
    and the test assumes inputs outside them (a few per cent of the traces drawn are inside).
    A single positive e_k is safe even at k_hat = k - 1/2: F is then 0, ..., 0, 1, ..., 1
    whatever c is, and k_hat stays exactly on the half-integer (which rounds up).
    """
    norms = geometry.prefix_velocity_norms(v).sum(axis=-2)
    positive = norms[norms > 0]
    if positive.size == 0:
        return True  # all-zero trace: Ũ = 0 for every c
    delta = abs(c - 1) * geometry.EPS / (c * positive.min()) + 1e-13
    profile = geometry.prefix_geometry(v, weights=weights)
    r = geometry.relative_growth(profile)
    e = np.maximum(r, 0)
    total = e.sum()
    # an exactly zero r comes from a zero action (S_k = S_{k-1}, N_k = N_{k-1}): stays zero
    near_zero = (r != 0) & (np.abs(r) <= 4 * delta * (1 + np.abs(r)))
    if total == 0 or near_zero.any():
        return not near_zero.any()
    if np.count_nonzero(e) == 1:
        return True  # F jumps 0 -> 1 in one step: k_hat = k - 1/2 exactly, for every c
    _, k_hat, cdf = geometry.boundary(profile)
    k = int(np.argmax(cdf >= 0.5))  # 0-based; cdf[0] = 0, so k >= 1
    step = cdf[k] - cdf[k - 1]
    dF = 4 * delta * (1 + len(profile) / total)
    # no F near 0.5 (a flat F there makes k_hat jump a whole step), k_hat off the half-integers
    return bool(np.all(np.abs(cdf - 0.5) > dF)) and abs(k_hat % 1 - 0.5) > dF / step + 1e-12


@settings(max_examples=100, deadline=None)
@given(trace=continuous_traces(), log_c=st.floats(-3, 3), corrected=st.booleans())
def test_geoaac_scale_invariance(trace, log_c, corrected):
    actions, v = trace
    c = 10.0**log_c
    weights = geometry.temporal_weights(len(v)) if corrected else None
    assume(_scale_safe(v, weights, c))
    selector = GeoAAC(temporal_correction=corrected, motion_bound=False)
    base = selector.select(ChunkPrediction(actions[:, :3], velocities=v))
    scaled = selector.select(ChunkPrediction(actions[:, :3], velocities=c * v))
    assert scaled.diagnostics["k50"] == base.diagnostics["k50"]
    assert scaled.horizon == base.horizon
    np.testing.assert_allclose(
        scaled.diagnostics["profile"], base.diagnostics["profile"], rtol=2e-5, atol=1e-300
    )
    # with the motion bound: the actions are not scaled, so M and k_motion are unchanged too
    full = GeoAAC(temporal_correction=corrected)
    assert (
        full.select(ChunkPrediction(actions[:, :3], velocities=c * v)).horizon
        == full.select(ChunkPrediction(actions[:, :3], velocities=v)).horizon
    )


@settings(max_examples=100, deadline=None)
@given(trace=continuous_traces(), log_c=st.floats(0, 300), corrected=st.booleans())
def test_geoaac_scale_invariance_up_to_1e300(trace, log_c, corrected):
    # Scaling up only shrinks ε's share (Ũ(c·v) = N / (S + ε/c)): the horizon is v's,
    # outside the ε-bands _scale_safe rules out, for every c up to 1e300 — squares of
    # velocities beyond ~1e154 overflow float64, so the trace must be scaled before squaring.
    actions, v = trace
    c = 10.0**log_c
    weights = geometry.temporal_weights(len(v)) if corrected else None
    assume(_scale_safe(v, weights, c))
    selector = GeoAAC(temporal_correction=corrected)
    base = selector.select(ChunkPrediction(actions[:, :3], velocities=v))
    with np.errstate(over="ignore", invalid="ignore"):  # the first pass's overflow, recovered
        scaled = selector.select(ChunkPrediction(actions[:, :3], velocities=c * v))
    assert scaled.horizon == base.horizon
    assert scaled.diagnostics["k50"] == base.diagnostics["k50"]
    np.testing.assert_allclose(
        scaled.diagnostics["profile"], base.diagnostics["profile"], rtol=2e-5, atol=1e-300
    )


@settings(max_examples=100, deadline=None)
@given(trace=continuous_traces(), log_c=st.floats(-300, 300), corrected=st.booleans())
def test_geoaac_profile_is_the_equation_at_any_scale(trace, log_c, corrected):
    # Below scale 1 the ε of Eq. 5 takes over, as the equation says (not a numerical
    # error): at every c in 1e-300..1e300 the profile of c·v is N(v) / (S(v) + ε/c), with N and
    # S computed at scale 1, within rounding: nothing overflows, underflows or turns to NaN.
    _, v = trace
    c = 10.0**log_c
    weights = geometry.temporal_weights(len(v)) if corrected else None
    w = np.ones(len(v) - 1) if weights is None else weights
    numerator = len(v) * (w[:, None] * geometry.local_variation(v)).sum(axis=0)
    denominator = geometry.prefix_velocity_norms(v).sum(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        profile = geometry.prefix_geometry(c * v, weights=weights)
    expected = numerator / (denominator + geometry.EPS / c)
    np.testing.assert_allclose(profile, expected, rtol=1e-12, atol=1e-300)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.tuples(st.integers(1, 12), st.integers(1, 6), st.integers(1, 17), st.integers(1, 18)),
    seed=st.integers(0, 2**32 - 1),
    corrected=st.booleans(),
)
def test_every_row_of_a_batch_is_the_trace_alone(shape, seed, corrected):
    # Larger batches and action dims than test_geometry_on_one_trace_equals_on_a_batch (from
    # D = 8 on, einsum's sum over D runs in blocks of 8), through the three public functions.
    rng = np.random.default_rng(seed)
    v = rng.normal(size=shape) * rng.uniform(0.1, 10)
    weights = geometry.temporal_weights(shape[1]) if corrected else None
    batch = geometry.prefix_geometry(v, weights=weights)
    norms = geometry.prefix_velocity_norms(v)
    variation = geometry.local_variation(v)
    for i in range(shape[0]):
        np.testing.assert_array_equal(batch[i], geometry.prefix_geometry(v[i], weights=weights))
        np.testing.assert_array_equal(norms[i], geometry.prefix_velocity_norms(v[i]))
        np.testing.assert_array_equal(variation[i], geometry.local_variation(v[i]))


@FAST
@given(
    data=predictions(samples=2),
    increments=st.lists(st.integers(1, 64), min_size=4, max_size=4),
    selector=st.sampled_from(
        [GeoAAC(), GeoAAC(temporal_correction=False), GeoAAC(motion_bound=False)]
    ),
)
def test_geoaac_time_direction_does_not_matter(data, increments, selector):
    fields, layout = data
    steps = fields["velocities"].shape[0]
    # τ in multiples of 1/64: 1 - τ and -τ are exact, so |Δτ| is bit-identical.
    up = np.concatenate([[0.0], np.cumsum(increments[: steps - 1]) / 64.0])
    general = fields["times"] if fields["times"] is not None else up * math.pi
    pairs = [(up, 1.0 - up), (up, -up), (general, -general)]
    for ascending, descending in pairs:
        a = selector.select(ChunkPrediction(**{**fields, "times": ascending}), layout)
        b = selector.select(ChunkPrediction(**{**fields, "times": descending}), layout)
        assert a.horizon == b.horizon
        for key in a.diagnostics:
            np.testing.assert_array_equal(a.diagnostics[key], b.diagnostics[key])


# --- batch == one by one -------------------------------------------------------------------


@st.composite
def batches(draw):
    layout, d = draw(LAYOUTS)
    h, t, n, b = (draw(st.integers(1, 8)), draw(st.integers(1, 5)), draw(st.integers(2, 3)),
                  draw(st.integers(1, 4)))  # fmt: skip
    preds = []
    per_row = draw(st.booleans())
    shared = None if per_row else draw(monotone_times(t))
    for _ in range(b):
        fields, _ = draw(predictions(horizon=h, dim=d, steps=t, samples=n))
        if not per_row:
            fields["times"] = shared
        elif fields["times"] is None:
            fields["times"] = np.arange(t) / t
        preds.append(fields)
    return preds, layout


def _same_decision(a, b):
    assert a.horizon == b.horizon
    assert a.diagnostics.keys() == b.diagnostics.keys()
    for key in a.diagnostics:
        x, y = a.diagnostics[key], b.diagnostics[key]
        assert type(x) is type(y) or (np.ndim(x) == np.ndim(y) == 0), key
        np.testing.assert_array_equal(x, y, err_msg=key)
    if a.actions is None:
        assert b.actions is None
    else:
        np.testing.assert_array_equal(a.actions, b.actions)


@FAST
@given(data=batches(), selector=selectors())
def test_select_batch_equals_select_one_by_one(data, selector):
    preds, layout = data
    singles = [selector.select(ChunkPrediction(**f), layout) for f in preds]
    as_list = selector.select_batch([ChunkPrediction(**f) for f in preds], layout)
    stacked = {k: np.stack([f[k] for f in preds]) for k in preds[0] if preds[0][k] is not None}
    if preds[0]["times"] is not None and all(
        np.array_equal(f["times"], preds[0]["times"]) for f in preds
    ):
        stacked["times"] = preds[0]["times"]  # a schedule shared by the batch: (T,)
    as_batch = selector.select_batch(ChunkBatch(**stacked), layout)
    assert len(as_list) == len(as_batch) == len(preds)
    for one, listed, batched in zip(singles, as_list, as_batch, strict=True):
        _same_decision(one, listed)
        _same_decision(one, batched)


@FAST
@given(
    data=batches(),
    selector=st.builds(GeoAAC, temporal_correction=st.booleans(), motion_bound=st.booleans()),
    exponents=st.lists(st.sampled_from([0, 0, 0, -250, -160, 160, 250]), min_size=4, max_size=4),
)
def test_select_batch_equals_select_with_traces_at_extreme_scales(data, selector, exponents):
    # A row that must be rescaled (its squares would overflow or underflow) makes the batch
    # take the careful route; every row still gets exactly what it gets alone.
    preds, layout = data
    for fields, exponent in zip(preds, exponents, strict=False):
        fields["velocities"] = fields["velocities"] * 10.0**exponent
    with np.errstate(over="ignore", invalid="ignore"):
        singles = [selector.select(ChunkPrediction(**f), layout) for f in preds]
        batched = selector.select_batch([ChunkPrediction(**f) for f in preds], layout)
    for one, row in zip(singles, batched, strict=True):
        _same_decision(one, row)


@FAST
@given(
    v=arrays((3, 4, 5, 7)),
    a=arrays((3, 5, 7)),
    times=st.one_of(
        st.none(), arrays((4,), st.floats(0, 1)).map(np.sort), arrays((3, 4), st.floats(0, 1))
    ),
    layout=LAYOUTS.filter(lambda x: x[1] == 7).map(lambda x: x[0])
    | st.just(ActionLayout(rotation=(3, 4, 5))),
    seed=st.none() | st.integers(0, 2**32 - 1),
)
def test_geometry_on_one_trace_equals_on_a_batch(v, a, times, layout, seed):
    # every function of geoaac_gym.geometry carries leading axes: f(x)[i] == f(x[i]) exactly.
    # Hypothesis favours round values, whose sums are exact in any order; generic floats
    # (seed) are what exposes a reduction that rounds differently with and without the batch.
    if seed is not None:
        rng = np.random.default_rng(seed)
        v, a = rng.normal(size=v.shape), rng.normal(size=a.shape)

    def row_times(i):
        return times if times is None or times.ndim == 1 else times[i]

    w = geometry.temporal_weights(4)
    profile = geometry.prefix_geometry(v, times, w)
    k50, k_hat = geometry.k50_boundary(profile)
    cases = [
        (
            geometry.local_variation(v, times),
            lambda i: geometry.local_variation(v[i], row_times(i)),
        ),
        (geometry.prefix_velocity_norms(v), lambda i: geometry.prefix_velocity_norms(v[i])),
        (
            geometry.prefix_geometry(v, times),
            lambda i: geometry.prefix_geometry(v[i], row_times(i)),
        ),
        (profile, lambda i: geometry.prefix_geometry(v[i], row_times(i), w)),
        (geometry.relative_growth(profile), lambda i: geometry.relative_growth(profile[i])),
        (geometry.boundary(profile)[2], lambda i: geometry.boundary(profile[i])[2]),
        (k50, lambda i: geometry.k50_boundary(profile[i])[0]),
        (k_hat, lambda i: geometry.k50_boundary(profile[i])[1]),
        (geometry.chunk_motion(a, layout), lambda i: geometry.chunk_motion(a[i], layout)),
        (geometry.prefix_motion(a, layout), lambda i: geometry.prefix_motion(a[i], layout)),
        (
            geometry.motion_lower_bound(geometry.chunk_motion(a, layout), 5, 2, 3.0),
            lambda i: geometry.motion_lower_bound(geometry.chunk_motion(a[i], layout), 5, 2, 3.0),
        ),
        (
            geometry.axis_angle_to_quaternion(a[..., 3:6]),
            lambda i: geometry.axis_angle_to_quaternion(a[i, :, 3:6]),
        ),
    ]
    for batched, single in cases:
        for i in range(3):
            np.testing.assert_array_equal(batched[i], single(i))
    # and a batch of one is the trace itself
    np.testing.assert_array_equal(geometry.prefix_geometry(v[:1], row_times(0), w)[0], profile[0])


# --- agreement with the naive reference ----------------------------------------------------


def _check_geoaac(fields, layout, selector, r):
    d = selector.select(ChunkPrediction(**fields), layout)
    if fields["velocities"].shape[0] == 1:
        assert d.horizon == r["horizon"] == fields["actions"].shape[0]
        return
    diag = d.diagnostics
    np.testing.assert_allclose(diag["profile"], r["profile"], rtol=1e-9, atol=1e-300)
    if selector.motion_bound:
        assert math.isclose(diag["motion"], r["motion"], rel_tol=1e-9, abs_tol=1e-9)
    if r["fragile"]:
        return  # a threshold within rounding noise: either side is a correct answer
    np.testing.assert_allclose(diag["F"], r["F"] if r["F"] is not None else 0.0, atol=1e-9)
    assert math.isclose(diag["k_hat"], r["k_hat"], rel_tol=1e-9, abs_tol=1e-9)
    assert diag["k50"] == r["k50"]
    if selector.motion_bound:
        assert diag["k_motion"] == r["k_motion"]
    assert d.horizon == r["horizon"]


@settings(max_examples=100, deadline=None)
@given(
    data=predictions(),
    k_min=st.integers(1, 6),
    alpha=st.floats(0.1, 10),
    corrected=st.booleans(),
    motion_bound=st.booleans(),
)
def test_geoaac_matches_reference_on_hypothesis_inputs(data, k_min, alpha, corrected, motion_bound):
    fields, layout = data
    selector = GeoAAC(
        k_min=k_min, alpha=alpha, temporal_correction=corrected, motion_bound=motion_bound
    )
    r = ref.geoaac_reference(
        fields["actions"], fields["velocities"], fields["times"], layout.translation, layout.rotation,
        k_min=k_min, alpha=alpha, corrected=corrected, motion_bound=motion_bound,
    )  # fmt: skip
    _check_geoaac(fields, layout, selector, r)


@settings(max_examples=100, deadline=None)
@given(trace=continuous_traces(), corrected=st.booleans(), alpha=st.floats(0.5, 5))
def test_geoaac_matches_reference_on_continuous_traces(trace, corrected, alpha):
    actions, v = trace
    fields = {"actions": actions[:, :3], "velocities": v, "times": None}
    r = ref.geoaac_reference(
        fields["actions"], v, None, (0, 1, 2), (), k_min=2, alpha=alpha, corrected=corrected
    )
    _check_geoaac(
        fields, ActionLayout(), GeoAAC(k_min=2, alpha=alpha, temporal_correction=corrected), r
    )


@settings(max_examples=80, deadline=None)
@given(
    data=predictions(),
    move_threshold=st.floats(0, 5),
    mean=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_ms_matches_reference(data, move_threshold, mean, seed):
    fields, layout = data
    rng = np.random.default_rng(seed)
    if seed % 2:  # half of the cases: continuous samples with a spread that grows along the chunk
        n, h, d = fields["samples"].shape
        fields["samples"] = rng.normal(size=(n, h, d)) * np.linspace(0.05, 2, h)[None, :, None]
    executed = "mean" if mean else "first"
    decision = MultiSample(move_threshold=move_threshold, executed_sample=executed).select(
        ChunkPrediction(**fields), layout
    )
    r = ref.ms_reference(
        fields["samples"], fields["actions"], layout.translation, layout.rotation, layout.gripper,
        layout.low, layout.high, move_threshold=move_threshold, executed_sample=executed,
    )  # fmt: skip
    diag = decision.diagnostics
    finite = np.isfinite(r["entropy"])
    np.testing.assert_allclose(
        diag["entropy"][finite], np.asarray(r["entropy"])[finite], rtol=1e-7, atol=1e-7
    )
    assert diag["k_ent"] in r["k_ent_candidates"]
    if mean and isinstance(r["executed_sample"], set):
        # several different samples are nearest to the mean (always so for N = 2): any of them
        assert diag["executed_sample"] in r["executed_sample"]
        return
    if mean:
        assert diag["executed_sample"] == r["executed_sample"] or np.array_equal(
            fields["samples"][diag["executed_sample"]], fields["samples"][r["executed_sample"]]
        )
    np.testing.assert_allclose(diag["movement"], r["movement"], rtol=1e-9, atol=1e-9)
    if not r["move_fragile"]:
        assert diag["k_move"] == r["k_move"]
    assert decision.horizon == max(diag["k_move"], diag["k_ent"])
    if not r["fragile"]:
        assert (diag["k_ent"], diag["k_move"], decision.horizon) == (
            r["k_ent"],
            r["k_move"],
            r["horizon"],
        )


@st.composite
def attention_maps(draw):
    """Softmax-like maps (continuous) or hypothesis maps with zeros and repeated values."""
    h = draw(st.integers(1, 8))
    if draw(st.booleans()):
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        shift = draw(st.floats(-2, 4))
        logits = rng.normal(size=(h, h)) * draw(st.floats(0.1, 4)) - np.abs(
            np.arange(h)[None, :] - np.minimum(np.arange(h) + shift, h - 1)[:, None]
        ) * draw(st.floats(0, 5))
        A = np.exp(logits)
        return A / A.sum(axis=1, keepdims=True)
    return draw(arrays((h, h), st.floats(0, 1)))


@settings(max_examples=100, deadline=None)
@given(
    A=attention_maps(),
    hold=st.floats(0.05, 1.5),
    run_length=st.integers(1, 3),
    q=st.sampled_from([0.5, 0.9, 1.0]),
)
def test_sa_matches_reference(A, hold, run_length, q):
    h = len(A)
    selector = SelfAttention(hold_threshold=hold, run_length=run_length, entropy_quantile=q)
    d = selector.select(ChunkPrediction(np.zeros((h, 3)), attention=A))
    r = ref.sa_reference(A, hold, run_length, q)
    if h == 1:
        assert d.horizon == r["horizon"] == 1
        return
    np.testing.assert_allclose(d.diagnostics["mu_f"], r["mu_f"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(d.diagnostics["mu_b"], r["mu_b"], rtol=1e-12, atol=1e-12)
    if not r["fragile"]:
        got = tuple(d.diagnostics[k] for k in ("stop_f", "stop_b", "N_f", "N_b")) + (d.horizon,)
        assert got == (r["stop_f"], r["stop_b"], r["N_f"], r["N_b"], r["horizon"])


@settings(max_examples=100, deadline=None)
@given(A=attention_maps())
def test_sa_pointers_always_meet_when_every_row_has_mass(A):
    # μ_b(i) = min_{j >= i} μ_raw(j) and μ_f(i) = max_{j <= i} μ_raw(j) (up to the 1e-12 of the
    # row normalisation), so μ_b <= μ_f: the "some row with μ_b - μ_f <= 1" clause always holds
    # and SA's horizon is H exactly when N_f + N_b >= H. Only all-zero rows break this.
    assume((A.sum(axis=1) > 1e-6).all())
    h = len(A)
    assume(h > 1)  # H = 1 never reaches the pointer (the selector returns 1)
    mu_f, _ = soft_pointer(A)
    mu_r, _ = soft_pointer(A[::-1, ::-1])
    mu_b = (h - 1 - mu_r)[::-1]
    assert (mu_b <= mu_f + 1e-5).all()
    d = SelfAttention().select(ChunkPrediction(np.zeros((h, 3)), attention=A))
    n_f, n_b = d.diagnostics["N_f"], d.diagnostics["N_b"]
    assert d.horizon == (h if n_f + n_b >= h else n_f)
