"""A variant that is another rule in a regime is not run there: ``geoaac-latency`` under hold
latency (or none) decides as GeoAAC, chunk for chunk, so a sweep that runs both runs GeoAAC
once, says so in one line, and keeps the variant out of the report and its Holm family."""

from __future__ import annotations

import pytest
from tiny_policies import saved_random_policy

from geoaac_gym.harness.report import baseline_comparisons
from geoaac_gym.harness.sweep import (
    SweepSpec,
    control_selectors,
    format_success_counts,
    run_sweep,
    work_units,
)
from geoaac_gym.selectors import GeoAAC, GeoAACLatency, make_selector
from geoaac_gym.tasks import Latency

HOLD, ASYNC, PLAIN = (
    "metaworld/reach-v3@delay-4",
    "metaworld/reach-v3@async-4",
    "metaworld/reach-v3",
)
STEPS = 20

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize(
    ("name", "latency", "same"),
    [
        ("geoaac-latency", None, "geoaac"),
        ("geoaac-latency", Latency(4, "hold"), "geoaac"),
        ("geoaac-latency", Latency(0, "async"), "geoaac"),
        ("geoaac-latency[k_min=6]", Latency(4, "hold"), "geoaac[k_min=6]"),
        ("geoaac-latency[motion_bound=false]", None, "geoaac-nomotion"),
        ("geoaac-latency", Latency(4, "async"), None),
        ("geoaac-latency", Latency(4, "rtc"), None),
        ("geoaac", Latency(4, "hold"), None),
        ("fixed-8", None, None),
    ],
)
def test_a_strategy_says_which_rule_it_is_under_a_latency(name, latency, same) -> None:
    assert make_selector(name).same_rule_as(latency) == same
    if same is not None:  # the label of the rule it names is that rule's own
        assert make_selector(same).label == same


def test_the_variant_is_geoaac_decision_for_decision_where_it_says_so() -> None:
    """What ``same_rule_as`` claims holds: bound to a hold timeline, GeoAACLatency and
    GeoAAC choose the same horizons."""
    import numpy as np

    from geoaac_gym import ChunkPrediction
    from geoaac_gym.execution import ExecutionContext

    rng = np.random.default_rng(0)
    variant, rule = GeoAACLatency(k_min=2), GeoAAC(k_min=2)
    variant.bind(ExecutionContext(chunk_size=16, inference_delay=4, delay_mode="hold"))
    for _ in range(20):
        pred = ChunkPrediction(rng.normal(size=(16, 4)), velocities=rng.normal(size=(8, 16, 4)))
        assert variant.select(pred).horizon == rule.select(pred).horizon


def test_the_spec_leaves_out_the_pairs_of_a_rule_it_runs_under_another_label() -> None:
    selectors = ["geoaac", "geoaac-latency", "shuffled[of=geoaac]", "shuffled[of=geoaac-latency]"]
    spec = SweepSpec("ckpt", [HOLD, ASYNC, PLAIN], selectors, episodes=3)
    assert spec.same_rules == {
        (HOLD, "geoaac-latency"): "geoaac",
        (PLAIN, "geoaac-latency"): "geoaac",
        (HOLD, "shuffled[of=geoaac-latency]"): "shuffled[of=geoaac]",
        (PLAIN, "shuffled[of=geoaac-latency]"): "shuffled[of=geoaac]",
    }
    assert spec.total_episodes == (3 * 4 - 4) * 3
    units = {(u.task, u.method) for u in work_units(spec)}
    assert units == {(t, m) for t in (HOLD, ASYNC, PLAIN) for m in spec.methods} - set(
        spec.same_rules
    )
    done = {
        (t, m, i): {"horizons": [4, 8]}
        for t in (HOLD, ASYNC, PLAIN)
        for m in spec.methods
        for i in range(3)
    }
    assert set(control_selectors(spec, done)) == {
        (t, c) for t in (HOLD, ASYNC, PLAIN) for c in selectors[2:]
    } - set(spec.same_rules)  # fmt: skip


def test_a_variant_whose_rule_the_sweep_does_not_run_is_refused() -> None:
    with pytest.raises(ValueError, match=r"'geoaac-latency' is the same rule as 'geoaac' on "
                       r"metaworld/reach-v3@delay-4 \(under hold latency \(@delay-4\)\): add "
                       r"'geoaac' to the selectors"):  # fmt: skip
        SweepSpec("ckpt", [HOLD], ["geoaac-latency"], episodes=2)
    SweepSpec("ckpt", [ASYNC], ["geoaac-latency"], episodes=2)  # there it is its own rule


def test_the_sweep_runs_the_rule_once_says_so_and_the_report_tests_it_once(tmp_path, capsys):
    policy = saved_random_policy(tmp_path / "policy")
    selectors = ["fixed-4", "geoaac", "geoaac-latency", "shuffled[of=geoaac]"]
    spec = SweepSpec(str(policy), [HOLD], selectors, episodes=2, max_episode_steps=STEPS)
    episodes = run_sweep(spec, tmp_path / "run")
    err = capsys.readouterr().err
    assert err.count("geoaac-latency") == 1, err  # one line, and why
    assert (
        "not running geoaac-latency on metaworld/reach-v3@delay-4: under hold latency (@delay-4) "
        "it is the same rule as geoaac, which this sweep runs"
    ) in err
    assert {e["method"] for e in episodes} == {"fixed-4", "geoaac", "shuffled[of=geoaac]"}
    assert len(episodes) == spec.total_episodes == 3 * 2
    assert "geoaac-latency" not in format_success_counts(spec, episodes)  # no empty column
    rows = baseline_comparisons(episodes)["rows"]
    assert {r["method"] for r in rows} == {"geoaac"}  # no "(ours)" rows, no extra Holm test
    again = run_sweep(spec, tmp_path / "run")  # a rerun: nothing left to run
    assert again == episodes
