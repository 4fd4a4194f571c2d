"""GeoAAC's equations (docs/method.md, Eqs. 2-13) against small cases computed by hand.

Every expected number is written out: the comment next to it shows the arithmetic.
``eps=0.0`` is passed where a case needs exact arithmetic (ties at F = 0.5, k_hat = x.5);
elsewhere the default ε = 1e-8 is kept and compared with a relative tolerance of 1e-7.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from geoaac_gym import ActionLayout, geometry
from geoaac_gym.geometry import (
    boundary,
    chunk_motion,
    cumulative_evidence,
    k50_boundary,
    local_variation,
    motion_level,
    motion_lower_bound,
    positive_growth,
    prefix_geometry,
    prefix_motion,
    prefix_velocity_norms,
    relative_growth,
    temporal_weights,
)

RT = dict(rtol=1e-7, atol=0)  # what ε = 1e-8 may move a hand value by, at most
PI = math.pi

# --- Eq. 4: temporal weights ---------------------------------------------------------------


def test_weights_T2_single_transition_is_one():
    np.testing.assert_array_equal(temporal_weights(2), [1.0])


def test_weights_T3_by_hand():
    # s̄ = 1/6, 1/2; raw = (1/6)(5/6)² = 25/216 and (1/2)(1/2)² = 27/216; mean 26/216.
    np.testing.assert_allclose(temporal_weights(3), [25 / 26, 27 / 26], rtol=1e-15)


def test_weights_T4_by_hand():
    # s̄ = 1/8, 3/8, 5/8; raw ×512: 1·49, 3·25, 5·9 = 49, 75, 45; mean 169/3.
    np.testing.assert_allclose(temporal_weights(4), [147 / 169, 225 / 169, 135 / 169], rtol=1e-15)


def test_weights_mean_one_and_edge_cases():
    for steps in (2, 5, 10, 50):
        assert temporal_weights(steps).shape == (steps - 1,)
        assert temporal_weights(steps).mean() == pytest.approx(1.0, abs=1e-14)
    assert temporal_weights(1).shape == (0,)  # T = 1: no transition
    with pytest.raises(ValueError, match="read-only"):
        temporal_weights(3)[0] = 5.0  # the cached array is read-only
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="steps"):
            temporal_weights(bad)


# --- Eq. 2: local variation ----------------------------------------------------------------


def test_local_variation_frobenius_over_prefix_and_dims():
    # T=2, H=3, D=2, τ = (0, 0.5): Δv = [[1,2],[2,4],[0,0]] / 0.5 = [[2,4],[4,8],[0,0]]
    # b_1 = √(4+16) = 2√5, b_2 = √(20+80) = 10, b_3 = 10.
    v = np.zeros((2, 3, 2))
    v[1] = [[1, 2], [2, 4], [0, 0]]
    np.testing.assert_allclose(
        local_variation(v, times=[0.0, 0.5], eps=0.0), [[2 * math.sqrt(5), 10, 10]], rtol=1e-15
    )
    b = local_variation(v, times=[0.0, 0.5])  # ε in the denominator: /(0.5 + 1e-8)
    np.testing.assert_allclose(b, [[2 * math.sqrt(5), 10, 10]], **RT)
    assert b[0, 1] < 10  # ... and it only shrinks


def test_local_variation_non_uniform_times_use_abs_dtau():
    # T=3, H=1: v = 0, 1, 3 at τ = 0, 0.25, 1: b = 1/0.25 = 4, 2/0.75 = 8/3.
    v = np.array([0.0, 1.0, 3.0]).reshape(3, 1, 1)
    expected = [[4.0], [8 / 3]]
    np.testing.assert_allclose(local_variation(v, [0.0, 0.25, 1.0], eps=0.0), expected, rtol=1e-15)
    # openpi/LeRobot convention, same |Δτ|: τ = 1, 0.75, 0.
    np.testing.assert_allclose(local_variation(v, [1.0, 0.75, 0.0], eps=0.0), expected, rtol=1e-15)
    # uniform default τ = t/3 would give 1·3 = 3 and 2·3 = 6 instead
    np.testing.assert_allclose(local_variation(v, eps=0.0), [[3.0], [6.0]], rtol=1e-15)


def test_local_variation_shape_and_bad_times():
    assert local_variation(np.zeros((4, 6, 2))).shape == (3, 6)
    assert local_variation(np.zeros((1, 6, 2))).shape == (0, 6)
    with pytest.raises(ValueError, match="times must have T=4 entries"):
        local_variation(np.zeros((4, 6, 2)), times=[0.0, 1.0])


def test_prefix_velocity_norms():
    v = np.array([[[3.0, 4.0], [0.0, 12.0]]])  # T=1: ‖(3,4)‖ = 5, ‖(3,4,0,12)‖ = 13
    np.testing.assert_array_equal(prefix_velocity_norms(v), [[5.0, 13.0]])


# --- Eqs. 3, 5: prefix geometry ------------------------------------------------------------

# T=4, H=3, D=1; per action i the velocity over t = 0..3:
#   action 1: 0, 2, 2, 0   action 2: 0, 0, 1, 1   action 3: 1, 2, 0, 0
TRACE = np.array([[0, 0, 1], [2, 0, 2], [2, 1, 0], [0, 1, 0]], dtype=float)[..., None]
# Default τ = t/4, |Δτ| = 1/4: Δv·4 per transition = (8, 0, 4), (0, 4, -8), (-8, 0, 0)
#   b^(0) = 8, 8, √80     b^(1) = 0, 4, √80     b^(2) = 8, 8, 8
# Σ_t ‖v^(t)_{1:k}‖: k=1: 0+2+2+0 = 4; k=2: 0+2+√5+1 = 3+√5; k=3: 1+√8+√5+1 = 2+2√2+√5
S1, S2, S3 = 4.0, 3 + math.sqrt(5), 2 + 2 * math.sqrt(2) + math.sqrt(5)
R80 = math.sqrt(80)
U_HAND = [  # Eq. 3, all w = 1: T · Σ_t b / S
    4 * (8 + 0 + 8) / S1,  # = 16
    4 * (8 + 4 + 8) / S2,  # = 80/(3+√5) = 20(3-√5) ≈ 15.279
    4 * (R80 + R80 + 8) / S3,  # ≈ 14.658
]
W = (147 / 169, 225 / 169, 135 / 169)
UT_HAND = [  # Eq. 5 with w_t of T = 4
    4 * (W[0] * 8 + W[1] * 0 + W[2] * 8) / S1,  # = 2256/169 ≈ 13.349
    4 * (W[0] * 8 + W[1] * 4 + W[2] * 8) / S2,  # ≈ 14.266
    4 * (W[0] * R80 + W[1] * R80 + W[2] * 8) / S3,  # ≈ 14.766
]


def test_uncorrected_profile_by_hand():
    assert U_HAND[0] == 16.0 and U_HAND[1] == pytest.approx(20 * (3 - math.sqrt(5)))
    np.testing.assert_allclose(prefix_geometry(TRACE), U_HAND, **RT)
    np.testing.assert_allclose(prefix_geometry(TRACE, eps=0.0), U_HAND, rtol=1e-14)


def test_corrected_profile_by_hand():
    np.testing.assert_allclose(prefix_geometry(TRACE, weights=temporal_weights(4)), UT_HAND, **RT)
    assert UT_HAND[0] == pytest.approx(2256 / 169, rel=1e-15)


def test_temporal_correction_changes_the_boundary():
    # U decreases (16 > 15.28 > 14.66): no positive growth, k50 = H = 3.
    assert k50_boundary(prefix_geometry(TRACE)) == (3, 3.0)
    # Ũ grows: r_2 = Ũ_2/Ũ_1 - 1 ≈ 0.0687, r_3 ≈ 0.0350; F_2 = r_2/(r_2 + r_3) ≈ 0.662 >= 0.5
    # so k_hat = 1 + 0.5/F_2 ≈ 1.755 and k50 = 2.
    r2 = UT_HAND[1] / UT_HAND[0] - 1
    r3 = UT_HAND[2] / UT_HAND[1] - 1
    k_hat = 1 + 0.5 / (r2 / (r2 + r3))
    assert r2 == pytest.approx(0.0687, abs=1e-4) and r3 == pytest.approx(0.0350, abs=1e-4)
    k50, got = k50_boundary(prefix_geometry(TRACE, weights=temporal_weights(4)))
    assert (
        k50 == 2 and got == pytest.approx(k_hat, rel=1e-6) and got == pytest.approx(1.755, abs=1e-3)
    )


def test_profile_uses_abs_dtau_of_non_uniform_and_descending_times():
    # T=3, H=2, D=1, τ = 0, 0.25, 1 (|Δτ| = 1/4, 3/4). Velocities: action 1 = 1, 1, 1;
    # action 2 = 0, 1, 4. b^(0) = (0, 4), b^(1) = (0, 4); S = (3, 1 + √2 + √17).
    v = np.array([[1, 0], [1, 1], [1, 4]], dtype=float)[..., None]
    s2 = 1 + math.sqrt(2) + math.sqrt(17)
    hand = [0.0, 3 * (4 + 4) / s2]
    for times in ([0.0, 0.25, 1.0], [1.0, 0.75, 0.0], [0.5, 0.25, -0.5]):
        np.testing.assert_allclose(prefix_geometry(v, times), hand, **RT)
    # with uniform τ = t/3: b = (0, 3), (0, 9) -> 3 · 12 / s2
    np.testing.assert_allclose(prefix_geometry(v), [0.0, 36 / s2], **RT)
    # corrected, T=3: w = 25/26, 27/26
    np.testing.assert_allclose(
        prefix_geometry(v, [0.0, 0.25, 1.0], temporal_weights(3)),
        [0.0, 3 * (25 / 26 * 4 + 27 / 26 * 4) / s2],
        **RT,
    )


def test_descending_equals_ascending_times_exactly():
    rng = np.random.default_rng(7)
    v = rng.normal(size=(4, 6, 3))
    up = prefix_geometry(v, [0.0, 0.25, 0.5, 1.0], temporal_weights(4))
    down = prefix_geometry(v, [1.0, 0.75, 0.5, 0.0], temporal_weights(4))
    np.testing.assert_array_equal(up, down)
    # openpi's τ = 1 - t/T has the same |Δτ| = 1/T as the default t/T (exact for T = 4)
    np.testing.assert_array_equal(
        prefix_geometry(v, [1.0, 0.75, 0.5, 0.25]), prefix_geometry(v, times=None)
    )


def test_zero_and_constant_velocities_are_finite_with_k50_H():
    for v in (
        np.zeros((5, 6, 3)),
        np.ones((5, 6, 3)),
        np.tile(np.arange(18.0).reshape(6, 3), (5, 1, 1)),
    ):
        for weights in (None, temporal_weights(5)):
            profile = prefix_geometry(v, weights=weights)
            assert np.isfinite(profile).all()
            np.testing.assert_array_equal(profile, 0.0)  # b = 0: no variation between steps
            assert k50_boundary(profile) == (6, 6.0)


def test_single_step_profile_is_zero_and_weights_checked():
    np.testing.assert_array_equal(prefix_geometry(np.ones((1, 4, 2))), np.zeros(4))
    with pytest.raises(ValueError, match=r"weights must have shape \(T-1,\) = \(3,\)"):
        prefix_geometry(np.ones((4, 4, 2)), weights=np.ones(4))
    with pytest.raises(ValueError, match="velocities must have shape"):
        prefix_geometry(np.ones((4, 2)))


def test_scale_invariance_by_hand():
    # Ũ(c·v) = c·N / (c·S + ε): unchanged up to ε. For this trace S >= 4, so for
    # c in [1e-3, 1e3] the relative change is at most 1e-8·1e3/4 = 2.5e-6.
    base = prefix_geometry(TRACE, weights=temporal_weights(4))
    for c in (1e-3, 0.37, 7.3, 1e3):
        scaled = prefix_geometry(c * TRACE, weights=temporal_weights(4))
        np.testing.assert_allclose(scaled, base, rtol=3e-6)
        assert k50_boundary(scaled)[0] == 2


# --- Eqs. 7-10: boundary -------------------------------------------------------------------


def test_relative_and_positive_growth():
    # r_k = (U_k - U_{k-1}) / (|U_{k-1}| + ε): profile 4, 2, 3, 1.5 -> -1/2, 1/2, -1/2
    np.testing.assert_array_equal(relative_growth([4.0, 2.0, 3.0, 1.5], eps=0.0), [-0.5, 0.5, -0.5])
    np.testing.assert_array_equal(positive_growth(np.array([-0.5, 0.5, -0.5])), [0.0, 0.5, 0.0])
    # ε keeps a zero start finite: (1 - 0) / (0 + 1e-8) = 1e8
    np.testing.assert_allclose(relative_growth([0.0, 1.0]), [1e8], rtol=1e-15)
    # |U_{k-1}|: -2 -> -1 is +50%, not -50%
    np.testing.assert_array_equal(relative_growth([-2.0, -1.0], eps=0.0), [0.5])


def test_cumulative_evidence():
    # F_1 = 0, F_k = Σ_{i<=k} e_i / Σ e: e = 1, 0, 3 -> 0, 1/4, 1/4, 1
    np.testing.assert_array_equal(
        cumulative_evidence(np.array([1.0, 0.0, 3.0])), [0, 0.25, 0.25, 1]
    )
    np.testing.assert_array_equal(cumulative_evidence(np.zeros(3)), np.zeros(4))  # no evidence
    np.testing.assert_array_equal(cumulative_evidence(np.zeros(0)), [0.0])  # H = 1
    with pytest.raises(ValueError, match="overflowed"):
        cumulative_evidence(np.array([1.0, np.inf]))


def test_exact_half_gives_k_hat_k():
    # profile 1, 2, 2, 4: r = 1, 0, 1 -> F = 0, 1/2, 1/2, 1. First F_k >= 0.5 is k = 2 with
    # F_2 = 0.5 exactly: k_hat = 2 (not the last k of the plateau, not the first F > 0.5).
    k50, k_hat, F = boundary(np.array([1.0, 2.0, 2.0, 4.0]), eps=0.0)
    np.testing.assert_array_equal(F, [0.0, 0.5, 0.5, 1.0])
    assert (int(k50), float(k_hat)) == (2, 2.0)
    # a longer plateau: profile 1, 2, 2, 2, 4 -> F = 0, .5, .5, .5, 1: still k_hat = 2
    assert k50_boundary(np.array([1.0, 2.0, 2.0, 2.0, 4.0]), eps=0.0) == (2, 2.0)
    # profile 1, 2, 4, 12: r = 1, 1, 2 -> F = 0, 1/4, 1/2, 1 -> k_hat = 3
    assert k50_boundary(np.array([1.0, 2.0, 4.0, 12.0]), eps=0.0) == (3, 3.0)


@pytest.mark.parametrize(
    ("profile", "k_hat", "k50"),
    [
        # 1, 2, 8: r = 1, 3 -> F = 0, 1/4, 1: k = 3, k_hat = 2 + (1/2 - 1/4)/(3/4) = 7/3
        ([1.0, 2.0, 8.0], 7 / 3, 2),
        # 1, 2, 4, 16: r = 1, 1, 3 -> F = 0, .2, .4, 1: k_hat = 3 + (.5 - .4)/.6 = 19/6
        ([1.0, 2.0, 4.0, 16.0], 19 / 6, 3),
        # 1, 5, 6.25: r = 4, 1/4 -> F = 0, 16/17, 1: k = 2, k_hat = 1 + (1/2)/(16/17) = 1 + 17/32
        ([1.0, 5.0, 6.25], 1 + 17 / 32, 2),
        # 4, 2, 3, 1.5: r = -1/2, 1/2, -1/2 -> e = 0, 1/2, 0 -> F = 0, 0, 1, 1: k_hat = 2.5 -> 3
        ([4.0, 2.0, 3.0, 1.5], 2.5, 3),
        # 1, 1, 3, 3: F = 0, 0, 1, 1 -> 2.5 -> 3 (round half up, not to even)
        ([1.0, 1.0, 3.0, 3.0], 2.5, 3),
        # 1, 1, 1, 1, 2, 2: F = 0, 0, 0, 0, 1, 1 -> k_hat = 4.5 -> 5 (round half to even: 4)
        ([1.0, 1.0, 1.0, 1.0, 2.0, 2.0], 4.5, 5),
        # 1, 2, 6, 6: r = 1, 2, 0 -> F = 0, 1/3, 1, 1: k_hat = 2 + (1/6)/(2/3) = 2.25 -> 2
        ([1.0, 2.0, 6.0, 6.0], 2.25, 2),
        # -2, -1, -1: r = 1/2 (|U_{k-1}|), 0 -> F = 0, 1, 1: k_hat = 1.5 -> 2
        ([-2.0, -1.0, -1.0], 1.5, 2),
    ],
)
def test_interpolation_and_round_half_up(profile, k_hat, k50):
    got_k50, got_k_hat = k50_boundary(np.array(profile), eps=0.0)
    assert got_k50 == k50
    assert got_k_hat == pytest.approx(k_hat, rel=1e-15)


def test_half_up_with_default_eps():
    # With one positive step all of F jumps 0 -> 1 at once, so k_hat = (k-1) + 1/2 exactly
    # whatever ε does to r: the half-integer survives ε and goes up.
    assert k50_boundary(np.array([1.0, 1.0, 2.0, 2.0])) == (3, 2.5)
    assert k50_boundary(np.array([0.0, 1.0])) == (2, 1.5)  # r_2 = 1/ε


def test_no_growth_and_H1_give_H():
    assert k50_boundary(np.array([3.0, 2.0, 1.0])) == (3, 3.0)
    assert k50_boundary(np.array([2.0, 2.0, 2.0])) == (3, 3.0)
    assert k50_boundary(np.zeros(5)) == (5, 5.0)
    assert k50_boundary(np.array([7.0])) == (1, 1.0)
    k50, k_hat, F = boundary(np.array([3.0, 2.0, 1.0]))
    np.testing.assert_array_equal(F, np.zeros(3))


def test_boundary_batch_returns_arrays():
    k50, k_hat = k50_boundary(
        np.array([[1.0, 2.0, 8.0], [3.0, 2.0, 1.0], [1.0, 1.0, 3.0]]), eps=0.0
    )
    np.testing.assert_array_equal(k50, [2, 3, 3])
    np.testing.assert_allclose(k_hat, [7 / 3, 3.0, 2.5], rtol=1e-15)


# --- Eq. 11: motion ------------------------------------------------------------------------

ROT = ActionLayout(translation=(), rotation=(0, 1, 2))


def rotations(*axes_angles):
    out = np.zeros((len(axes_angles), 3))
    for row, (axis, angle) in zip(out, axes_angles, strict=True):
        row["xyz".index(axis)] = angle
    return out


def test_net_translation_not_path_length():
    a = np.array([[3.0, 0, 0], [0, 4.0, 0]])  # net (3, 4, 0): 5
    assert chunk_motion(a, ActionLayout()) == pytest.approx(5.0, rel=1e-15)
    back = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, 2.0]])  # net (0, 0, 2): 2, path 4
    assert chunk_motion(back, ActionLayout()) == pytest.approx(2.0, rel=1e-15)
    assert chunk_motion(np.zeros((4, 3)), ActionLayout()) == 0.0


def test_gripper_never_counts():
    a = np.zeros((3, 4))
    a[:, 0] = 1.0  # net x = 3
    plain = chunk_motion(a, ActionLayout(gripper=3))
    a[:, 3] = [1.0, -1.0, 1.0]  # open, close, open: large and toggling
    assert chunk_motion(a, ActionLayout(gripper=3)) == plain == pytest.approx(3.0)
    # ... even with no motion dims at all, and in the GeoAAC bound
    only_gripper = ActionLayout(translation=(), gripper=3)
    assert chunk_motion(a, only_gripper) == 0.0
    assert motion_lower_bound(chunk_motion(a, only_gripper), 16, 4, 3.0) == 16


def test_two_quarter_turns_about_z_compose_to_half_turn():
    a = rotations(("z", PI / 2), ("z", PI / 2))
    assert chunk_motion(a, ROT) == pytest.approx(PI, abs=1e-12)
    # 3 quarter turns: 270° is a 90° rotation the other way; 4: the identity
    assert chunk_motion(rotations(*[("z", PI / 2)] * 3), ROT) == pytest.approx(PI / 2, abs=1e-12)
    assert chunk_motion(rotations(*[("z", PI / 2)] * 4), ROT) == pytest.approx(0.0, abs=1e-7)
    # a single 1.5π about z is π/2 the other way: the angle lies in [0, π]
    assert chunk_motion(rotations(("z", 1.5 * PI)), ROT) == pytest.approx(PI / 2, abs=1e-12)


def test_quarter_turns_about_x_then_y():
    # q_x = (c, c, 0, 0), q_y = (c, 0, c, 0), c = √2/2: q_y ⊗ q_x = (1/2, 1/2, 1/2, -1/2),
    # angle 2·acos(1/2) = 2π/3 — neither the sum of the angles (π) nor ‖Σ rotvec‖ = π/√2.
    a = rotations(("x", PI / 2), ("y", PI / 2))
    assert chunk_motion(a, ROT) == pytest.approx(2 * PI / 3, abs=1e-12)
    assert abs(np.linalg.norm(a.sum(axis=0)) - 2 * PI / 3) > 0.1  # summing rotvecs is wrong
    # The two orders are different rotations: q_x ⊗ q_y = (1/2, 1/2, 1/2, +1/2) ...
    q_x, q_y = geometry.axis_angle_to_quaternion(a)
    np.testing.assert_allclose(
        geometry.quaternion_multiply(q_y, q_x), [0.5, 0.5, 0.5, -0.5], atol=1e-15
    )
    np.testing.assert_allclose(
        geometry.quaternion_multiply(q_x, q_y), [0.5, 0.5, 0.5, 0.5], atol=1e-15
    )
    # ... but of the same angle: R_x R_y = R_y^T (R_y R_x) R_y is conjugate to R_y R_x. Order
    # can only show in the angle from three rotations on (next test).
    assert chunk_motion(a[::-1], ROT) == pytest.approx(2 * PI / 3, abs=1e-12)


def test_rotation_order_matters():
    # x, then y, then z: q_z ⊗ (1/2, 1/2, 1/2, -1/2) = (c, 0, c, 0): 90° about y.
    xyz = rotations(("x", PI / 2), ("y", PI / 2), ("z", PI / 2))
    assert chunk_motion(xyz, ROT) == pytest.approx(PI / 2, abs=1e-12)
    # z, then y, then x: q_x ⊗ q_y ⊗ q_z = (0, c, 0, c): 180° about (x + z)/√2.
    zyx = xyz[::-1]
    assert chunk_motion(zyx, ROT) == pytest.approx(PI, abs=1e-12)
    # the per-prefix angles of x, y, z: π/2, 2π/3, π/2
    np.testing.assert_allclose(prefix_motion(xyz, ROT), [PI / 2, 2 * PI / 3, PI / 2], atol=1e-12)


def test_translation_plus_rotation():
    # the docstring case: net (4, 3, 0) -> 5, plus 0.5 + 0.25 rad about z
    a = np.zeros((2, 7))
    a[:, 0] = [3.0, 1.0]
    a[:, 1] = [0.0, 3.0]
    a[:, 5] = [0.5, 0.25]
    layout = ActionLayout(rotation=(3, 4, 5), gripper=6)
    a[:, 6] = [1.0, -1.0]
    assert chunk_motion(a, layout) == pytest.approx(5.75, rel=1e-14)
    assert isinstance(chunk_motion(a, layout), float)


def test_small_rotations_are_smooth_at_zero():
    q = geometry.axis_angle_to_quaternion(np.array([[0.0, 0.0, 0.0], [1e-12, 0.0, 0.0]]))
    np.testing.assert_allclose(q, [[1, 0, 0, 0], [1, 5e-13, 0, 0]], rtol=1e-12, atol=0)
    assert chunk_motion(rotations(("y", 1e-9), ("y", 2e-9)), ROT) == pytest.approx(3e-9, rel=1e-6)


# --- MS's per-prefix movement --------------------------------------------------------------


def test_prefix_motion_translation_and_toggles():
    # translation x: 1, 1, 0 -> m = 1, 2, 2; gripper 1, -1, 1 toggles twice, but the term is
    # an indicator (the authors' 0.2 * int(any(diff(g[:k])))): +0.2 once, from k = 2 on
    a = np.array([[1.0, 0, 0, 1], [1.0, 0, 0, -1], [0.0, 0, 0, 1]])
    np.testing.assert_allclose(
        prefix_motion(a, ActionLayout(gripper=3)), [1.0, 2.2, 2.2], rtol=1e-15
    )
    # binarised at 0: 0.0 is "open" like -1, 0.3 and 0.5 are both "closed"
    g = np.zeros((4, 4))
    g[:, 3] = [0.5, 0.3, 0.0, -1.0]
    np.testing.assert_allclose(
        prefix_motion(g, ActionLayout(gripper=3)), [0, 0, 0.2, 0.2], rtol=1e-15
    )
    np.testing.assert_array_equal(prefix_motion(g, ActionLayout(gripper=3), toggle_weight=0.0), 0.0)


# --- Eqs. 12-13: motion bound --------------------------------------------------------------


def test_motion_level():
    assert motion_level(1.5, 3.0) == 0.5
    assert motion_level(6.0, 3.0) == 1.0  # q is capped at 1
    assert motion_level(0.0, 3.0) == 0.0
    for alpha in (0.0, -1.0):
        with pytest.raises(ValueError, match="alpha must be > 0"):
            motion_level(1.0, alpha)


@pytest.mark.parametrize(
    ("motion", "horizon", "k_min", "alpha", "expected"),
    [
        (0.0, 16, 4, 3.0, 16),  # q = 0: 4 + 12 = 16
        (1.5, 16, 4, 3.0, 10),  # q = 1/2: 4 + 6 = 10
        (3.0, 16, 4, 3.0, 4),  # q = 1: k_min
        (30.0, 16, 4, 3.0, 4),
        (0.25, 12, 4, 4.0, 12),  # q = 1/16: 4 + (15/16)·8 = 11.5 -> 12 (half up)
        (0.75, 12, 4, 4.0, 11),  # q = 3/16: 4 + (13/16)·8 = 10.5 -> 11 (half up)
        (2.0, 8, 2, 4.0, 5),  # q = 1/2: 2 + 3 = 5
        (1.0, 7, 2, 4.0, 6),  # q = 1/4: 2 + (3/4)·5 = 5.75 -> 6
        (10.0, 16, 0, 3.0, 1),  # k_min clamped up to 1
        (0.0, 16, 40, 3.0, 16),  # k_min clamped down to H
    ],
)
def test_motion_lower_bound(motion, horizon, k_min, alpha, expected):
    assert motion_lower_bound(motion, horizon, k_min, alpha) == expected


def test_motion_lower_bound_batch():
    np.testing.assert_array_equal(
        motion_lower_bound(np.array([0.0, 1.5, 3.0]), 16, 4, 3.0), [16, 10, 4]
    )


# --- numerics at any scale (issue 14) -------------------------------------------------------


def _exact_profile(v, c, weights):
    """Ũ(c·v) = N(v) / (S(v) + ε/c), with N and S computed at scale 1: what the equations
    give in exact arithmetic for the scaled trace, up to rounding."""
    steps = v.shape[0]
    w = np.ones(steps - 1) if weights is None else weights
    numerator = steps * (w[:, None] * local_variation(v)).sum(axis=0)
    denominator = prefix_velocity_norms(v).sum(axis=0)
    return numerator / (denominator + geometry.EPS / c)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the first pass's overflow, recovered
@pytest.mark.parametrize("c", [1e-300, 1e-200, 1e-160, 1e-8, 1.0, 1e160, 1e200, 1e300, 2.0**1000])
def test_profile_is_the_equation_at_any_scale(c):
    # Squares overflow from ~1e154 and lose digits below ~1e-154: the trace is scaled by a
    # power of two first, so the profile is Eq. 5 for c·v, not inf, nan or 0.
    w = temporal_weights(4)
    for weights in (None, w):
        profile = prefix_geometry(c * TRACE, weights=weights)
        assert np.isfinite(profile).all()
        np.testing.assert_allclose(profile, _exact_profile(TRACE, c, weights), rtol=1e-13, atol=0)
    if c >= 1e-8:  # where ε no longer dominates: the same boundary as at scale 1
        assert k50_boundary(prefix_geometry(c * TRACE, weights=w))[0] == 2


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_a_huge_trace_leaves_the_others_of_a_batch_bit_for_bit():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(6, 4, 5, 3))
    alone = [prefix_geometry(v[i]) for i in range(6)]
    mixed = v.copy()
    mixed[2] *= 1e250  # this row is rescaled; the others must not change by a bit
    mixed[4] *= 1e-250
    batch = prefix_geometry(mixed)
    for i in (0, 1, 3, 5):
        np.testing.assert_array_equal(batch[i], alone[i])
    np.testing.assert_array_equal(batch[2], prefix_geometry(mixed[2]))
    np.testing.assert_allclose(batch[2], alone[2], rtol=1e-7)  # ε/1e250: scale-free
    np.testing.assert_array_equal(batch[4], prefix_geometry(mixed[4]))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_velocities_are_a_value_error(bad):
    v = np.ones((4, 5, 3))
    v[2, 3, 1] = bad
    for fn in (prefix_geometry, local_variation, prefix_velocity_norms):
        with (
            pytest.raises(ValueError, match="velocities must be finite"),
            np.errstate(invalid="ignore", over="ignore"),
        ):
            fn(v)
        with (
            pytest.raises(ValueError, match="velocities must be finite, but trace 1"),
            np.errstate(invalid="ignore", over="ignore"),
        ):
            fn(np.stack([np.ones((4, 5, 3)), v]))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_motion_is_exact_at_any_scale_but_not_scale_free():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(8, 7)) * 0.1
    trans = ActionLayout()
    full = ActionLayout(rotation=(3, 4, 5), gripper=6)
    base = chunk_motion(a, trans)
    for c in (1e-200, 1e-160, 1e160, 1e200, 1e300):
        # translation: the norm of the net translation, exactly c times (no 0, no inf)
        assert chunk_motion(c * a, trans) == pytest.approx(c * base, rel=1e-14)
        np.testing.assert_allclose(
            prefix_motion(c * a, trans), c * prefix_motion(a, trans), rtol=1e-14
        )
        # rotation: an angle in [0, π] for any finite rotation vector, never nan
        m = chunk_motion(c * a, full)
        assert np.isfinite(m) and m >= 0.0
        assert np.isfinite(prefix_motion(c * a, full)).all()
    q = geometry.axis_angle_to_quaternion(np.array([[1e200, 0.0, 0.0], [0.0, 3e300, 4e300]]))
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=1e-12)
    # the motion term is in action units on purpose: doubling the actions changes k_motion
    assert motion_lower_bound(chunk_motion(a * 20, trans), 16, 4, 3.0) < motion_lower_bound(
        chunk_motion(a, trans), 16, 4, 3.0
    )


def test_batched_motion_with_an_extreme_chunk_leaves_the_others_bit_for_bit():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(5, 9, 7))
    layout = ActionLayout(rotation=(3, 4, 5), gripper=6)
    alone = [chunk_motion(a[i], layout) for i in range(5)]
    prefixes = [prefix_motion(a[i], layout) for i in range(5)]
    a[1] = 0.0  # a zero chunk takes the careful route
    a[3] *= 1e200
    with np.errstate(over="ignore", invalid="ignore"):
        batch, batch_prefix = chunk_motion(a, layout), prefix_motion(a, layout)
    for i in (0, 2, 4):
        assert batch[i] == alone[i]
        np.testing.assert_array_equal(batch_prefix[i], prefixes[i])
    assert batch[1] == 0.0
