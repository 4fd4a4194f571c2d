"""``geoaac_gym.harness.calibration``: the statistics against brute force and SciPy, the fidelity gate,
the stage-wise decomposition, one small ``geoaac-gym analyze calibration`` run, and the
calibration check (issue 16): variance shares and ρ by hand, one small ``calibration-check`` run."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as scipy_stats

from geoaac_gym import cli
from geoaac_gym.geometry import prefix_geometry, temporal_weights
from geoaac_gym.harness import calibration, stats
from geoaac_gym.harness.calibration import (
    CalibrationConfig,
    average_ranks,
    bootstrap_counts,
    bootstrap_spearman,
    check,
    chunk_fidelity_errors,
    leave_one_out_variance,
    normalized_local_variation,
    percentile_ci,
    pooled_scale,
    select_decisions,
    spearman_by_column,
)
from geoaac_gym.types import ChunkBatch

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def brute_force_loo(actions: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """R_k^{(o,i)} by the definition: loops over o, i, k."""
    obs, count, horizon, dim = actions.shape
    out = np.empty((obs, count, horizon))
    standard = actions / scale
    for o in range(obs):
        for i in range(count):
            others = np.delete(standard[o], i, axis=0)  # (N-1, H, D)
            for k in range(1, horizon + 1):
                prefixes = others[:, :k].reshape(count - 1, -1)
                mean = prefixes.mean(axis=0)
                out[o, i, k - 1] = ((prefixes - mean) ** 2).sum() / ((count - 1) * k * dim)
    return out


# --- the reference uncertainty ---------------------------------------------------------------


def test_leave_one_out_variance_by_hand():
    # One observation, N = 3 samples, H = 2 steps, D = 1, unit scale.
    a = np.array([[0.0, 0.0], [2.0, 4.0], [4.0, 2.0]]).reshape(1, 3, 2, 1)
    r = leave_one_out_variance(a, np.ones(1))[0]
    # Leave out sample 0: {2, 4} at step 1 -> mean 3, SS 2, R_1 = 2 / (2·1·1) = 1; step 2
    # {4, 2} adds SS 2 -> R_2 = 4 / (2·2·1) = 1.
    # Leave out sample 1: {0, 4}: SS 8 -> R_1 = 4; {0, 2}: SS 2 -> R_2 = 10 / 4 = 2.5.
    # Leave out sample 2: {0, 2}: SS 2 -> R_1 = 1; {0, 4}: SS 8 -> R_2 = 2.5.
    np.testing.assert_allclose(r, [[1.0, 1.0], [4.0, 2.5], [1.0, 2.5]], rtol=1e-12)
    # Scaling by σ = 2 divides every squared deviation by 4.
    np.testing.assert_allclose(leave_one_out_variance(a, np.full(1, 2.0))[0], r / 4, rtol=1e-12)


def test_leave_one_out_variance_matches_brute_force():
    rng = np.random.default_rng(0)
    actions = rng.normal(size=(4, 5, 6, 3)) * [1.0, 10.0, 0.1] + 3.0
    scale = pooled_scale(actions)
    np.testing.assert_allclose(
        leave_one_out_variance(actions, scale), brute_force_loo(actions, scale), rtol=1e-10
    )
    # Default scale is the pooled one; the pooled one is the per-dim population std.
    np.testing.assert_allclose(
        leave_one_out_variance(actions), leave_one_out_variance(actions, scale)
    )
    np.testing.assert_allclose(scale, actions.reshape(-1, 3).std(axis=0))


def test_pooled_scale_and_bad_input():
    actions = np.zeros((2, 3, 4, 2))
    actions[..., 0] = np.arange(4)
    np.testing.assert_allclose(pooled_scale(actions), [np.arange(4).std(), 1.0])  # σ = 0 -> 1
    r = leave_one_out_variance(actions)
    assert np.isfinite(r).all() and (r[..., :] >= 0).all()
    with pytest.raises(ValueError, match="N >= 3 samples, got N=2"):
        leave_one_out_variance(np.zeros((1, 2, 4, 1)))
    with pytest.raises(ValueError, match=r"shape \(O, N, H, D\)"):
        leave_one_out_variance(np.zeros((2, 3, 4)))
    with pytest.raises(ValueError, match="scale must hold 1 positive"):
        leave_one_out_variance(np.zeros((1, 3, 4, 1)), np.zeros(1))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    log_c=st.floats(-4, 4),
    shift=st.floats(-10, 10),
    count=st.integers(3, 6),
)
def test_standardised_reference_is_scale_and_order_invariant(seed, log_c, shift, count):
    """Scaling all actions by c > 0 (and shifting them) leaves the standardised R unchanged,
    and permuting the samples permutes R with them (R_i depends on the others as a set)."""
    rng = np.random.default_rng(seed)
    actions = rng.normal(size=(2, count, 4, 3))
    base = leave_one_out_variance(actions)
    scaled = leave_one_out_variance(np.exp(log_c) * actions + shift)
    np.testing.assert_allclose(scaled, base, rtol=1e-7, atol=1e-12)
    perm = rng.permutation(count)
    np.testing.assert_allclose(
        leave_one_out_variance(actions[:, perm]), base[:, perm], rtol=1e-10, atol=1e-14
    )


# --- rank statistics -------------------------------------------------------------------------


def test_average_ranks_and_spearman_match_scipy_with_ties():
    rng = np.random.default_rng(1)
    x = rng.integers(0, 5, size=(30, 4, 3)).astype(float)  # many ties
    y = rng.normal(size=(30, 4, 3)) + 0.3 * x
    y[:, 0, 0] = np.round(y[:, 0, 0])  # ties on both sides
    np.testing.assert_array_equal(average_ranks(x, axis=0), scipy_stats.rankdata(x, axis=0))
    np.testing.assert_array_equal(average_ranks(x, axis=1), scipy_stats.rankdata(x, axis=1))
    rho = spearman_by_column(x, y)
    assert rho.shape == (4, 3)
    for i in range(4):
        for j in range(3):
            expected = scipy_stats.spearmanr(x[:, i, j], y[:, i, j]).statistic
            assert rho[i, j] == pytest.approx(expected, abs=1e-12)
    # Broadcasting: one y column against several x columns.
    np.testing.assert_allclose(
        spearman_by_column(x, y[:, :1, :]), spearman_by_column(x, y[:, [0] * 4])
    )
    # A constant column has no rank correlation.
    x[:, 0, 0] = 1.0
    assert np.isnan(spearman_by_column(x, y)[0, 0])


def test_numpy_fallback_ranks(monkeypatch):
    rng = np.random.default_rng(2)
    x = rng.integers(0, 4, size=(12, 5)).astype(float)
    with_scipy = stats.rank_columns(x)
    monkeypatch.setattr(stats, "scipy_rankdata", lambda: None)
    np.testing.assert_array_equal(stats.rank_columns(x), with_scipy)


def test_bootstrap_spearman_equals_spearman_of_the_resamples():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(15, 3, 4))
    x[:5, 0, 0] = 0.0  # ties in the original data too
    y = rng.normal(size=(15, 3, 1)) + x[:, :, :1]
    counts = bootstrap_counts(15, 20, seed=7)
    boot = bootstrap_spearman(x, y, counts, block_elements=200)  # several blocks
    assert boot.shape == (20, 3, 4)
    for b in range(20):
        index = np.repeat(np.arange(15), counts[b])
        np.testing.assert_allclose(boot[b], spearman_by_column(x[index], y[index]), atol=1e-12)
    # All-ones counts: the plain estimate.
    ones = np.ones((1, 15), dtype=int)
    np.testing.assert_allclose(
        bootstrap_spearman(x, y, ones)[0], spearman_by_column(x, y), atol=1e-12
    )


def test_bootstrap_interval_contains_the_estimate_and_is_reproducible():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(80, 8, 5))
    y = x + rng.normal(size=(80, 8, 5))
    point = spearman_by_column(x, y).mean(axis=0)

    def interval(seed):
        boot = bootstrap_spearman(x, y, bootstrap_counts(80, 300, seed)).mean(axis=1)
        return percentile_ci(boot)

    low, high = interval(11)
    assert ((low <= point) & (point <= high)).all()
    assert (high - low > 0).all() and (high - low < 0.5).all()
    again = interval(11)
    np.testing.assert_array_equal(again[0], low)
    np.testing.assert_array_equal(again[1], high)
    assert not np.array_equal(interval(12)[0], low)
    np.testing.assert_array_equal(bootstrap_counts(80, 5, 1), bootstrap_counts(80, 5, 1))
    with pytest.raises(ValueError, match="resamples must be an integer >= 1, got 0"):
        bootstrap_counts(80, 0, 1)


# --- geometry and the gate -------------------------------------------------------------------


def test_stagewise_terms_sum_to_the_prefix_geometry():
    rng = np.random.default_rng(5)
    v = rng.normal(size=(3, 2, 8, 16, 4))
    times = np.arange(8) / 8
    c = normalized_local_variation(v, times)
    assert c.shape == (3, 2, 7, 16)
    np.testing.assert_allclose(c.sum(axis=-2), prefix_geometry(v, times), rtol=1e-12)
    w = temporal_weights(8)
    np.testing.assert_allclose(
        (w[:, None] * c).sum(axis=-2), prefix_geometry(v, times, weights=w), rtol=1e-12
    )


def fake_batch(rng: np.random.Generator, rows: int = 3) -> ChunkBatch:
    """An exact Euler trace: actions = noise + Σ_t (1/T) v_t."""
    noise = rng.normal(size=(rows, 16, 4))
    velocities = rng.normal(size=(rows, 8, 16, 4))
    actions = noise.copy()
    for t in range(8):
        actions = actions + velocities[:, t] / 8
    return ChunkBatch(actions, velocities=velocities, times=np.arange(8) / 8, noise=noise)


def test_fidelity_gate_refuses_a_corrupted_trace():
    rng = np.random.default_rng(6)
    good = fake_batch(rng)
    assert chunk_fidelity_errors(good).max() <= 1e-12
    actions = good.actions.copy()
    actions[1, 5, 2] += 1e-6
    bad = ChunkBatch(actions, velocities=good.velocities, times=good.times, noise=good.noise)
    errors = chunk_fidelity_errors(bad)
    assert errors[1] == pytest.approx(1e-6, rel=1e-3) and errors[[0, 2]].max() <= 1e-12
    # The per-observation gate of run_calibration: (O, N) arrays, an observation is refused
    # when any of its chunks fails.
    obs_errors = calibration.trace_errors(
        bad.actions.reshape(1, 3, 16, 4),
        bad.velocities.reshape(1, 3, 8, 16, 4),
        np.arange(8) / 8,
        bad.noise.reshape(1, 3, 16, 4),
    )
    assert obs_errors.shape == (1,) and obs_errors[0] > 1e-9


# --- observation selection and config --------------------------------------------------------


def test_select_decisions_spreads_over_episodes_and_phases():
    chosen = select_decisions([10, 10, 10, 10], 20)
    assert len(set(chosen)) == 20
    for e in range(4):
        assert [d for ep, d in chosen if ep == e] == [1, 3, 5, 7, 9]
    # A short episode gives what it has; the others make up the rest.
    chosen = select_decisions([2, 30], 10)
    assert sorted(d for e, d in chosen if e == 0) == [0, 1] and len(chosen) == 10
    with pytest.raises(ValueError, match="count 5 exceeds the 4 decisions"):
        select_decisions([2, 2], 5)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("observations", 2, "observations must be an integer >= 3, got 2"),
        ("samples", 2, "samples must be an integer >= 3, got 2"),
        ("bootstrap", 0, "bootstrap must be an integer >= 1, got 0"),
        ("fidelity_tol", -1.0, "fidelity_tol must be a finite number >= 0.0, got -1.0"),
        ("episodes", 0, "episodes must be an integer >= 1, got 0"),
    ],
)
def test_config_names_the_bad_value(field, value, message):
    with pytest.raises(ValueError, match=message):
        CalibrationConfig("metaworld-mt10", ["metaworld/reach-v3"], **{field: value})


def test_analyze_traces_on_synthetic_calibrated_traces():
    """Traces whose late actions are both noisier across samples and more curved in
    denoising: U tracks R, so ρ > 0 at long prefixes, and the result has every key."""
    rng = np.random.default_rng(8)
    obs, count, steps, horizon, dim = 24, 6, 4, 5, 2
    level = rng.uniform(0.1, 2.0, size=(obs, 1, 1, 1))  # per-observation uncertainty
    actions = level * rng.normal(size=(obs, count, horizon, dim))
    velocities = rng.normal(size=(obs, count, steps, horizon, dim)) * 0.1 + 1.0
    velocities[:, :, 1:] += np.abs(actions)[:, :, None] * rng.normal(size=(1, 1, steps - 1, 1, 1))
    result = calibration.analyze_traces(actions, velocities, bootstrap=50, seed=1)
    assert result["fig3"]["U"]["value"].shape == (horizon,)
    assert result["fig3"]["U"]["value"][-1] > 0.3
    assert result["fig5a"]["mean_c_H"]["value"].shape == (steps - 1,)
    assert result["fig5a"]["rho"].shape == (steps - 1, horizon)
    diff = result["fig5b"]["difference"]
    np.testing.assert_allclose(
        diff["value"], result["fig3"]["U_tilde"]["value"] - result["fig3"]["U"]["value"]
    )
    for entry in (result["fig3"]["U"], result["fig5a"]["rho_at_H"], diff):
        assert (entry["ci_low"] <= entry["ci_high"]).all()
    # Within groups: one group of all observations is the pooled estimate.
    grouped = calibration.analyze_traces(
        actions, velocities, bootstrap=5, seed=1, groups=["a"] * 12 + ["b"] * 10 + ["c"] * 2
    )["within_group"]
    assert grouped["groups"] == 2 and set(grouped["per_group"]) == {"a", "b"}
    np.testing.assert_allclose(
        grouped["per_group"]["a"]["U"],
        spearman_by_column(
            prefix_geometry(velocities[:12]), leave_one_out_variance(actions[:12], result["scale"])
        ).mean(axis=0),
    )
    whole = calibration.analyze_traces(actions, velocities, bootstrap=5, groups=["a"] * obs)
    np.testing.assert_allclose(whole["within_group"]["U"], result["fig3"]["U"]["value"])
    with pytest.raises(ValueError, match="O >= 3, got O=2"):
        calibration.analyze_traces(actions[:2], velocities[:2])


# --- end to end ------------------------------------------------------------------------------


def test_cli_end_to_end_small_run(tmp_path, capsys):
    out = tmp_path / "calib"
    argv = ["analyze", "calibration", "--task", "metaworld/reach-v3", "--task", "metaworld/push-v3"]
    argv += ["--observations", "6", "--samples", "4", "--episodes", "2", "--bootstrap", "40"]
    argv += ["--max-episode-steps", "120", "--quiet", "--out", str(out)]
    assert cli.main(argv) == 0
    stdout = capsys.readouterr().out
    assert "rho(U) [95% CI]" in stdout and "0 refused" in stdout
    result = json.loads((out / "calibration.json").read_text())
    for key in (
        "command", "config", "git", "versions", "policy", "k", "t", "fig3", "fig5a", "fig5b",
        "fidelity", "observations", "rollouts", "timings", "counts", "scale", "cache",
    ):  # fmt: skip
        assert key in result, key
    assert result["command"] == ["geoaac-gym", *argv]
    assert result["k"] == list(range(1, 17)) and result["t"] == list(range(7))
    assert (
        len(result["fig3"]["U"]["value"]) == 16 and len(result["fig5a"]["rho_at_H"]["ci_low"]) == 7
    )
    assert result["counts"]["observations_used"] == 6 and result["fidelity"]["max_error"] <= 1e-9
    assert [o["task"] for o in result["observations"]] == ["metaworld/reach-v3"] * 3 + [
        "metaworld/push-v3"
    ] * 3
    for name in calibration.FIGURES.values():
        assert (out / name).stat().st_size > 1000, name
    # The rollouts are evaluate's episodes for the same seed and fixed horizon.
    from geoaac_gym.harness.evaluation import evaluate
    from geoaac_gym.policies import load

    records = evaluate(
        load("metaworld-mt10"), "metaworld/push-v3", "fixed-8", seed=3000,
        episode_ids=[0, 1], max_episode_steps=120,
    ).records  # fmt: skip
    rollouts = result["rollouts"]["metaworld/push-v3"][:2]
    assert [(r["decisions"], r["length"], r["success"]) for r in rollouts] == [
        (r.inferences, r.length, r.success) for r in records
    ]

    # A rerun loads the traces from the cache and gives the same numbers.
    assert cli.main(argv) == 0
    again = json.loads((out / "calibration.json").read_text())
    assert again["cache"]["tasks_loaded"] == ["metaworld/reach-v3", "metaworld/push-v3"]
    assert again["fig3"] == result["fig3"] and again["fig5a"] == result["fig5a"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--observations", "2"], "--observations must be an integer >= 3, got 2"),
        (["--samples", "1"], "--samples must be an integer >= 3, got 1"),
        (["--bootstrap", "0"], "--bootstrap must be an integer >= 1, got 0"),
        (["--suite", "nonsense"], "unknown suite 'nonsense'"),
        (
            ["--policy", "no-such-policy"],
            "no bundled policy or checkpoint directory 'no-such-policy'",
        ),
        (["--fidelity-tol", "-1"], "--fidelity-tol must be a finite number >= 0.0, got -1.0"),
        (["--observations", "5"], r"at least the number of tasks \(10\)"),
    ],
)
def test_cli_rejects_bad_arguments(tmp_path, capsys, extra, message):
    assert cli.main(["analyze", "calibration", "--out", str(tmp_path), *extra]) == 2
    assert __import__("re").search(message, capsys.readouterr().err)


def test_analyze_needs_an_analysis(capsys):
    assert cli.main(["analyze"]) == 2
    assert "ANALYSIS" in capsys.readouterr().err


# --- the calibration check (issue 16) --------------------------------------------------------


def brute_force_anova(k50: np.ndarray) -> tuple[float, float]:
    """η² and ICC(1) by the textbook sums of squares, with loops."""
    obs, count = k50.shape
    grand = sum(sum(row) for row in k50) / (obs * count)
    ss_between = ss_within = 0.0
    for row in k50:
        mean = sum(row) / count
        ss_between += count * (mean - grand) ** 2
        ss_within += sum((x - mean) ** 2 for x in row)
    ms_between, ms_within = ss_between / (obs - 1), ss_within / (obs * (count - 1))
    eta2 = ss_between / (ss_between + ss_within)
    return eta2, (ms_between - ms_within) / (ms_between + (count - 1) * ms_within)


def test_variance_share_by_hand():
    # k50 constant within each observation: all of the variance lies between them.
    share = check.variance_share(np.array([[3, 3, 3, 3], [8, 8, 8, 8], [5, 5, 5, 5]]))
    assert share["eta2"] == 1.0 and share["icc1"] == 1.0 and share["within_share"] == 0.0
    # The same multiset in every observation (equal means): none of it does.
    share = check.variance_share(np.array([[2, 5, 9], [9, 2, 5], [5, 9, 2]]))
    assert share["eta2"] == 0.0 and share["within_share"] == 1.0
    assert share["icc1"] == pytest.approx(-1 / 2)  # MS_B = 0: -MS_W / ((N - 1) MS_W)
    # Means 3 and 7 (between variance 4), ±1 within (within variance 1): η² = 4 / 5;
    # MS_B = SS_B/(O-1) = 16, MS_W = SS_W/(O(N-1)) = 4/2 = 2, ICC(1) = (16-2)/(16+1·2).
    share = check.variance_share(np.array([[2, 4], [6, 8]]))
    assert (share["total_variance"], share["between_variance"], share["within_variance"]) == (
        5.0, 4.0, 1.0,
    )  # fmt: skip
    assert share["eta2"] == pytest.approx(0.8) and share["icc1"] == pytest.approx(14 / 18)
    # k50 constant everywhere: nothing to split.
    assert np.isnan(check.variance_share(np.full((3, 4), 7))["eta2"])
    with pytest.raises(ValueError, match=r"k50 must have shape \(O, N\)"):
        check.variance_share(np.arange(4))


def test_variance_share_matches_the_sums_of_squares_and_its_bootstrap():
    rng = np.random.default_rng(1)
    k50 = rng.integers(1, 17, size=(7, 5)) + rng.integers(0, 6, size=(7, 1))
    share = check.variance_share(k50)
    eta2, icc1 = brute_force_anova(k50.astype(float))
    assert share["eta2"] == pytest.approx(eta2, rel=1e-12)
    assert share["icc1"] == pytest.approx(icc1, rel=1e-12)
    assert share["total_variance"] == pytest.approx(k50.var(), rel=1e-12)
    # A resample is the matrix with observation o repeated counts[o] times.
    counts = bootstrap_counts(7, 20, seed=3)
    boot = check.bootstrap_share(k50, counts)
    for b in range(20):
        repeated = np.repeat(k50, counts[b], axis=0)
        assert boot[b] == pytest.approx(check.variance_share(repeated)["eta2"], rel=1e-9)
    assert check.bootstrap_share(k50, np.ones((1, 7), dtype=int))[0] == pytest.approx(eta2)


def test_boundary_correlation_on_a_constructed_case():
    reference = np.array([2, 5, 7, 11, 16])
    # Generation 0 and 1 order the observations as the reference does, generation 2 the
    # reverse way, generation 3 is constant (undefined, left out): ρ = (1 + 1 - 1) / 3.
    k50 = np.stack([reference, reference + 1, 17 - reference, np.full(5, 4)], axis=1)
    counts = bootstrap_counts(5, 50, seed=0)
    rho = check.boundary_correlation(k50, reference, counts)
    assert rho["value"] == pytest.approx(1 / 3) and rho["undefined_generations"] == 1
    assert rho["generation_std"] == pytest.approx(np.std([1.0, 1.0, -1.0]))
    # Every resample with >= 2 distinct observations gives ρ = 1/3 as well; the others none.
    distinct = (counts > 0).sum(axis=1)
    assert rho["undefined_resamples"] == int((distinct < 2).sum())
    assert rho["ci_low"] == pytest.approx(1 / 3) and rho["ci_high"] == pytest.approx(1 / 3)
    # A partly matching case against SciPy, with ties in the reference.
    ref = np.array([3, 3, 8, 10, 12, 12])
    k50 = np.array([[1, 4], [2, 4], [5, 1], [4, 9], [9, 9], [16, 2]])
    expected = np.mean([scipy_stats.spearmanr(k50[:, i], ref)[0] for i in range(2)])
    rho = check.boundary_correlation(k50, ref, bootstrap_counts(6, 30, seed=1))
    assert rho["value"] == pytest.approx(expected)
    assert rho["ci_low"] <= rho["ci_high"]
    with pytest.raises(ValueError, match=r"reference must have shape \(6,\)"):
        check.boundary_correlation(k50, ref[:5], bootstrap_counts(6, 3, seed=1))


def test_reference_profile_and_boundaries():
    rng = np.random.default_rng(2)
    actions = rng.normal(size=(3, 5, 6, 2)) * [1.0, 3.0]
    scale = pooled_scale(actions)
    profile = check.reference_profile(actions, scale)
    for o in range(3):
        for k in range(1, 7):
            prefixes = (actions[o, :, :k] / scale).reshape(5, -1)
            expected = ((prefixes - prefixes.mean(axis=0)) ** 2).sum() / (4 * k * 2)
            assert profile[o, k - 1] == pytest.approx(expected, rel=1e-12)
    from geoaac_gym.geometry import boundary

    assert check.reference_boundaries(actions, scale).tolist() == boundary(profile)[0].tolist()
    # Variance only in the last 2 steps: R grows from k = 5 on, all its growth at k = 5.
    late = np.zeros((1, 4, 6, 1))
    late[0, :, 4:, 0] = [[1.0], [-1.0], [2.0], [-2.0]]
    assert check.reference_boundaries(late, np.ones(1)).tolist() == [5]


def test_generation_boundaries_are_the_geoaac_selectors_k50():
    from geoaac_gym import ChunkPrediction
    from geoaac_gym.selectors.geoaac import GeoAAC

    rng = np.random.default_rng(4)
    velocities = rng.normal(size=(2, 3, 8, 16, 4)) * np.linspace(1, 4, 16)[:, None]
    k50 = check.generation_boundaries(velocities)
    raw = check.generation_boundaries(velocities, corrected=False)
    assert k50.shape == (2, 3)
    for o in range(2):
        for i in range(3):
            pred = ChunkPrediction(np.zeros((16, 4)), velocities=velocities[o, i])
            paper = GeoAAC().select(pred).diagnostics["k50"]
            uncorrected = GeoAAC(temporal_correction=False).select(pred).diagnostics["k50"]
            assert (k50[o, i], raw[o, i]) == (paper, uncorrected)


def test_judge_applies_the_preregistered_thresholds():
    assert check.CRITERION["min_between_share"] == 0.5 and check.CRITERION["min_rho"] == 0.3
    assert check.CRITERION["min_rho_ci_low"] == 0.1 and check.CRITERION["min_observations"] == 30
    good = {"value": 0.3, "ci_low": 0.11}
    assert check.judge(30, 0.5, good)["meets"]  # every bound met exactly (≥) or just (>)
    assert not check.judge(29, 0.9, good)["checks"]["observations"]
    assert not check.judge(100, 0.49, good)["checks"]["between_share"]
    assert not check.judge(100, 0.9, {"value": 0.29, "ci_low": 0.2})["checks"]["rho"]
    assert not check.judge(100, 0.9, {"value": 0.5, "ci_low": 0.1})["checks"]["rho_ci_low"]
    assert not check.judge(100, float("nan"), {})["meets"]


def test_check_traces_finds_observation_level_structure():
    # Observation o's traces put all the profile's growth at its own k (the same for every
    # generation; the noise only scales them), and its samples spread from step k on: the
    # share is 1 and every generation ranks the observations as the reference does.
    obs, count, steps, horizon = 6, 4, 4, 16
    rng = np.random.default_rng(5)
    velocities = np.ones((obs, count, steps, horizon, 1))
    actions = np.zeros((obs, count, horizon, 1))
    for o in range(obs):
        k = 3 + 2 * o
        velocities[o, :, :, k - 1 :] *= np.linspace(1, 3, steps)[:, None, None]
        velocities[o] *= rng.uniform(0.5, 2.0, size=(count, 1, 1, 1))
        actions[o, :, k - 1 :, 0] = rng.normal(size=(count, 1)) * 3.0
    result = check.check_traces(actions, velocities, bootstrap=50, groups=list("aaabbb"))
    corrected = result["corrected"]
    within = corrected["within_group"]
    assert within["groups"] == 2 and within["eta2"] == 1.0 and within["rho"] == pytest.approx(1.0)
    assert within["per_group"]["b"]["observations"] == 3
    assert corrected["share"]["eta2"] == 1.0
    assert corrected["rho"]["value"] == pytest.approx(1.0)
    assert corrected["k50"][:, 0].tolist() == [3, 5, 7, 9, 11, 13]
    assert result["reference_k50"].tolist() == [3, 5, 7, 9, 11, 13]
    assert sum(corrected["k50_histogram"]) == obs * count


def test_with_denoising_steps_rebuilds_the_sampler_with_the_same_weights():
    import torch

    from geoaac_gym.policies import FlowMatchingPolicy, FlowPolicyConfig

    policy = FlowMatchingPolicy.init(FlowPolicyConfig(obs_dim=3, action_dim=2, d_model=32))
    fewer = check.with_denoising_steps(policy, 4)
    assert (fewer.denoising_steps, policy.denoising_steps) == (4, 8)
    for (name, a), (_, b) in zip(
        policy.model.state_dict().items(), fewer.model.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    pred = fewer.predict(np.zeros(3), rng=0)
    assert pred.velocities.shape == (4, 16, 2) and pred.times.tolist() == [0, 0.25, 0.5, 0.75]
    assert policy.predict(np.zeros(3), rng=0).velocities.shape == (8, 16, 2)
    with pytest.raises(ValueError, match="denoising_steps must be an integer >= 2"):
        check.with_denoising_steps(policy, 1)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"tasks": ("metaworld/push-v3@shift-0.3",)}, "without '@' perturbations"),
        ({"settings": ()}, "settings must be names of"),
        ({"observations_per_task": 0}, "observations_per_task must be an integer >= 1"),
        ({"samples": 2}, "samples must be an integer >= 3"),
        ({"max_episodes": 2}, r"max_episodes must be an integer >= 4"),
    ],
)
def test_check_config_names_the_bad_value(kwargs, message):
    values = {"tasks": ("metaworld/push-v3",), **kwargs}
    with pytest.raises(ValueError, match=message):
        check.CheckConfig(**values)


def test_calibration_check_end_to_end_small_run(tmp_path, capsys):
    out = tmp_path / "check"
    argv = ["analyze", "calibration-check", "--task", "metaworld/reach-v3"]
    argv += ["--task", "metaworld/push-v3", "--setting", "shift-0.3-failed", "--setting", "steps-4"]
    argv += ["--observations-per-task", "3", "--samples", "4", "--episodes", "1"]
    argv += ["--max-episodes", "3", "--max-episode-steps", "40", "--bootstrap", "30"]
    argv += ["--quiet", "--out", str(out)]
    assert cli.main(argv) == 0
    stdout = capsys.readouterr().out
    assert "| `shift-0.3-failed` |" in stdout and "| `steps-4` | metaworld-mt10, T=4 |" in stdout
    result = json.loads((out / check.RESULT_FILE).read_text())
    assert (out / check.TABLE_FILE).read_text() == check.check_table(result)
    assert result["criterion"] == check.CRITERION and result["command"] == ["geoaac-gym", *argv]
    assert list(result["settings"]) == ["shift-0.3-failed", "steps-4"]
    shift, steps = result["settings"]["shift-0.3-failed"], result["settings"]["steps-4"]
    # Failed only: 40 steps are too few to succeed, and every observation is from such an
    # episode of the perturbed task.
    for s in (shift, steps):
        assert s["counts"]["observations_kept"] == 6 and s["fidelity"]["max_error"] <= 1e-9
        assert not s["verdict"]["meets"] and not s["verdict"]["checks"]["observations"]
        assert {"value", "ci_low", "ci_high"} <= set(s["corrected"]["rho"])
        assert len(s["observations"][0]["k50"]) == 4
    assert {o["task"] for o in shift["observations"]} == {
        "metaworld/reach-v3@shift-0.3", "metaworld/push-v3@shift-0.3",
    }  # fmt: skip
    failed = {
        (t, r["episode"]) for t, rows in shift["rollouts"].items() for r in rows if not r["success"]
    }
    assert {(o["task"], o["episode"]) for o in shift["observations"]} <= failed
    assert steps["policy"]["denoising_steps"] == 4 and shift["policy"]["denoising_steps"] == 8
    assert steps["timings"]["total_s"] > 0 and result["timings"]["total_s"] > 0


def test_calibration_check_rejects_bad_arguments(tmp_path, capsys):
    argv = ["analyze", "calibration-check", "--out", str(tmp_path)]
    assert cli.main([*argv, "--task", "metaworld/push-v3@shift-0.3"]) == 2
    assert "without '@' perturbations" in capsys.readouterr().err
    assert cli.main([*argv, "--observations-per-task", "0"]) == 2
    assert "--observations-per-task must be an integer >= 1, got 0" in capsys.readouterr().err
    assert cli.main([*argv, "--setting", "nonsense"]) == 2
    assert "invalid choice: 'nonsense'" in capsys.readouterr().err
