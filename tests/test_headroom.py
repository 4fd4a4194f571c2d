"""Counterfactual headroom (geoaac_gym.harness.headroom): branching is exact and paired,
files are reproducible and resume, and the analysis on hand-made Q tables."""

from __future__ import annotations

import itertools
import json
import shutil

import numpy as np
import pytest
from tiny_policies import random_policy, saved_random_policy

from geoaac_gym import cli
from geoaac_gym.harness.env_factory import env_kwargs, make_env
from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.harness.headroom import (
    DECISIONS_FILE,
    REPORT_FILE,
    HeadroomConfig,
    read_decisions,
    run_headroom,
)
from geoaac_gym.harness.headroom_analysis import (
    best_fixed_horizon,
    best_horizon_shares,
    cluster_interval,
    headroom,
    markdown_table,
    split_half_gain,
    summarize,
)
from geoaac_gym.harness.headroom_branching import branch_points, continuation_rng
from geoaac_gym.seeding import policy_rng

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REACH = "metaworld/reach-v3"
#: The tiny run: 2 episodes x 2 decisions x 2 candidates x K = 2, short episodes.
TINY = {
    "task": REACH,
    "base": "fixed-4",
    "candidates": (2, 4),
    "episodes": 2,
    "decisions": 2,
    "continuations": 2,
    "num_samples": 4,
    "max_episode_steps": 40,
}


def tiny_config(out, **changes):
    return HeadroomConfig(out=str(out), **{**TINY, **changes})


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("headroom") / "run"
    records = run_headroom(tiny_config(out), policy=random_policy(), quiet=True)
    return out, records


# --- branching ---------------------------------------------------------------------------------


def _direct_success(policy, task, limit, record, k):
    """The base rule run directly from the record's decision: the episode replayed with its own
    noise up to the decision, then the base's step and the base rule with continuation k's
    noise, without snapshots."""
    env = make_env(task, record["base"], env_kwargs(policy, task, max_episode_steps=limit))
    obs, _ = env.reset(seed=record["seed"])
    rng = policy_rng(record["seed"])

    def predict(generator):
        return policy.predict_batch(obs[None], tasks=task, rngs=[generator])[0]

    for _ in range(record["decision"]):
        obs, *_ = env.step(predict(rng))
    assert env.decision_step().env_steps == record["env_step"]
    obs, _, terminated, truncated, info = env.step(predict(rng))
    assert info["horizon"] == record["base_horizon"]
    noise = continuation_rng(record["seed"], record["decision"], k)
    while not (info["success"] or terminated or truncated):
        obs, _, terminated, truncated, info = env.step(predict(noise))
    env.close()
    return int(info["success"])


def test_the_base_column_is_a_direct_run_of_the_base_rule(tmp_path):
    # The tiny random policy never succeeds; the bundled one does, at about this limit, with
    # outcomes that depend on the noise: the comparison is not vacuous.
    from geoaac_gym.policies import load

    policy, limit = load("metaworld-mt10"), 56
    config = HeadroomConfig(
        REACH,
        str(tmp_path),
        base="fixed-8",
        candidates=(4, 8),
        episodes=2,
        decisions=2,
        continuations=2,
        num_samples=0,
        max_episode_steps=limit,
    )
    records = run_headroom(config, policy=policy, quiet=True)
    assert len(records) == 4
    outcomes = [ok for r in records for ok in r["base_outcomes"]]
    assert set(outcomes) == {0, 1}
    paired = evaluate(policy, REACH, "fixed-8", episodes=2, seed=1000, max_episode_steps=limit)
    for r in records:
        study = paired.records[r["episode"]]  # the evaluation's episode: the same base run
        assert (r["episode_decisions"], r["episode_success"]) == (study.inferences, study.success)
        assert r["horizons"] == [4, 8] and r["base_horizon"] == 8
        assert r["base_outcomes"] == r["outcomes"][1]  # h_base is a candidate: the same runs
        direct = [_direct_success(policy, REACH, limit, r, k) for k in range(2)]
        assert r["base_outcomes"] == direct
        assert r["q_values"] == [np.mean(row) for row in r["outcomes"]]
    assert "geoaac" in records[0]["features"] and "ms" not in records[0]["features"]


def test_async_latency_clamps_the_candidates(tmp_path):
    config = tiny_config(
        tmp_path,
        task=REACH + "@async-4",
        candidates=(1, 8, 16),
        episodes=1,
        decisions=1,
        continuations=1,
        num_samples=0,
    )
    (record,) = run_headroom(config, policy=random_policy(), quiet=True)
    assert record["horizons"] == [5, 8, 12] and record["base_horizon"] == 5
    assert record["runs"] == 3  # fixed-4 runs 5: the first candidate's continuations
    assert record["features"]["delay"] == 4 and record["features"]["mode"] == "async"


def test_a_record_holds_the_features(tiny_run):
    _, records = tiny_run
    assert [(r["episode"], r["decision"]) for r in records] == [
        (e, d)
        for e in range(2)
        for d in branch_points(
            REACH, records[2 * e]["seed"], records[2 * e]["episode_decisions"], 2
        )
    ]
    features = records[0]["features"]
    assert len(features["geoaac"]["profile"]) == 16
    assert {"k50", "k_hat", "q"} <= set(features["geoaac"])
    assert len(features["ms"]["entropy"]) == 16
    assert {"N_f", "N_b", "mu_f", "mu_b"} <= set(features["sa"])
    assert features["t"] == records[0]["env_step"] / 40 and features["phase"] is not None
    assert records[0]["runs"] == 4  # 2 candidates x K = 2, the base's horizon among them


def test_branch_points_are_uniform_and_nested():
    picks = [branch_points(REACH, seed, 10, 3) for seed in range(2000)]
    assert all(len(set(p)) == 3 and list(p) == sorted(p) for p in picks)
    counts = np.bincount([d for p in picks for d in p], minlength=10)
    assert counts.min() > 0.8 * 600 and counts.max() < 1.2 * 600
    for seed in range(50):
        assert set(branch_points(REACH, seed, 10, 3)) <= set(branch_points(REACH, seed, 10, 5))
    assert branch_points(REACH, 0, 2, 5) == (0, 1)
    others = [branch_points("metaworld/push-v3", seed, 10, 3) for seed in range(50)]
    assert others != picks[:50]  # the tasks of a suite share reset seeds, not branch points


# --- files: reproducible, resumable ------------------------------------------------------------


def test_the_same_seeds_give_the_same_file(tiny_run, tmp_path):
    out, _ = tiny_run
    run_headroom(tiny_config(tmp_path), policy=random_policy(), quiet=True)
    assert (tmp_path / DECISIONS_FILE).read_bytes() == (out / DECISIONS_FILE).read_bytes()
    assert (tmp_path / REPORT_FILE).read_text() == (out / REPORT_FILE).read_text()


def test_a_partial_file_resumes(tiny_run, tmp_path, capsys):
    out, _ = tiny_run
    full = (out / DECISIONS_FILE).read_bytes()
    first, second = full.splitlines(keepends=True)[:2]
    shutil.copy(out / "headroom.json", tmp_path)
    (tmp_path / DECISIONS_FILE).write_bytes(first + second[: len(second) // 2])  # a torn line
    run_headroom(tiny_config(tmp_path), policy=random_policy(), quiet=True)
    assert (tmp_path / DECISIONS_FILE).read_bytes() == full
    assert "resuming: 1/4 decisions already done" in capsys.readouterr().err


def test_ctrl_c_loses_nothing(tiny_run, tmp_path):
    out, _ = tiny_run

    def interrupt(record):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_headroom(tiny_config(tmp_path), policy=random_policy(), quiet=True, on_record=interrupt)
    assert len(read_decisions(tmp_path / DECISIONS_FILE)) == 1
    run_headroom(tiny_config(tmp_path), policy=random_policy(), quiet=True)
    assert (tmp_path / DECISIONS_FILE).read_bytes() == (out / DECISIONS_FILE).read_bytes()


def test_more_episodes_extend_other_settings_are_refused(tiny_run, tmp_path):
    out, records = tiny_run
    shutil.copytree(out, tmp_path / "run")
    with pytest.raises(ValueError, match=r"--continuations \(2 there, 3 now\)"):
        run_headroom(tiny_config(tmp_path / "run", continuations=3), policy=random_policy())
    more = run_headroom(
        tiny_config(tmp_path / "run", episodes=3), policy=random_policy(), quiet=True
    )
    assert more[:4] == records and {r["episode"] for r in more[4:]} == {2}
    fresh = tiny_config(tmp_path / "run", episodes=1, decisions=1, continuations=1)
    assert len(run_headroom(fresh, policy=random_policy(), overwrite=True, quiet=True)) == 1
    assert len((tmp_path / "run" / "timings.jsonl").read_text().splitlines()) == 1


def test_the_config_names_bad_values():
    with pytest.raises(ValueError, match="num_samples must be 0"):
        tiny_config("out", num_samples=1)
    with pytest.raises(ValueError, match="candidates must be distinct"):
        tiny_config("out", candidates=(4, 4))
    with pytest.raises(ValueError, match="unknown task"):
        tiny_config("out", task="metaworld/nope-v3")
    assert len(tiny_config("out", task="metaworld-mt10@delay-4").tasks) == 10


# --- the command -------------------------------------------------------------------------------


def test_the_command_runs_and_reports(tiny_run, tmp_path, capsys):
    out, _ = tiny_run
    assert cli.main(["headroom", "--report", str(out)]) == 0
    assert capsys.readouterr().out == (out / REPORT_FILE).read_text()
    policy = saved_random_policy(tmp_path / "policy")
    run = tmp_path / "cli"
    argv = ["headroom", "--policy", str(policy), "--task", REACH, "--base", "fixed-4"]
    argv += ["--candidates", "2", "4", "--episodes", "1", "--decisions", "1"]
    argv += ["--continuations", "1", "--num-samples", "0", "--max-episode-steps", "24"]
    assert cli.main([*argv, "--out", str(run), "--quiet"]) == 0
    assert "| metaworld/reach-v3 | 1 | 1 |" in capsys.readouterr().out
    assert json.loads((run / "headroom.json").read_text())["settings"]["base"] == "fixed-4"
    assert cli.main(["headroom", "--task", REACH]) == 2
    assert "--task and --out are required" in capsys.readouterr().err


# --- the analysis ------------------------------------------------------------------------------


def test_headroom_is_zero_when_q_is_flat():
    for value in (0.0, 1.0):
        outcomes, base = np.full((5, 3, 4), value), np.full((5, 4), value)
        assert headroom(outcomes, base).tolist() == [0.0] * 5
        assert split_half_gain(outcomes, base).tolist() == [0.0] * 5


def test_known_headroom_values():
    outcomes = np.array(
        [
            [[1, 0, 0, 0], [1, 1, 1, 1]],  # Q = (0.25, 1), base 0.5
            [[0, 0, 0, 0], [0, 0, 0, 0]],  # the base is best
            [[1, 1, 0, 0], [0, 0, 1, 1]],  # each candidate wins one half
        ]
    )
    base = np.array([[1, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 0]])
    assert headroom(outcomes, base).tolist() == [0.5, 0.0, 0.5]
    # Halves (0, 1) and (2, 3): candidate 2 wins both and gains 1 - 0.5 on the other; the base
    # is kept (gain 0); the winner of one half scores 0 on the other, where the max said 0.5.
    assert split_half_gain(outcomes, base).tolist() == [0.5, 0.0, 0.0]
    assert best_horizon_shares(outcomes, [4, 8]) == pytest.approx({4: 1 / 3, 8: 2 / 3})
    # Two candidates clamped to one horizon (async latency) count once.
    clamped = np.concatenate([outcomes[:, :1], outcomes], axis=1)
    assert best_horizon_shares(clamped, [5, 5, 8]) == pytest.approx({5: 1 / 3, 8: 2 / 3})


def _records(q_rows, tasks, k=4):
    """Decision records of per-decision (candidate successes, base successes) counts."""
    out = []
    for i, ((cands, base), task) in enumerate(zip(q_rows, tasks, strict=True)):
        out.append(
            {
                "task": task,
                "episode": i // 2,
                "decision": i % 2,
                "base": "fixed-8",
                "candidates": [4, 8],
                "horizons": [4, 8],
                "continuations": k,
                "outcomes": [[int(j < c) for j in range(k)] for c in cands],
                "base_outcomes": [int(j < base) for j in range(k)],
            }
        )
    return out


def test_the_bootstrap_interval_holds_the_estimate():
    rng = np.random.default_rng(0)
    counts = rng.integers(5, size=(40, 3)).tolist()  # successes of 2 candidates and the base
    records = _records([((a, b), c) for a, b, c in counts], ["a"] * 20 + ["b"] * 20)
    summary = summarize(records, resamples=500)
    assert [row["scope"] for row in summary["rows"]] == ["a", "b", "pooled"]
    for row in summary["rows"]:
        low, high = row["headroom_ci"]
        assert low <= row["headroom"] <= high and low < high
        low, high = row["split_half_ci"]
        assert low <= row["split_half"] <= high
    assert summary == summarize(records, resamples=500)  # seeded
    assert "| pooled | 20 | 40 |" in markdown_table(summary)


def test_the_cluster_bootstrap_resamples_episodes():
    # Two episodes: one of many decisions of 0, one of a single 1. Resampling decisions would
    # give a narrow interval around 1/11; resampling episodes gives [0, 1].
    values, clusters = np.r_[np.zeros(10), 1.0], np.r_[np.zeros(10, int), 1]
    assert cluster_interval(values, clusters, resamples=400) == (0.0, 1.0)


def _exact_expectation(p, p_base, k, statistic):
    """E[statistic(outcomes, base)] over independent Bernoulli outcomes, by enumeration."""
    cells = (len(p) + 1) * k
    total = 0.0
    for bits in itertools.product((0, 1), repeat=cells):
        grid = np.array(bits, dtype=float).reshape(len(p) + 1, k)
        probs = np.r_[p, p_base][:, None]
        weight = np.prod(np.where(grid == 1, probs, 1 - probs))
        total += weight * statistic(grid[None, :-1], grid[None, -1])[0]
    return total


def test_split_half_is_unbiased_for_the_achievable_gain():
    p, p_base, k = np.array([0.5, 0.8]), 0.6, 2
    truth = np.r_[p, p_base]

    def true_gain_of_one_draw_choice(outcomes, base):
        """The true gain of the choice one continuation makes (the base where it ties)."""
        draw = outcomes[0, :, 0]
        chosen = truth[np.argmax(draw)] if draw.max() > base[0, 0] else p_base
        return np.array([chosen - p_base])

    achievable = _exact_expectation(p, p_base, 1, true_gain_of_one_draw_choice)
    assert achievable > 0
    assert _exact_expectation(p, p_base, k, split_half_gain) == pytest.approx(achievable, abs=1e-12)
    # The naive max is biased upwards: equal Q everywhere, headroom 0, estimate > 0.
    assert _exact_expectation(np.array([0.5, 0.5]), 0.5, k, headroom) > 0.2
    assert _exact_expectation(np.array([0.5, 0.5]), 0.5, k, split_half_gain) == pytest.approx(0)


def test_the_base_is_the_best_fixed_horizon_of_a_tuning_run():
    episodes = [
        {"method": m, "success": s}
        for m, s in [("fixed-4", 1), ("fixed-4", 0), ("fixed-8", 1), ("fixed-8", 0)]
    ] + [{"method": "geoaac", "success": 1}] * 3
    assert best_fixed_horizon(episodes) == ("fixed-8", 0.5, 2)  # a tie: the larger horizon
    with pytest.raises(ValueError, match="no episodes of a fixed horizon"):
        best_fixed_horizon(episodes[4:])
