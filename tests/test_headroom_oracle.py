"""The oracle reference of a headroom run (geoaac_gym.harness.headroom_oracle): it takes the
argmax of Q computed by hand, its file is reproducible and resumes, and the report pairs it
with the base rule."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from tiny_policies import random_policy, saved_random_policy

from geoaac_gym import cli
from geoaac_gym.harness.env_factory import env_kwargs, make_env
from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.harness.headroom import (
    ORACLE_FILES,
    REPORT_FILE,
    HeadroomConfig,
    read_oracle,
    run_headroom,
)
from geoaac_gym.harness.headroom_analysis import oracle_choice, oracle_summary, oracle_table
from geoaac_gym.harness.headroom_branching import continuation_rng
from geoaac_gym.harness.headroom_oracle import run_oracle
from geoaac_gym.harness.stats import mcnemar_exact, wilson_interval
from geoaac_gym.seeding import policy_rng
from geoaac_gym.types import Decision

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REACH = "metaworld/reach-v3"
ORACLE = ORACLE_FILES.records
#: The tiny run: 2 episodes x 2 candidates x K = 2, short episodes of the random policy.
TINY = {
    "task": REACH,
    "base": "fixed-4",
    "candidates": (2, 4),
    "episodes": 2,
    "continuations": 2,
    "num_samples": 0,
    "max_episode_steps": 24,
}


def tiny_config(out, **changes):
    return HeadroomConfig(out=str(out), **{**TINY, **changes})


@pytest.fixture(scope="module")
def tiny_oracle(tmp_path_factory):
    out = tmp_path_factory.mktemp("oracle") / "run"
    records = run_oracle(tiny_config(out), policy=random_policy(), quiet=True)
    return out, records


# --- the choice, by hand ---------------------------------------------------------------------


def test_the_choice_is_the_argmax_with_the_tie_rule():
    assert oracle_choice([1, 2, 0], [4, 8, 12], base_successes=1) == 8
    assert oracle_choice([2, 2, 2], [4, 8, 12], base_successes=2) is None  # flat: the base
    assert oracle_choice([2, 0, 2], [4, 8, 12], base_successes=1) == 4  # a tie: the smaller
    assert oracle_choice([0, 1], [5, 12], base_successes=2) is None  # the base's own step wins


def _replay(env, policy, seed, chosen, then=None, k=0):
    """Without snapshots: the episode of ``env`` (base fixed-8) reset with ``seed``, its own
    noise, the horizons ``chosen`` at its first decisions; then (with ``then``) that horizon
    and the base rule with continuation k's noise of the next decision. Its success."""
    obs, _ = env.reset(seed=seed)
    rng = policy_rng(seed)

    def step(generator, horizon):
        pred = policy.predict_batch(obs[None], tasks=REACH, rngs=[generator])[0]
        return env.step_with_decision(pred, Decision(horizon))

    info, done = {"success": False}, False
    for horizon in chosen:
        obs, _, terminated, truncated, info = step(rng, horizon)
        done = bool(info["success"] or terminated or truncated)
    if then is not None:
        assert not done
        obs, _, terminated, truncated, info = step(rng, then)
        noise = continuation_rng(seed, len(chosen), k)
        while not (info["success"] or terminated or truncated):
            obs, _, terminated, truncated, info = step(noise, 8)
    return int(info["success"])


def test_the_oracle_takes_the_argmax_of_q_computed_by_hand(tmp_path):
    # The bundled policy at this limit: outcomes that depend on the horizon and the noise,
    # and an oracle that departs from the base (not a vacuous comparison).
    from geoaac_gym.policies import load

    policy, limit = load("metaworld-mt10"), 56
    config = HeadroomConfig(
        REACH,
        str(tmp_path),
        base="fixed-8",
        candidates=(4, 8),
        episodes=1,
        continuations=2,
        num_samples=0,
        max_episode_steps=limit,
    )
    (record,) = run_oracle(config, policy=policy, quiet=True)
    chosen, seed = record["chosen"], record["seed"]
    env = make_env(REACH, "fixed-8", env_kwargs(policy, REACH, max_episode_steps=limit))
    assert record["decisions"] == len(chosen) == len(record["q_values"])
    assert any(h != base for h, base in zip(chosen, record["base_horizons"], strict=True))
    for d in range(len(chosen)):
        by_hand = [[_replay(env, policy, seed, chosen[:d], h, k) for k in range(2)] for h in (4, 8)]
        assert record["q_values"][d] == [np.mean(row) for row in by_hand]
        assert record["q_base"][d] == np.mean(by_hand[1])  # the base runs 8: its own column
        pick = oracle_choice([sum(row) for row in by_hand], [4, 8], sum(by_hand[1]))
        assert chosen[d] == (8 if pick is None else pick)
    assert record["success"] == bool(_replay(env, policy, seed, chosen))
    env.close()
    paired = evaluate(policy, REACH, "fixed-8", episodes=1, seed=1000, max_episode_steps=limit)
    study = paired.records[0]  # the evaluation's episode: the oracle's base run
    assert (record["base_decisions"], record["base_success"]) == (study.inferences, study.success)


# --- files: reproducible, resumable ----------------------------------------------------------


def test_the_same_seeds_give_the_same_file(tiny_oracle, tmp_path):
    out, records = tiny_oracle
    assert [r["episode"] for r in records] == [0, 1]
    assert records[0]["runs"] == records[0]["decisions"] * 4  # 2 candidates x K, base among them
    run_oracle(tiny_config(tmp_path), policy=random_policy(), quiet=True)
    assert (tmp_path / ORACLE).read_bytes() == (out / ORACLE).read_bytes()
    assert len((tmp_path / ORACLE_FILES.timings).read_text().splitlines()) == 2


def test_a_torn_file_resumes(tiny_oracle, tmp_path, capsys):
    out, _ = tiny_oracle
    full = (out / ORACLE).read_bytes()
    first, second = full.splitlines(keepends=True)
    shutil.copy(out / ORACLE_FILES.settings, tmp_path)
    (tmp_path / ORACLE).write_bytes(first + second[: len(second) // 2])
    run_oracle(tiny_config(tmp_path), policy=random_policy(), quiet=True)
    assert (tmp_path / ORACLE).read_bytes() == full
    assert "resuming: 1/2 episodes already done" in capsys.readouterr().err


def test_ctrl_c_keeps_the_finished_episodes(tiny_oracle, tmp_path):
    out, _ = tiny_oracle

    def interrupt(record):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_oracle(tiny_config(tmp_path), policy=random_policy(), quiet=True, on_record=interrupt)
    assert len(read_oracle(tmp_path / ORACLE)) == 1
    run_oracle(tiny_config(tmp_path), policy=random_policy(), quiet=True)
    assert (tmp_path / ORACLE).read_bytes() == (out / ORACLE).read_bytes()


def test_more_episodes_extend_other_settings_are_refused(tiny_oracle, tmp_path):
    out, records = tiny_oracle
    shutil.copytree(out, tmp_path / "run")
    with pytest.raises(ValueError, match=r"headroom oracle run .*--continuations \(2 there, 3"):
        run_oracle(tiny_config(tmp_path / "run", continuations=3), policy=random_policy())
    # --decisions and --num-samples play no part in the oracle.
    same = tiny_config(tmp_path / "run", decisions=9, num_samples=4)
    assert run_oracle(same, policy=random_policy(), quiet=True) == records
    more = run_oracle(tiny_config(tmp_path / "run", episodes=3), policy=random_policy(), quiet=True)
    assert more[:2] == records and more[2]["episode"] == 2
    settings = json.loads((tmp_path / "run" / ORACLE_FILES.settings).read_text())
    assert settings["episodes_done"] == 3 and "decisions" not in settings["settings"]


def test_the_report_puts_the_oracle_next_to_the_headroom(tiny_oracle, tmp_path):
    out, _ = tiny_oracle
    shutil.copytree(out, tmp_path / "run")
    oracle_only = (out / REPORT_FILE).read_text()
    assert oracle_only.startswith("Oracle reference (privileged")
    assert "| metaworld/reach-v3 | 2 | 0/2 = 0.000 [0.000, 0.658] |" in oracle_only
    config = tiny_config(tmp_path / "run", decisions=1, num_samples=0)
    run_headroom(config, policy=random_policy(), quiet=True)
    both = (tmp_path / "run" / REPORT_FILE).read_text()
    assert both.startswith("Headroom of fixed-4") and both.endswith(oracle_only)


def test_the_oracle_summary_is_paired():
    pairs = [(1, 0)] * 6 + [(0, 1)] + [(1, 1)] * 3 + [(0, 0)] * 2  # (oracle, base)
    records = [
        {
            "task": "a" if i % 2 else "b",
            "base": "fixed-8",
            "continuations": 2,
            "success": oracle,
            "base_success": base,
            "decisions": 2,
            "chosen": [8, 4],
            "base_horizons": [8, 8],
            "runs": 8,
        }
        for i, (oracle, base) in enumerate(pairs)
    ]
    summary = oracle_summary(records)
    pooled = summary["rows"][-1]
    assert [row["scope"] for row in summary["rows"]] == ["b", "a", "pooled"]
    assert (pooled["oracle_only"], pooled["base_only"]) == (6, 1)
    assert pooled["p_value"] == mcnemar_exact(6, 1)
    assert pooled["oracle_ci"] == pytest.approx(wilson_interval(9, 12), abs=1e-12)
    assert pooled["gain"] == pytest.approx(5 / 12) and pooled["departures"] == 0.5
    assert "| pooled | 12 | 4/12 = 0.333" in oracle_table(summary)


# --- the command -----------------------------------------------------------------------------


def test_the_command_runs_the_oracle_and_reports(tiny_oracle, tmp_path, capsys):
    out, _ = tiny_oracle
    assert cli.main(["headroom", "--report", str(out)]) == 0
    assert capsys.readouterr().out == (out / REPORT_FILE).read_text()
    policy = saved_random_policy(tmp_path / "policy")
    argv = ["headroom", "--oracle", "--policy", str(policy), "--task", REACH, "--base", "fixed-4"]
    argv += ["--candidates", "2", "4", "--episodes", "1", "--continuations", "1"]
    argv += ["--max-episode-steps", "12", "--out", str(tmp_path / "cli"), "--quiet"]
    assert cli.main(argv) == 0
    assert "| metaworld/reach-v3 | 1 | 0/1" in capsys.readouterr().out
    (record,) = read_oracle(tmp_path / "cli" / ORACLE)
    assert record["method"] == "oracle" and record["continuations"] == 1
    assert not (tmp_path / "cli" / "decisions.jsonl").exists()
    assert cli.main(["headroom", "--report", str(tmp_path / "empty")]) == 2
    assert "no decisions.jsonl (or .gz) there" in capsys.readouterr().err
