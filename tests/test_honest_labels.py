"""Defaults and labels that say what ran: the phase reference's default is the study's tuned
choice and its label names both horizons; a fixed horizon longer than the chunk is refused
(its label would claim a horizon that never ran); a learned rule run on another policy than
its own is named as a transfer in the output and in the report."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from tiny_policies import saved_random_policy

from geoaac_gym.execution import ExecutionContext
from geoaac_gym.harness.report import write_report
from geoaac_gym.harness.sweep import SweepSpec, run_sweep
from geoaac_gym.selectors import Fixed, make_selector, method_spec

REPO = Path(__file__).resolve().parents[1]
REACH = "metaworld/reach-v3"
STEPS = 20

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_the_phase_reference_defaults_to_the_tuned_horizons_and_its_label_names_them() -> None:
    from experiments.study import config

    rule = make_selector("phase-reference")
    assert (rule.near, rule.far) == (12, 4)
    assert rule.label == "phase-reference[far=4,near=12]" == config.TUNED["phase-reference"]
    text = (REPO / "docs" / "results.md").read_text(encoding="utf-8")
    near, far = map(int, re.search(r"phase reference near = (\d+) / far = (\d+)", text).groups())
    assert (rule.near, rule.far) == (near, far)  # the documented tuned choice
    # every configuration says both horizons, whichever the name gave
    assert method_spec("phase-reference[near=4]").label == "phase-reference[far=4,near=4]"
    assert method_spec("phase-reference[far=12,near=4]").label == "phase-reference[far=12,near=4]"
    assert method_spec("phase-reference[near=12,far=4]").label == rule.label


def test_a_fixed_horizon_longer_than_the_chunk_is_refused_where_it_is_bound() -> None:
    message = (
        r"fixed-20 executes h = 20 actions of each chunk, but these chunks hold H = 16: "
        r"write fixed-16 \(the whole chunk\) or a shorter fixed-<h>"
    )
    with pytest.raises(ValueError, match=message):
        Fixed(20).bind(ExecutionContext(chunk_size=16))
    Fixed(16).bind(ExecutionContext(chunk_size=16))
    import geoaac_gym

    with pytest.raises(ValueError, match=message):
        geoaac_gym.make(REACH, selector="fixed-20", chunk_size=16)


def test_a_sweep_refuses_it_before_any_episode_runs(tmp_path) -> None:
    policy = saved_random_policy(tmp_path / "policy")
    spec = SweepSpec(
        str(policy), [REACH], ["fixed-8", "fixed-20"], episodes=2, max_episode_steps=STEPS
    )
    with pytest.raises(ValueError, match=r"selectors: fixed-20 executes h = 20 .* H = 16"):
        run_sweep(spec, tmp_path / "run")
    episodes = tmp_path / "run" / "episodes.jsonl"
    assert not episodes.exists() or not episodes.read_text()


def test_a_learned_rule_on_another_policy_is_named_a_transfer_in_the_output_and_the_report(
    tmp_path, capsys
) -> None:
    policy = saved_random_policy(tmp_path / "policy")
    selectors = ["fixed-8", "geoaac", "learned[path=mt10]"]
    spec = SweepSpec(str(policy), [REACH], selectors, episodes=2, max_episode_steps=STEPS)
    run_sweep(spec, tmp_path / "run")
    err = capsys.readouterr().err
    assert (
        "learned[path=mt10] is a transfer: it was trained on the chunks of the policy "
        f"metaworld-mt10, and runs here on {policy}"
    ) in err
    text = write_report(tmp_path / "run")["report"].read_text(encoding="utf-8")
    assert "| learned[path=mt10] (ours, transfer) |" in text
    assert (
        "**transfer**: these learned rules were trained on another policy than this run's" in text
    )
    assert "`learned[path=mt10]` on the chunks of `metaworld-mt10`" in text
    assert "geoaac (ours, transfer)" not in text and "| geoaac |" in text


def test_the_rule_on_its_own_policy_is_no_transfer() -> None:
    from geoaac_gym.harness.sweep_spec import learned_transfers, sweep_notes

    assert learned_transfers("metaworld-mt10", ["learned[path=mt10]", "geoaac"]) == {}
    notes = sweep_notes(SweepSpec("metaworld-mt10", [REACH], ["learned[path=mt10]"], 2))
    assert notes == []
