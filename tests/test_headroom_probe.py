"""The probe of a headroom run's decisions (geoaac_gym.harness.headroom_probe) on synthetic
decisions: a label that is a function of a geometry feature is found, one that is not is not,
and the shuffled-label control stays at chance."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geoaac_gym import cli
from geoaac_gym.harness.headroom_probe import PROBE_JSON, PROBE_MD, probe_decisions, probe_markdown

H = 16


def _decision(rng, i, best, reach, k50, q):
    """A decision where horizon ``best`` (4 or 12; the base runs 8 and never wins) succeeds in
    ``reach`` of K = 4 continuations and every other candidate in none; ``best=None``: flat."""
    won = [[int(j < reach) for j in range(4)] if h == best else [0] * 4 for h in (4, 8, 12)]
    features = {
        "t": round(float(rng.random()), 6),
        "delay": 4,
        "mode": "async",
        "geoaac": {
            "profile": rng.random(H).round(6).tolist(),
            "k50": int(k50),
            "k_hat": float(k50) - 0.5 + float(rng.random()),
            "q": q,
        },
        "ms": {"entropy": rng.normal(size=H).tolist(), "k_ent": 3, "k_move": int(rng.integers(8))},
        "sa": {
            "mu_f": rng.random(H).tolist(),
            "mu_b": rng.random(H).tolist(),
            "N_f": int(rng.integers(16)),
            "N_b": int(rng.integers(16)),
        },
    }
    return {
        "task": "a" if i % 2 else "b",
        "episode": i // 4,
        "decision": i % 4,
        "horizons": [4, 8, 12],
        "base_horizon": 8,
        "outcomes": won,
        "base_outcomes": [0] * 4,
        "features": features,
    }


def _decisions(known: bool, n: int = 200, flat: int = 8):
    """``n`` labelled decisions (and ``flat`` without a label): with ``known`` the best horizon
    is 4 where k50 <= 8, else 12, and the gap grows with q; otherwise both are drawn apart
    from every feature."""
    rng = np.random.default_rng(1)
    out = []
    for i in range(n):
        k50, q = int(rng.integers(1, H + 1)), int(rng.integers(4)) / 4
        if known:
            best, reach = (4 if k50 <= 8 else 12), 1 + int(4 * q)
        else:
            best, reach = int(rng.choice([4, 12])), int(rng.integers(1, 5))
        out.append(_decision(rng, i, best, reach, k50, q))
    for i in range(n, n + flat):
        record = _decision(rng, i, None, 0, 8, 0.5)
        record["base_outcomes"] = [0] * 4
        out.append(record)
    return out


def _rows(probe, target):
    return {row["model"]: row for row in probe["targets"][target]["rows"]}


def test_a_label_that_is_a_function_of_the_geometry_is_found():
    probe = probe_decisions(_decisions(known=True), resamples=400)
    assert (probe["decisions"], probe["flat"], probe["analysed"]) == (208, 8, 200)
    assert set(probe["classes"]) == {"4", "12"}
    best, gap = _rows(probe, "best_h"), _rows(probe, "gap")
    geo = best["baseline + geoaac"]
    assert geo["value"] > 0.9 and geo["diff_ci"][0] > 0.2  # the geometry model wins
    chance = best["none"]["value"]  # no features: the chance level of the folds
    assert geo["control_ci"][0] < chance < geo["control_ci"][1]  # the control at chance
    assert gap["baseline + geoaac"]["diff_ci"][0] > 0.1 and gap["baseline"]["value"] < 0.05
    answers = probe["answers"]
    assert answers[0].startswith(
        "Adding GeoAAC's geometry to time, task and latency predicts the oracle's best horizon "
        "better (accuracy"
    )
    assert "predicts the Q gap max_h Q − Q(h_base) better" in answers[3]


def test_a_label_apart_from_the_features_is_not_found():
    probe = probe_decisions(_decisions(known=False), resamples=400)
    best = _rows(probe, "best_h")
    chance = best["none"]["value"]  # no features: the chance level of the folds
    for model in ("baseline + geoaac", "baseline + ms", "baseline + sa"):
        low, high = best[model]["diff_ci"]
        assert low < 0 < high  # no detectable difference
        low, high = best[model]["control_ci"]
        assert low < chance < high  # the shuffled control at chance
    expected = "no detectable difference in predicting the oracle's best horizon, the interval"
    assert f"{expected} bounds it to ±" in probe["answers"][0]
    low, high = _rows(probe, "gap")["baseline + geoaac"]["diff_ci"]
    assert low < 0 < high


def test_the_probe_is_seeded_and_reports_what_it_cannot_answer():
    records = _decisions(known=True, n=24)
    assert probe_decisions(records, resamples=100) == probe_decisions(records, resamples=100)
    for r in records:
        del r["features"]["sa"]
    probe = probe_decisions(records, resamples=100)
    assert _rows(probe, "best_h")["baseline + sa"]["decisions"] == 0
    assert "SA's pointers to time, task and latency: not recorded" in probe["answers"][2]
    assert "| baseline + sa | 0 | n/a | n/a | n/a |" in probe_markdown(probe)
    flat = probe_decisions(records[-8:])
    assert flat["answers"] == ["No decision has a label (all 8 are flat): nothing to probe."]
    with pytest.raises(ValueError, match="no decision records"):
        probe_decisions([])


def test_the_command_writes_the_probe(tmp_path, capsys):
    records = _decisions(known=True, n=24)
    (tmp_path / "decisions.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert cli.main(["headroom", "--probe", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert text == (tmp_path / PROBE_MD).read_text()
    assert text.startswith("# Probe: do the strategies' features predict")
    assert json.loads((tmp_path / PROBE_JSON).read_text()) == probe_decisions(records)
    assert cli.main(["headroom", "--probe", str(tmp_path / "none")]) == 2
    assert "--probe" in capsys.readouterr().err
