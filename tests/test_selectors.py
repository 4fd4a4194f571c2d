"""The selectors (Fixed, GeoAAC, MS, SA) on small cases computed by hand, and their edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import reference as ref  # tests/reference.py, on sys.path through conftest.py

from geoaac_gym import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.selectors import (
    SELECTOR_NAMES,
    Fixed,
    GeoAAC,
    HorizonSelector,
    MultiSample,
    SelfAttention,
    make_selector,
    parse_selector_name,
)
from geoaac_gym.selectors.multisample import bernoulli_entropy, gaussian_entropy, step_entropy
from geoaac_gym.selectors.self_attention import soft_pointer

LOG_2PI_E = math.log(2 * math.pi * math.e)
RT = dict(rtol=1e-7, atol=0)

# --- GeoAAC --------------------------------------------------------------------------------

# The trace of test_geometry.py (worked out there): T=4, H=3, D=1, default τ = t/4.
TRACE = np.array([[0, 0, 1], [2, 0, 2], [2, 1, 0], [0, 1, 0]], dtype=float)[..., None]
S1, S2, S3 = 4.0, 3 + math.sqrt(5), 2 + 2 * math.sqrt(2) + math.sqrt(5)
W = (147 / 169, 225 / 169, 135 / 169)
R80 = math.sqrt(80)
UT_HAND = [
    4 * (W[0] * 8 + W[2] * 8) / S1,
    4 * (W[0] * 8 + W[1] * 4 + W[2] * 8) / S2,
    4 * (W[0] * R80 + W[1] * R80 + W[2] * 8) / S3,
]
U_HAND = [16.0, 80 / S2, 4 * (2 * R80 + 8) / S3]
X = ActionLayout(translation=(0,))  # D = 1: the single dim is translation


def x_actions(*steps):
    return np.array(steps, dtype=float)[:, None]


def test_geoaac_hand_case_diagnostics():
    d = GeoAAC().select(ChunkPrediction(x_actions(0, 0, 0), velocities=TRACE), X)
    diag = d.diagnostics
    np.testing.assert_allclose(diag["profile"], UT_HAND, **RT)
    r2, r3 = UT_HAND[1] / UT_HAND[0] - 1, UT_HAND[2] / UT_HAND[1] - 1
    np.testing.assert_allclose(diag["F"], [0.0, r2 / (r2 + r3), 1.0], rtol=1e-6)
    assert diag["k_hat"] == pytest.approx(1 + 0.5 * (r2 + r3) / r2, rel=1e-6)
    assert diag["k50"] == 2
    # no motion: M = 0, q = 0, k_motion = ⌊4 + 1·(3 - 3) + ½⌋ with k_min clamped to H = 3
    assert (diag["motion"], diag["q"], diag["k_motion"]) == (0.0, 0.0, 3)
    assert d.horizon == 3
    assert isinstance(diag["k50"], int) and isinstance(diag["k_hat"], float)


@pytest.mark.parametrize(
    ("actions", "corrected", "uncorrected"),
    [
        # M = 0 -> q = 0 -> k_motion = H = 3 for both
        ((0, 0, 0), 3, 3),
        # M = 1.5, α = 3: q = 1/2 -> k_motion = ⌊1 + ½·2 + ½⌋ = 2: max(k50 = 2, 2) = 2, max(3, 2) = 3
        ((0.5, 0.5, 0.5), 2, 3),
        # net motion, not path: +2, -2, +1.5 is M = 1.5 as well
        ((2.0, -2.0, 1.5), 2, 3),
        # M = 6 >= α: q = 1 -> k_motion = k_min = 1
        ((2.0, 2.0, 2.0), 2, 3),
    ],
)
def test_geoaac_final_rule_max_of_k50_and_k_motion(actions, corrected, uncorrected):
    pred = ChunkPrediction(x_actions(*actions), velocities=TRACE)
    assert GeoAAC(k_min=1, alpha=3.0).select(pred, X).horizon == corrected
    assert (
        GeoAAC(k_min=1, alpha=3.0, temporal_correction=False).select(pred, X).horizon == uncorrected
    )
    assert GeoAAC(k_min=1, motion_bound=False).select(pred, X).horizon == 2  # k50 of Ũ
    assert (
        GeoAAC(k_min=1, temporal_correction=False, motion_bound=False).select(pred, X).horizon == 3
    )


def test_geoaac_uncorrected_profile():
    d = GeoAAC(temporal_correction=False).select(
        ChunkPrediction(x_actions(0, 0, 0), velocities=TRACE), X
    )
    np.testing.assert_allclose(d.diagnostics["profile"], U_HAND, **RT)
    assert d.diagnostics["k50"] == 3 and d.diagnostics["k_hat"] == 3.0


def test_geoaac_motion_bound_with_rotation():
    # two quarter turns about z: M = π; α = 2π: q = 1/2; H = 3, k_min = 1: k_motion = 2
    layout = ActionLayout(translation=(), rotation=(0, 1, 2))
    actions = np.zeros((3, 3))
    actions[:2, 2] = math.pi / 2
    velocities = np.repeat(TRACE, 3, axis=2)
    d = GeoAAC(k_min=1, alpha=2 * math.pi).select(
        ChunkPrediction(actions, velocities=velocities), layout
    )
    assert d.diagnostics["motion"] == pytest.approx(math.pi, abs=1e-12)
    assert d.diagnostics["q"] == pytest.approx(0.5, abs=1e-12)
    assert d.diagnostics["k_motion"] == 2 and d.diagnostics["k50"] == 2 and d.horizon == 2


def test_geoaac_gripper_does_not_count():
    layout = ActionLayout(translation=(0,), gripper=1)
    velocities = np.repeat(TRACE, 2, axis=2)
    actions = np.zeros((3, 2))
    actions[:, 1] = [5.0, -5.0, 5.0]
    d = GeoAAC(k_min=1).select(ChunkPrediction(actions, velocities=velocities), layout)
    assert d.diagnostics["motion"] == 0.0 and d.diagnostics["k_motion"] == 3 and d.horizon == 3


def test_geoaac_nomotion_diagnostics_are_nan():
    d = GeoAAC(motion_bound=False).select(ChunkPrediction(x_actions(9, 9, 9), velocities=TRACE), X)
    assert d.horizon == d.diagnostics["k50"] == 2
    assert all(math.isnan(d.diagnostics[k]) for k in ("k_motion", "motion", "q"))


def test_geoaac_single_step_returns_H_and_says_why():
    pred = ChunkPrediction(np.full((6, 3), 5.0), velocities=np.ones((1, 6, 3)))
    for selector in (GeoAAC(), GeoAAC(motion_bound=False), GeoAAC(temporal_correction=False)):
        d = selector.select(pred)
        assert d.horizon == 6
        assert "T=1" in d.diagnostics["reason"] and "no geometry" in d.diagnostics["reason"]
    batch = GeoAAC().select_batch([pred, pred])
    assert [x.horizon for x in batch] == [6, 6] and all("reason" in x.diagnostics for x in batch)


def test_geoaac_H1():
    pred = ChunkPrediction(np.zeros((1, 3)), velocities=np.arange(12.0).reshape(4, 1, 3))
    for name in ("geoaac", "geoaac-uncorrected", "geoaac-nomotion"):
        d = make_selector(name).select(pred)
        assert d.horizon == 1 and d.diagnostics["k50"] == 1


@pytest.mark.parametrize("kind", ["zero", "constant"])
def test_geoaac_zero_and_constant_velocities(kind):
    v = (
        np.zeros((5, 8, 3))
        if kind == "zero"
        else np.tile(np.linspace(-1, 2, 24).reshape(8, 3), (5, 1, 1))
    )
    for selector in (GeoAAC(), GeoAAC(motion_bound=False), GeoAAC(temporal_correction=False)):
        d = selector.select(ChunkPrediction(np.zeros((8, 3)), velocities=v))
        assert d.diagnostics["k50"] == 8 and d.horizon == 8
        assert np.isfinite(d.diagnostics["profile"]).all() and np.isfinite(d.diagnostics["F"]).all()


def test_geoaac_time_conventions_agree_exactly():
    rng = np.random.default_rng(3)
    v, a = rng.normal(size=(4, 8, 3)), 0.1 * rng.normal(size=(8, 3))
    runs = [
        GeoAAC().select(ChunkPrediction(a, velocities=v, times=times))
        for times in (
            None,
            [0.0, 0.25, 0.5, 0.75],
            [1.0, 0.75, 0.5, 0.25],
            [0.25, 0.0, -0.25, -0.5],
        )
    ]
    for d in runs[1:]:
        assert d.horizon == runs[0].horizon
        np.testing.assert_array_equal(d.diagnostics["profile"], runs[0].diagnostics["profile"])
    nonuniform = GeoAAC().select(ChunkPrediction(a, velocities=v, times=[0.0, 0.1, 0.2, 1.0]))
    assert not np.allclose(nonuniform.diagnostics["profile"], runs[0].diagnostics["profile"])


def test_geoaac_validation_and_labels():
    for kwargs in ({"k_min": 0}, {"k_min": 2.5}, {"k_min": True}, {"alpha": 0.0}, {"alpha": -1.0},
                   {"alpha": float("inf")}, {"eps": -1e-9}, {"eps": float("nan")}):  # fmt: skip
        with pytest.raises(ValueError, match=rf"^{next(iter(kwargs))}\b.*, got "):
            GeoAAC(**kwargs)
    assert GeoAAC().label == "geoaac"
    assert GeoAAC(temporal_correction=False).label == "geoaac-uncorrected"
    assert GeoAAC(motion_bound=False).label == "geoaac-nomotion"
    assert (
        GeoAAC(temporal_correction=False, motion_bound=False).label == "geoaac-uncorrected-nomotion"
    )
    assert "k_min=4" in repr(GeoAAC()) and "alpha=3.0" in repr(GeoAAC())


def test_geoaac_needs_velocities():
    with pytest.raises(
        ValueError, match=r"GeoAAC needs ChunkPrediction field\(s\) \['velocities'\]"
    ):
        GeoAAC().select(ChunkPrediction(np.zeros((4, 3))))


def test_geoaac_rejects_non_finite_dict_input():
    v = np.ones((3, 4, 3))
    v[1, 2, 0] = np.nan
    with pytest.raises(
        ValueError, match=r"velocities must be finite, but velocities\[1, 2, 0\] = nan"
    ):
        GeoAAC().select({"actions": np.zeros((4, 3)), "velocities": v})


def test_geoaac_agrees_with_reference_on_hand_trace():
    for corrected in (True, False):
        r = ref.geoaac_reference(
            x_actions(0.5, 0.5, 0.5), TRACE, translation=(0,), k_min=1, corrected=corrected
        )
        d = GeoAAC(k_min=1, temporal_correction=corrected).select(
            ChunkPrediction(x_actions(0.5, 0.5, 0.5), velocities=TRACE), X
        )
        np.testing.assert_allclose(d.diagnostics["profile"], r["profile"], rtol=1e-12)
        assert (d.diagnostics["k50"], d.diagnostics["k_motion"], d.horizon) == (
            r["k50"],
            r["k_motion"],
            r["horizon"],
        )


# --- MS ------------------------------------------------------------------------------------


def test_gaussian_entropy_ddof1_and_ridge():
    # N = 2, d = 1: values 0, 2 -> variance (ddof = 1) = 2 (ddof = 0 would give 1)
    x = np.array([0.0, 2.0]).reshape(2, 1, 1)
    assert gaussian_entropy(x)[0] == pytest.approx(
        0.5 * (LOG_2PI_E + math.log(2 + 1e-6)), rel=1e-14
    )
    assert gaussian_entropy(x, ridge=0.0)[0] == pytest.approx(
        0.5 * (LOG_2PI_E + math.log(2)), rel=1e-14
    )
    # N = 3, d = 2: (0,0), (1,0), (0,1): Σ = [[1/3, -1/6], [-1/6, 1/3]]; det(Σ + r I) = (1/3 + r)² - 1/36
    y = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]).reshape(3, 1, 2)
    det = (1 / 3 + 1e-6) ** 2 - 1 / 36
    assert gaussian_entropy(y)[0] == pytest.approx(0.5 * (2 * LOG_2PI_E + math.log(det)), rel=1e-12)


def test_gaussian_entropy_degenerate():
    same = np.ones((5, 2, 3))  # Σ = 0: the ridge alone, det = 1e-18
    np.testing.assert_allclose(
        gaussian_entropy(same), 0.5 * (3 * LOG_2PI_E + 3 * math.log(1e-6)), rtol=1e-12
    )
    assert (gaussian_entropy(same, ridge=0.0) == -np.inf).all()  # det = 0 -> -inf


def test_bernoulli_entropy_with_clipping():
    values = np.array(
        [
            [1.0, 1.0, -1.0, 0.0],
            [-1.0, 0.3, -1.0, 0.0],
            [-1.0, -2.0, -1.0, 0.0],
            [-1.0, 5.0, -1.0, 0.0],
        ]
    )
    # per step p = 1/4, 3/4, 0 (clipped to 1e-9), 0 (0.0 is not > 0)
    p0 = 1e-9
    h0 = -(p0 * math.log(p0) + (1 - p0) * math.log(1 - p0))
    h = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75))
    np.testing.assert_allclose(bernoulli_entropy(values), [h, h, h0, h0], rtol=1e-12)
    assert h0 == pytest.approx(2.172e-8, rel=1e-3)
    np.testing.assert_allclose(bernoulli_entropy(np.ones((3, 1))), [h0], rtol=1e-6)  # p = 1
    assert bernoulli_entropy(np.array([[1.0], [-1.0]]))[0] == pytest.approx(math.log(2), rel=1e-15)


def test_step_entropy_groups_and_weights():
    rng = np.random.default_rng(0)
    s = rng.normal(size=(6, 4, 7))
    layout = ActionLayout(translation=(0, 1, 2), rotation=(3, 4, 5), gripper=6)
    g_t, g_r, b = (
        gaussian_entropy(s[..., :3]),
        gaussian_entropy(s[..., 3:6]),
        bernoulli_entropy(s[..., 6]),
    )
    np.testing.assert_allclose(step_entropy(s, layout), g_t + g_r + b, rtol=1e-14)
    np.testing.assert_allclose(
        step_entropy(s, layout, (2.0, 0.0, 0.5)), 2 * g_t + 0.5 * b, rtol=1e-14
    )
    # absent groups contribute 0
    np.testing.assert_array_equal(step_entropy(s, ActionLayout(translation=())), np.zeros(4))
    np.testing.assert_allclose(
        step_entropy(s, ActionLayout(translation=(), gripper=6)), b, rtol=1e-14
    )


def test_ms_normalises_with_finite_bounds_only():
    # N = 2, H = 2, D = 2; both dims take 0 and 10. Bounds: dim 0 in [0, 10], dim 1 unbounded.
    s = np.zeros((2, 2, 2))
    s[1] = 10.0
    bounds = dict(low=[0.0, -np.inf], high=[10.0, np.inf])
    norm = MultiSample(move_threshold=100).select(
        ChunkPrediction(s[0], samples=s), ActionLayout(translation=(0,), **bounds)
    )
    # dim 0 normalised to -1, 1: variance 2
    np.testing.assert_allclose(
        norm.diagnostics["entropy"], 0.5 * (LOG_2PI_E + math.log(2 + 1e-6)), rtol=1e-13
    )
    raw = MultiSample(move_threshold=100).select(
        ChunkPrediction(s[0], samples=s), ActionLayout(translation=(1,), **bounds)
    )
    # dim 1 (infinite bound) left as is: variance 50
    np.testing.assert_allclose(
        raw.diagnostics["entropy"], 0.5 * (LOG_2PI_E + math.log(50 + 1e-6)), rtol=1e-13
    )
    # one finite bound is not enough; no bounds at all: raw
    half = ActionLayout(translation=(0,), low=[0.0, -1.0], high=[np.inf, 1.0])
    for layout in (half, ActionLayout(translation=(0,))):
        d = MultiSample(move_threshold=100).select(ChunkPrediction(s[0], samples=s), layout)
        np.testing.assert_allclose(
            d.diagnostics["entropy"], 0.5 * (LOG_2PI_E + math.log(50 + 1e-6)), rtol=1e-13
        )


def spread_samples(spreads, grip=None):
    """N = 2 samples ±s_t on dim 0 (variance 2 s_t²), zero elsewhere; D = 2."""
    s = np.zeros((2, len(spreads), 2))
    s[0, :, 0], s[1, :, 0] = spreads, -np.asarray(spreads)
    return s


def moving(horizon, first=5.0):
    a = np.zeros((horizon, 2))
    a[0, 0] = first  # m_k = 5 > 3 from k = 1 on: k_move = 2
    return a


def test_ms_entropy_elbow_by_hand():
    # E_t = ½[ln 2πe + ln(2 s_t² + 1e-6)] with s = .1, .1, .1, 1, 1, 1: E = a, a, a, b, b, b
    spreads = [0.1, 0.1, 0.1, 1.0, 1.0, 1.0]
    a = 0.5 * (LOG_2PI_E + math.log(0.02 + 1e-6))
    b = 0.5 * (LOG_2PI_E + math.log(2 + 1e-6))
    d = MultiSample().select(ChunkPrediction(moving(6), samples=spread_samples(spreads)), X2)
    np.testing.assert_allclose(d.diagnostics["entropy"], [a, a, a, b, b, b], rtol=1e-13)
    # prefix means a, a, a, (3a+b)/4, (3a+2b)/5, (a+b)/2; rises 0, 0, (b-a)/4, 3(b-a)/20, (b-a)/10
    np.testing.assert_allclose(
        d.diagnostics["prefix_entropy"],
        [a, a, a, (3 * a + b) / 4, (3 * a + 2 * b) / 5, (a + b) / 2],
        rtol=1e-13,
    )
    # the largest rise is Ē_4 - Ē_3: k_ent = 3, the prefix just before it
    assert d.diagnostics["k_ent"] == 3 and d.diagnostics["k_move"] == 2 and d.horizon == 3


X2 = ActionLayout(translation=(0,))


def test_ms_k_ent_is_at_least_2():
    # the largest rise is Ē_2 - Ē_1 (k = 1): k_ent = max(1, 2) = 2
    d = MultiSample().select(ChunkPrediction(moving(4), samples=spread_samples([0.1, 1, 1, 1])), X2)
    assert d.diagnostics["k_ent"] == 2 and d.horizon == 2


def test_ms_k_ent_ties_take_the_first():
    # weights 0: every E_t = 0 exactly, every rise 0: argmax -> first (k = 1) -> k_ent = 2
    d = MultiSample(weights=(0.0, 0.0, 0.0)).select(
        ChunkPrediction(moving(6), samples=spread_samples([0.1, 1, 2, 3, 4, 5])), X2
    )
    np.testing.assert_array_equal(d.diagnostics["entropy"], 0.0)
    assert d.diagnostics["k_ent"] == 2 and d.horizon == 2


def test_ms_k_move_first_strictly_above_threshold():
    s = spread_samples([1.0] * 6)  # constant spread: rises ~0, k_ent small
    a = np.zeros((6, 2))
    a[:, 0] = 1.0  # m_k = k: m_3 = 3 is not > 3, m_4 = 4 is
    d = MultiSample().select(ChunkPrediction(a, samples=s), X2)
    np.testing.assert_allclose(d.diagnostics["movement"], [1, 2, 3, 4, 5, 6], rtol=1e-15)
    assert d.diagnostics["k_move"] == 4 and d.horizon == max(4, d.diagnostics["k_ent"])
    assert (
        MultiSample(move_threshold=2.5)
        .select(ChunkPrediction(a, samples=s), X2)
        .diagnostics["k_move"]
        == 3
    )
    # never above: k_move = H
    assert (
        MultiSample(move_threshold=6.0)
        .select(ChunkPrediction(a, samples=s), X2)
        .diagnostics["k_move"]
        == 6
    )


def test_ms_k_move_starts_at_2():
    s = spread_samples([1.0] * 5)
    d = MultiSample().select(ChunkPrediction(moving(5, first=9.0), samples=s), X2)
    assert d.diagnostics["movement"][0] == 9.0 > 3.0  # m_1 is over, but k starts at 2
    assert d.diagnostics["k_move"] == 2


def test_ms_gripper_toggle_term_is_an_indicator():
    # Hand-computed: x moves 0.1 per step, the gripper toggles at k = 2 and again at k = 4.
    # The authors' term is 0.2 * int(any(diff(g[:k]))): 0.2 once toggled, never 0.4, so
    # m_k = 0.1 k + 0.2 [k >= 2] = 0.1, 0.4, 0.5, 0.6, 0.7, 0.8, so with move_threshold 0.65
    # k_move = 5. A count of toggles (0.1 k + 0.2 · #toggles = 0.1, 0.4, 0.5, 0.8, ...) would
    # stop at k = 4.
    layout = ActionLayout(translation=(0,), gripper=1)
    a = np.zeros((6, 2))
    a[:, 0] = 0.1
    a[:, 1] = [-1, 1, 1, -1, -1, -1]
    s = spread_samples([1.0] * 6)
    d = MultiSample(move_threshold=0.65, weights=(1.0, 1.0, 0.0)).select(
        ChunkPrediction(a, samples=s), layout
    )
    np.testing.assert_allclose(
        d.diagnostics["movement"], [0.1, 0.4, 0.5, 0.6, 0.7, 0.8], rtol=1e-14
    )
    assert d.diagnostics["k_move"] == 5
    assert d.horizon == 5  # k_ent = 2: the entropy is flat


def test_ms_rotation_counts_in_movement():
    # 1 rad about z per step: prefix angles 1, 2, 3, 2π - 4
    layout = ActionLayout(translation=(), rotation=(0, 1, 2))
    a = np.zeros((4, 3))
    a[:, 2] = 1.0
    s = np.zeros((2, 4, 3))
    d = MultiSample(move_threshold=2.5).select(ChunkPrediction(a, samples=s), layout)
    np.testing.assert_allclose(d.diagnostics["movement"], [1, 2, 3, 2 * math.pi - 4], atol=1e-12)
    assert d.diagnostics["k_move"] == 3


def test_ms_executed_sample_mean():
    # x per step: s0 = 2, s1 = -2, s2 = 0.5; gripper: s0 = -1 then +1, s1 = s2 = -1.
    layout = ActionLayout(translation=(0,), gripper=1)
    s = np.zeros((3, 6, 2))
    s[0, :, 0], s[1, :, 0], s[2, :, 0] = 2.0, -2.0, 0.5
    s[:, :, 1] = -1.0
    s[0, 1:, 1] = 1.0  # p = 0 at step 1, 1/3 after: the largest rise is at k = 1, k_ent = 2
    # mean chunk: x = 1/6, gripper -1, -1/3, ...: s2 is nearest (|0.5 - 1/6| = 1/3 per step)
    mean = MultiSample(move_threshold=1.2, executed_sample="mean").select(
        ChunkPrediction(s[0], samples=s), layout
    )
    assert mean.diagnostics["executed_sample"] == 2
    np.testing.assert_array_equal(mean.actions, s[2])
    # movement of s2: 0.5 k -> first k >= 2 above 1.2 is 3
    np.testing.assert_allclose(mean.diagnostics["movement"], 0.5 * np.arange(1, 7), rtol=1e-15)
    assert (mean.diagnostics["k_ent"], mean.diagnostics["k_move"], mean.horizon) == (2, 3, 3)
    first = MultiSample(move_threshold=1.2).select(ChunkPrediction(s[0], samples=s), layout)
    assert first.actions is None and "executed_sample" not in first.diagnostics
    assert (first.diagnostics["k_move"], first.horizon) == (2, 2)  # s0 moves 2 per step
    r = ref.ms_reference(s, s[0], (0,), (), 1, move_threshold=1.2, executed_sample="mean")
    assert (r["executed_sample"], r["k_ent"], r["k_move"], r["horizon"]) == (2, 2, 3, 3)


def test_ms_needs_two_samples():
    s = np.zeros((1, 4, 3))
    with pytest.raises(ValueError, match="N >= 2 chunks for a covariance, got N=1"):
        MultiSample().select(ChunkPrediction(np.zeros((4, 3)), samples=s))
    with pytest.raises(ValueError, match="N >= 2"):
        MultiSample().select_batch(ChunkBatch(np.zeros((2, 4, 3)), samples=np.zeros((2, 1, 4, 3))))
    with pytest.raises(ValueError, match=r"needs ChunkPrediction field\(s\) \['samples'\]"):
        MultiSample().select(ChunkPrediction(np.zeros((4, 3))))
    for kwargs in ({"num_samples": 1}, {"move_threshold": -1.0}, {"executed_sample": "last"},
                   {"weights": (1.0, 1.0)}, {"move_threshold": float("nan")}):  # fmt: skip
        with pytest.raises(ValueError, match=rf"^{next(iter(kwargs))}\b.*, got "):
            MultiSample(**kwargs)
    assert MultiSample(num_samples=7).samples_per_decision == 7
    assert MultiSample().move_threshold == 3.0 and MultiSample().samples_per_decision == 20


def test_ms_H1():
    rng = np.random.default_rng(1)
    d = MultiSample().select(
        ChunkPrediction(np.full((1, 3), 9.0), samples=rng.normal(size=(4, 1, 3)))
    )
    assert d.horizon == 1 and d.diagnostics["k_ent"] == 1 and d.diagnostics["k_move"] == 1


# --- SA ------------------------------------------------------------------------------------


def one_hot_rows(keys, size):
    A = np.zeros((len(keys), size))
    A[np.arange(len(keys)), keys] = 1.0
    return A


def two_key_rows(pairs, size, left=0.5):
    A = np.zeros((len(pairs), size))
    for i, (j, k) in enumerate(pairs):
        A[i, j], A[i, k] = left, 1 - left
    return A


def test_pointer_running_max():
    # keys 2, 0, 3, 1: raw μ = 2, 0, 3, 1 -> running max 2, 2, 3, 3; Δμ = 2, 0, 1, 0: stop at 1
    mu, stop = soft_pointer(one_hot_rows([2, 0, 3, 1], 4))
    np.testing.assert_allclose(mu, [2, 2, 3, 3], rtol=1e-11)
    assert stop == 1


def test_pointer_delta_mu0_is_mu0():
    # Δμ_0 = μ_0: a first row at key 0 holds at once; at key 2 it does not
    assert soft_pointer(np.eye(4))[1] == 0
    mu, stop = soft_pointer(one_hot_rows([2, 3, 3, 3], 4))
    assert stop == 2  # Δμ = 2, 1, 0, 0


def test_pointer_row_normalisation():
    A = two_key_rows([(0, 1), (1, 2), (1, 2), (2, 3)], 4, left=0.25)
    mu, stop = soft_pointer(A)
    mu7, stop7 = soft_pointer(7.0 * A)  # rows summing to 7: normalised away
    np.testing.assert_allclose(mu7, mu, rtol=1e-11)
    np.testing.assert_allclose(mu, [0.75, 1.75, 1.75, 2.75], rtol=1e-11)
    assert stop == stop7 == 2


def test_pointer_entropy_reliability_with_linear_quantile():
    # row 1 is uniform: Δμ = 0 there (μ = 1.5 < 2 is held at 2) but its entropy is 1, above the
    # 0.9-quantile of (≈0, 1, ≈0, ≈0) = 0 + 0.7·(1 - 0) = 0.7: unreliable, skipped.
    A = one_hot_rows([2, 0, 3, 3], 4)
    A[1] = 0.25
    mu, stop = soft_pointer(A)
    np.testing.assert_allclose(mu, [2, 2, 3, 3], rtol=1e-11)
    assert stop == 3
    assert soft_pointer(A, entropy_quantile=1.0)[1] == 3  # q capped at 0.999: 0.997 < 1
    # q = 0: only the lowest-entropy rows are reliable: still row 3
    assert soft_pointer(A, entropy_quantile=0.0)[1] == 3


def test_pointer_run_length():
    # keys 1, 1, 2, 2, 2: Δμ = 1, 0, 1, 0, 0 -> holding F, T, F, T, T
    A = one_hot_rows([1, 1, 2, 2, 2], 5)
    assert soft_pointer(A, run_length=1)[1] == 1
    assert soft_pointer(A, run_length=2)[1] == 3
    assert soft_pointer(A, run_length=3)[1] == 4  # none: H - 1
    assert soft_pointer(A, run_length=6)[1] == 4  # longer than H: none either
    assert soft_pointer(A, hold_threshold=0.0)[1] == 4  # Δμ < 0 never


MEETING = np.array([[0.25, 0.75, 0, 0], [0, 0.75, 0.25, 0], [0, 0, 0.75, 0.25], [0, 0, 0.75, 0.25]])


def test_sa_meeting_pointers_give_H():
    # H = 4, the rows of MEETING: μ_f = .75, 1.25, 2.25, 2.25,
    # Δμ = .75, .5, 1, 0: stop_f = 3, N_f = ⌊2.25⌋ + 1 = 3. Flipped: μ' = .75, .75, 1.75, 2.25,
    # stop' = 1, μ_b = reverse(3 - μ') = .75, 1.25, 2.25, 2.25, N_b = ⌊μ_b[3 - 1]⌋ + 1 = 3.
    # N_f + N_b = 6 >= 4 and μ_b - μ_f = 0 <= 1: N = H = 4.
    A = MEETING
    d = SelfAttention().select(ChunkPrediction(np.zeros((4, 3)), attention=A))
    np.testing.assert_allclose(d.diagnostics["mu_f"], [0.75, 1.25, 2.25, 2.25], rtol=1e-11)
    np.testing.assert_allclose(d.diagnostics["mu_b"], [0.75, 1.25, 2.25, 2.25], rtol=1e-11)
    assert (d.diagnostics["stop_f"], d.diagnostics["stop_b"]) == (3, 1)
    assert (d.diagnostics["N_f"], d.diagnostics["N_b"], d.horizon) == (3, 3, 4)


def test_sa_short_pointers_give_N_f():
    # H = 6, rows (.5, .5) on keys (0,1), (1,2), (1,2), (2,3), (3,4), (4,5): μ_f = .5, 1.5, 1.5,
    # 2.5, 3.5, 4.5: stop_f = 2, N_f = 2. Flipped: μ' = .5, 1.5, 2.5, 3.5, 3.5, 4.5, stop' = 4,
    # μ_b = .5, 1.5, 1.5, 2.5, 3.5, 4.5, N_b = ⌊μ_b[5 - 4]⌋ + 1 = 2. N_f + N_b = 4 < 6: N = N_f.
    A = two_key_rows([(0, 1), (1, 2), (1, 2), (2, 3), (3, 4), (4, 5)], 6)
    d = SelfAttention().select(ChunkPrediction(np.zeros((6, 3)), attention=A))
    np.testing.assert_allclose(d.diagnostics["mu_f"], [0.5, 1.5, 1.5, 2.5, 3.5, 4.5], rtol=1e-11)
    np.testing.assert_allclose(d.diagnostics["mu_b"], [0.5, 1.5, 1.5, 2.5, 3.5, 4.5], rtol=1e-11)
    assert (d.diagnostics["stop_f"], d.diagnostics["stop_b"]) == (2, 4)
    assert (d.diagnostics["N_f"], d.diagnostics["N_b"], d.horizon) == (2, 2, 2)


def test_sa_pointers_that_do_not_meet_give_N_f():
    # All-zero attention: μ_f = 0 (stop 0, N_f = 1); flipped μ' = 0 (stop' 0) maps back to
    # μ_b = H - 1 = 3, N_b = 4: N_f + N_b >= H but μ_b - μ_f = 3 > 1 everywhere: N = N_f = 1.
    d = SelfAttention().select(ChunkPrediction(np.zeros((4, 3)), attention=np.zeros((4, 4))))
    assert (d.diagnostics["N_f"], d.diagnostics["N_b"], d.horizon) == (1, 4, 1)
    # H = 2: μ_b - μ_f = 1 <= 1 meets: N = H
    assert (
        SelfAttention()
        .select(ChunkPrediction(np.zeros((2, 3)), attention=np.zeros((2, 2))))
        .horizon
        == 2
    )


def test_sa_hand_cases_agree_with_reference():
    for A in (
        MEETING,
        two_key_rows([(0, 1), (1, 2), (1, 2), (2, 3), (3, 4), (4, 5)], 6),
        np.zeros((4, 4)),
    ):
        r = ref.sa_reference(A)
        d = SelfAttention().select(ChunkPrediction(np.zeros((len(A), 3)), attention=A))
        assert (d.diagnostics["N_f"], d.diagnostics["N_b"], d.horizon) == (
            r["N_f"],
            r["N_b"],
            r["horizon"],
        )


def test_sa_without_attention_says_the_policy_must_provide_it():
    with pytest.raises(ValueError) as info:
        SelfAttention().select(ChunkPrediction(np.zeros((4, 3)), velocities=np.ones((2, 4, 3))))
    message = str(info.value)
    assert "attention" in message and "policy" in message and "cannot use SA" in message


def test_sa_H1_and_validation():
    d = SelfAttention().select(ChunkPrediction(np.zeros((1, 3)), attention=np.ones((1, 1))))
    assert d.horizon == 1
    for kwargs in ({"run_length": 0}, {"run_length": 1.5}, {"entropy_quantile": 1.5},
                   {"entropy_quantile": -0.1}, {"hold_threshold": float("inf")}, {"attention_step": 0}):  # fmt: skip
        with pytest.raises(ValueError, match=rf"^{next(iter(kwargs))}\b.*, got "):
            SelfAttention(**kwargs)


# --- Fixed, make_selector, the base class ---------------------------------------------------


@pytest.mark.parametrize(
    "name", ["fixed-8", "geoaac", "geoaac-uncorrected", "geoaac-nomotion", "ms", "sa"]
)
def test_every_selector_with_H1_returns_1(name):
    rng = np.random.default_rng(5)
    pred = ChunkPrediction(
        rng.normal(size=(1, 7)),
        velocities=rng.normal(size=(4, 1, 7)),
        samples=rng.normal(size=(3, 1, 7)),
        attention=rng.uniform(size=(1, 1)),
    )
    layout = ActionLayout(translation=(0, 1, 2), rotation=(3, 4, 5), gripper=6)
    assert make_selector(name).select(pred, layout).horizon == 1
    assert [d.horizon for d in make_selector(name).select_batch([pred, pred], layout)] == [1, 1]


def test_fixed():
    pred = ChunkPrediction(np.zeros((16, 3)))
    assert [Fixed(h).select(pred).horizon for h in (1, 8, 16, 32)] == [1, 8, 16, 16]
    assert Fixed(5).select(ChunkPrediction(np.zeros((1, 3)))).horizon == 1
    assert [d.horizon for d in Fixed(8).select_batch([pred, pred])] == [8, 8]
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="h must be an integer >= 1"):
            Fixed(bad)


@pytest.mark.parametrize(
    ("name", "cls", "attrs"),
    [
        ("fixed-8", Fixed, {"h": 8, "label": "fixed-8"}),
        ("fixed-1", Fixed, {"h": 1, "label": "fixed-1"}),
        ("fixed", Fixed, {"h": 8}),
        ("geoaac", GeoAAC, {"temporal_correction": True, "motion_bound": True, "label": "geoaac"}),
        ("geoaac-uncorrected", GeoAAC, {"temporal_correction": False, "motion_bound": True}),
        ("geoaac-nomotion", GeoAAC, {"temporal_correction": True, "motion_bound": False}),
        ("ms", MultiSample, {"move_threshold": 3.0, "label": "ms"}),
        ("sa", SelfAttention, {"hold_threshold": 0.3, "run_length": 1, "entropy_quantile": 0.9}),
        (" GeoAAC ", GeoAAC, {"label": "geoaac"}),
    ],
)
def test_make_selector_names(name, cls, attrs):
    selector = make_selector(name)
    assert type(selector) is cls
    for key, value in attrs.items():
        assert getattr(selector, key) == value


def test_make_selector_kwargs_instances_and_errors():
    assert make_selector("geoaac", k_min=2, alpha=1.5).k_min == 2
    assert (
        make_selector("geoaac-nomotion", temporal_correction=False).label
        == "geoaac-uncorrected-nomotion"
    )
    assert make_selector("ms", move_threshold=1.0).move_threshold == 1.0
    selector = SelfAttention()
    assert make_selector(selector) is selector
    with pytest.raises(ValueError, match="selector kwargs"):
        make_selector(selector, run_length=2)
    with pytest.raises(
        ValueError, match=r"unknown selector 'nope'; expected one of fixed-<h>, geoaac"
    ):
        make_selector("nope")
    with pytest.raises(ValueError, match="h must be an integer >= 1"):
        make_selector("fixed-0")
    with pytest.raises(ValueError, match="must be a name or a HorizonSelector"):
        make_selector(8)
    assert set(SELECTOR_NAMES) >= {"geoaac", "geoaac-uncorrected", "geoaac-nomotion", "ms", "sa"}


def test_selector_names_carry_options():
    tuned = make_selector("geoaac-nomotion[ alpha = 1.5 , k_min=2 ]")
    assert (tuned.k_min, tuned.alpha, tuned.motion_bound) == (2, 1.5, False)
    assert tuned.label == "geoaac-nomotion[alpha=1.5,k_min=2]"
    assert make_selector("ms[move_threshold=2,executed_sample=mean]").executed_sample == "mean"
    assert make_selector("sa[attention_step=5]").label == "sa[attention_step=5]"
    # an option the base label shows is not repeated in brackets
    assert make_selector("geoaac[temporal_correction=false]").label == "geoaac-uncorrected"
    assert make_selector("fixed-8[]").label == "fixed-8"
    bad = {
        "geoaac[kmin=2]": r"unknown option\(s\) \['kmin'\]; geoaac takes \['k_min', 'alpha'",
        "fixed-8[h=3]": r"unknown option\(s\) \['h'\]",  # the h is in the name already
        "geoaac[k_min]": r"option 'k_min' is not 'key=value'",
        "geoaac[k_min=2,]": r"option '' is not 'key=value'",
        "geoaac[k_min=2,k_min=3]": r"option 'k_min' given twice",
        "geoaac[k_min=0]": r"k_min must be an integer >= 1, got 0",
        "geoaac[k_min=2": r"is not '<name>' or '<name>\[key=value,...\]'",
    }
    for name, message in bad.items():
        with pytest.raises(ValueError, match=message):
            make_selector(name)
    with pytest.raises(ValueError, match=r"\['k_min'\] given both in the name"):
        make_selector("geoaac[k_min=2]", k_min=3)


def test_select_takes_dicts_and_batches_take_lists_and_dicts():
    rng = np.random.default_rng(4)
    fields = {
        "actions": 0.1 * rng.normal(size=(2, 6, 3)),
        "velocities": rng.normal(size=(2, 3, 6, 3)),
    }
    by_dict = GeoAAC().select_batch(fields)
    by_list = GeoAAC().select_batch(
        [
            ChunkPrediction(fields["actions"][i], velocities=fields["velocities"][i])
            for i in range(2)
        ]
    )
    one = [GeoAAC().select({k: v[i] for k, v in fields.items()}) for i in range(2)]
    assert [d.horizon for d in by_dict] == [d.horizon for d in by_list] == [d.horizon for d in one]


def test_a_selector_out_of_range_is_a_bug_not_a_silent_horizon():
    class Rogue(HorizonSelector):
        def _select(self, pred, layout, step):
            return Decision(pred.horizon + 1)

    with pytest.raises(AssertionError, match=r"outside \[1, 4\]"):
        Rogue().select(ChunkPrediction(np.zeros((4, 3))))


def test_ms_backward_picks_the_sample_nearest_the_previous_tail():
    from geoaac_gym.selectors.multisample import _nearest_to_tail

    samples = np.zeros((3, 4, 1))
    samples[1, :2, 0] = [1.0, 0.0]
    samples[2, :2, 0] = [1.2, 2.1]
    # discounted L2 over the 2-step overlap: s0 1 + 0.99*2 = 2.98, s1 0 + 0.99*2 = 1.98,
    # s2 0.2 + 0.99*0.1 = 0.299 -> sample 2
    assert _nearest_to_tail(samples, np.array([[1.0], [2.0]])) == 2
    assert _nearest_to_tail(samples, np.array([[1.0], [0.0]])) == 1  # s1 matches exactly
    assert _nearest_to_tail(samples, None) == 0  # no previous chunk: the first sample


def test_ms_backward_reads_the_previous_tail_from_the_step_and_batches():
    from geoaac_gym.execution import DecisionStep

    rng = np.random.default_rng(3)
    layout = ActionLayout(translation=(0,))
    samples = rng.normal(size=(5, 6, 1))
    ms = MultiSample(executed_sample="backward", move_threshold=0.0)
    first = ms.select(ChunkPrediction(samples[0], samples=samples), layout)
    assert first.diagnostics["executed_sample"] == 0
    np.testing.assert_array_equal(first.actions, samples[0])
    step = DecisionStep(decision=1, tail=samples[3][:4])
    second = ms.select(ChunkPrediction(samples[0], samples=samples), layout, step)
    assert second.diagnostics["executed_sample"] == 3  # its own tail: distance 0
    pred = ChunkPrediction(samples[0], samples=samples)
    batch = ms.select_batch([pred, pred], layout, [DecisionStep(), step])
    assert [d.diagnostics["executed_sample"] for d in batch] == [0, 3]
    assert not ms.stateful


# --- labels: instances and names agree; committed labels stay ----------------------------------


def test_an_instance_label_carries_its_non_default_options():
    assert GeoAAC(k_min=8, alpha=1.5).label == make_selector("geoaac[k_min=8,alpha=1.5]").label
    assert GeoAAC(k_min=8, alpha=1.5).label == "geoaac[alpha=1.5,k_min=8]"
    assert GeoAAC(8, 1.5).label == "geoaac[alpha=1.5,k_min=8]"  # positional: the same
    assert GeoAAC(k_min=8) != GeoAAC(k_min=2) and GeoAAC(k_min=8).label != GeoAAC(k_min=2).label
    # Defaults give the bare name, whatever their type; presets keep their names.
    assert GeoAAC().label == GeoAAC(k_min=4, alpha=3).label == "geoaac"
    assert GeoAAC(temporal_correction=False).label == "geoaac-uncorrected"
    assert GeoAAC(motion_bound=False, k_min=2).label == "geoaac-nomotion[k_min=2]"
    assert Fixed(8).label == Fixed(h=8).label == Fixed().label == "fixed-8"
    assert MultiSample(move_threshold=2.0).label == make_selector("ms[move_threshold=2.0]").label
    assert MultiSample(executed_sample="mean").label == "ms[executed_sample=mean]"
    assert MultiSample(weights=[1, 1, 1]).label == "ms"  # equal to the default tuple
    assert SelfAttention(attention_step=5).label == make_selector("sa[attention_step=5]").label
    # kwargs of make_selector count as the constructor's options
    assert make_selector("ms", move_threshold=1.0).label == "ms[move_threshold=1.0]"
    assert make_selector("geoaac[k_min=2]", alpha=1.5).label == "geoaac[alpha=1.5,k_min=2]"


def test_instance_labels_survive_pickling_and_copies():
    import copy
    import pickle

    import cloudpickle

    tuned = GeoAAC(k_min=8, alpha=1.5)
    for clone in (pickle.loads(pickle.dumps(tuned)), copy.deepcopy(tuned)):
        assert clone.label == "geoaac[alpha=1.5,k_min=8]"
    named = make_selector("geoaac[k_min=2,alpha=3.0]")
    assert cloudpickle.loads(cloudpickle.dumps(named)).label == "geoaac[alpha=3.0,k_min=2]"


def _committed_runs():
    import glob
    import gzip
    import json
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "results" / "study"
    for run in sorted(glob.glob(str(root / "*" / "run.json"))):
        selectors = json.loads(Path(run).read_text())["spec"]["selectors"]
        with gzip.open(Path(run).parent / "episodes.jsonl.gz", "rt") as lines:
            methods = set(re.findall(r'"method":\s*"([^"]*)"', lines.read()))
        yield Path(run).parent.name, selectors, methods


def test_the_labels_of_committed_results_are_unchanged():
    runs = list(_committed_runs())
    assert len(runs) >= 10  # results/study/*: every regime
    for regime, selectors, methods in runs:
        labels = [make_selector(name).label for name in selectors]
        assert len(set(labels)) == len(labels), regime
        # the recorded methods, name for name (a regime being extended holds a part)
        assert methods <= set(labels) and methods, regime
        for name, label in zip(selectors, labels, strict=True):
            # An instance built with the same options: the same label, but for options the
            # name gives at their default value ("geoaac[k_min=4,alpha=1.5]"), which it omits.
            selector = make_selector(name)
            again = type(selector)(**selector._constructor_options)
            options = parse_selector_name(name)[1]
            if set(again.label_options) == set(options):
                assert again.label == label, (regime, name)
            else:
                assert set(again.label_options) < set(options), (regime, name)


def test_an_option_of_the_wrong_type_names_the_option_and_the_type():
    with pytest.raises(
        ValueError,
        match=r"selector 'geoaac\[k_min=abc\]': k_min must be an integer >= 1, got 'abc'",
    ):
        make_selector("geoaac[k_min=abc]")
    with pytest.raises(ValueError, match=r"alpha must be a .*number.*got 'fast'"):
        make_selector("geoaac[alpha=fast]")
    with pytest.raises(
        ValueError, match=r"your own HorizonSelector subclass as 'package\.module:Class'"
    ):
        make_selector("nope")
