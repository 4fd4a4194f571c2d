"""Multimodal demonstrations: reproducible plans, distinct modes, success, and ``collect``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from geoaac_gym.cli import main
from geoaac_gym.envs import episode_seed, make_env
from geoaac_gym.envs.collect import (
    CollectConfig,
    CollectError,
    collect,
    expert_for_task,
    load_demonstrations,
)
from geoaac_gym.envs.experts import MetaWorldExpert
from geoaac_gym.envs.multimodal import (
    STRATEGIES,
    MultimodalExpert,
    MultimodalParams,
    draw_plan,
    plan_rng,
)
from geoaac_gym.envs.registry import METAWORLD_MT10

REACH = "metaworld/reach-v3"
NO_PAUSES = MultimodalParams(pause_prob=0.0)
#: The hand paths of two modes must be this far apart (metres) at some step.
SEPARATION = 0.05


def _rollout(task: str, expert, seed: int, steps: int = 500, stop: bool = True) -> dict:
    """Run ``expert`` from ``reset(seed=seed)``: hand path, actions, success."""
    env = make_env(task)
    obs, _ = env.reset(seed=seed)
    first = obs.copy()
    hands, actions, success = [obs[:3].copy()], [], False
    for _ in range(steps):
        action = expert(obs)
        obs, _, _, truncated, info = env.step(action)
        hands.append(obs[:3].copy())
        actions.append(np.asarray(action).copy())
        success = success or bool(info["success"])
        if (stop and success) or truncated:
            break
    env.close()
    return {
        "first_obs": first,
        "hands": np.array(hands),
        "actions": np.array(actions),
        "success": success,
    }


def _mode(task: str, seed: int, strategy: str, params: MultimodalParams | None = None) -> dict:
    expert = MultimodalExpert(task, strategy=strategy, params=params)
    expert.reset(rng=seed)
    out = _rollout(task, expert, seed)
    out["info"] = expert.info()
    out["approach"] = expert.approach.point(out["first_obs"])
    return out


def _gap(x: np.ndarray, y: np.ndarray) -> float:
    """The largest distance between two hand paths at the same step (over their overlap)."""
    n = min(len(x), len(y))
    return float(np.linalg.norm(x[:n] - y[:n], axis=1).max())


# --- plans -------------------------------------------------------------------------------------


def test_same_seed_gives_the_same_plan_and_actions_and_other_seeds_vary():
    seed = episode_seed(0, 3)
    a = MultimodalExpert(REACH, seed)
    b = MultimodalExpert("reach-v3", plan_rng(seed))  # the same stream, built by hand
    a.reset()
    b.reset()
    run_a, run_b = _rollout(REACH, a, seed, 120, stop=False), _rollout(REACH, b, seed, 120, False)
    assert a.info() == b.info() and a.strategy in STRATEGIES
    assert np.array_equal(run_a["actions"], run_b["actions"])
    # reset(rng=seed) restarts the stream: the episode repeats exactly.
    a.reset(rng=seed)
    assert np.array_equal(_rollout(REACH, a, seed, 120, stop=False)["actions"], run_a["actions"])
    assert a.info() == b.info()

    plans = [draw_plan(plan_rng(episode_seed(0, i)), MultimodalParams()) for i in range(60)]
    assert {p.strategy for p in plans} == set(STRATEGIES)  # every strategy is drawn
    paused = sum(bool(p.pauses) for p in plans)
    assert 15 <= paused <= 45  # pause_prob 0.5
    assert all(1 <= len(p.pauses) <= 2 for p in plans if p.pauses)
    assert all(5 <= n <= 25 for p in plans for _, n in p.pauses)


def test_a_fixed_strategy_keeps_the_magnitudes_and_pauses_of_the_seed():
    rng_seed = 11
    drawn = draw_plan(plan_rng(rng_seed), MultimodalParams())
    for strategy in STRATEGIES:
        fixed = draw_plan(plan_rng(rng_seed), MultimodalParams(), strategy)
        assert fixed.strategy == strategy and fixed.pauses == drawn.pauses
    left = draw_plan(plan_rng(rng_seed), MultimodalParams(), "detour-left")
    right = draw_plan(plan_rng(rng_seed), MultimodalParams(), "detour-right")
    assert left.offset == right.offset and 0.08 <= left.offset <= 0.15
    with pytest.raises(ValueError, match="unknown strategy"):
        MultimodalExpert(REACH, 0, strategy="sideways")
    with pytest.raises(ValueError, match="MetaWorld"):
        MultimodalExpert("robotics/FetchPush-v4", 0)


def test_pauses_are_zero_deltas_with_the_gripper_held_and_wait_for_the_grasp():
    params = MultimodalParams(pause_prob=1.0, pause_window=(10, 60))
    # peg-insert-side starts closing while it still descends: a pause right then lets the
    # fingers shut above the peg (seeds 1 and 2 fail with pause_settle=0).
    task = "metaworld/peg-insert-side-v3"
    postponed = 0
    for i in range(3):
        seed = episode_seed(0, i)
        expert = MultimodalExpert(task, seed, strategy="direct", params=params)
        expert.reset()
        run = _rollout(task, expert, seed, 250, stop=False)
        pauses, actions = expert.info()["pauses"], run["actions"]
        planned = expert.info()["planned_pauses"]
        assert 1 <= len(pauses) <= 2 and len(pauses) == len(planned)
        paused = np.zeros(len(actions), dtype=bool)
        for (start, length), (earliest, planned_length) in zip(pauses, planned, strict=True):
            assert start >= earliest and length == planned_length and 5 <= length <= 25
            postponed += start > earliest
            paused[start : start + length] = True
            # The gripper command before the pause is held throughout it.
            assert np.all(actions[start : start + length, 3] == actions[start - 1, 3])
        assert np.all(actions[paused, :3] == 0) and paused.sum() == sum(n for _, n in pauses)
        # No pause starts within 20 steps after the gripper command changed.
        changes = np.flatnonzero(np.diff(actions[:, 3]) != 0) + 1
        for start, _ in pauses:
            assert not any(0 <= start - c < 20 for c in changes), (start, changes)
        assert run["success"], (seed, pauses)
    assert postponed >= 1  # the rule was exercised


# --- modes -------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", [REACH, "metaworld/push-v3"])
def test_modes_from_the_same_initial_state_differ_mid_episode_and_all_succeed(task):
    for i in range(2):
        seed = episode_seed(0, i)
        runs = {s: _mode(task, seed, s, NO_PAUSES) for s in STRATEGIES}
        assert all(r["success"] for r in runs.values()), {s: r["success"] for s, r in runs.items()}
        starts = {tuple(r["hands"][0]) for r in runs.values()}
        assert len(starts) == 1  # the same initial state

        for a, b in [
            ("detour-left", "detour-right"),
            ("detour-left", "direct"),
            ("detour-right", "direct"),
            ("high", "direct"),
        ]:
            gap = _gap(runs[a]["hands"], runs[b]["hands"])
            assert gap > SEPARATION, (task, seed, a, b, gap)
        # Left is left: looking from the start toward the expert's approach point (from
        # above), the detour-left via-point lies on the left, the detour-right on the right.
        start = runs["direct"]["hands"][0][:2]
        d = runs["direct"]["approach"][:2] - start
        for side, sign in (("detour-left", 1), ("detour-right", -1)):
            v = np.asarray(runs[side]["info"]["via_point"][:2]) - start
            assert sign * (d[0] * v[1] - d[1] * v[0]) > 0, side
        assert runs["high"]["info"]["via_point"][2] > runs["direct"]["hands"][:60, 2].max()
        assert runs["direct"]["info"]["via_point"] is None


@pytest.mark.parametrize("task", ["metaworld/push-v3", "metaworld/door-open-v3"])
def test_every_strategy_succeeds_on_a_few_seeds(task):
    # door-open needs the keep-out zone: without it the detours fail on seeds 0 and 1.
    for i in range(3):
        seed = episode_seed(0, i)
        for strategy in STRATEGIES:
            run = _mode(task, seed, strategy)
            assert run["success"], (task, seed, strategy, run["info"])
            assert strategy == "direct" or run["info"]["via_steps"] > 0


@pytest.mark.slow
def test_every_strategy_succeeds_on_every_mt10_task():
    # Documented (envs/DEMONSTRATIONS.md, 50 seeds): >= 90 % everywhere, 100 % but for
    # peg-insert-side, whose scripted expert itself fails on some seeds (seed index 3 here).
    failures = {}
    for name in METAWORLD_MT10:
        for strategy in STRATEGIES:
            fails = [
                i
                for i in range(5)
                if not _mode(f"metaworld/{name}", episode_seed(0, i), strategy)["success"]
            ]
            if fails:
                failures[(name, strategy)] = fails
    assert set(failures) <= {("peg-insert-side-v3", s) for s in STRATEGIES}, failures
    assert all(len(f) <= 1 for f in failures.values()), failures


# --- collect -----------------------------------------------------------------------------------


def _collect(out: Path, tasks=(REACH,), **options) -> dict:
    options.setdefault("episodes", 4)
    options.setdefault("max_episode_steps", 200)
    return collect(out, list(tasks), CollectConfig(**options), progress=False)


def test_multimodal_collect_stores_the_strategy_and_replays_from_the_seed(tmp_path):
    manifest = _collect(tmp_path, demo_style="multimodal")
    entry = manifest["tasks"][REACH]
    assert entry["config"]["demo_style"] == "multimodal"
    assert entry["expert"] == "multimodal/metaworld-scripted/reach-v3"
    episodes = load_demonstrations(tmp_path)
    assert len(episodes) == 4
    for ep in episodes:
        # The plan comes from the episode seed alone: a fresh expert repeats the episode.
        expert = MultimodalExpert(REACH, ep["seed"])
        expert.reset()
        run = _rollout(REACH, expert, ep["seed"], 200, stop=False)
        assert ep["strategy"] == expert.strategy in STRATEGIES
        assert ep["strategy_info"] == json.loads(json.dumps(expert.info()))
        assert np.array_equal(ep["actions"], run["actions"].astype(np.float32))
        assert ep["success"]
    staged = tmp_path / "staging" / "metaworld__reach-v3" / "ep_000000.npz"
    with np.load(staged, allow_pickle=False) as f:
        assert str(f["strategy"]) == episodes[0]["strategy"]
    import minari

    dataset = minari.MinariDataset(tmp_path / "datasets" / "metaworld/reach-v3/expert-v0" / "data")
    meta = list(dataset.storage.get_episode_metadata(range(4)))
    assert [m["strategy"] for m in meta] == [e["strategy"] for e in episodes]


def test_multimodal_composes_with_dart_noise_and_speed(tmp_path):
    _collect(tmp_path, episodes=2, demo_style="multimodal", dart_noise=0.1, speed_range=(0.8, 1.2))
    for ep in load_demonstrations(tmp_path):
        assert ep["strategy"] in STRATEGIES and 0.8 <= ep["speed"] <= 1.2
        assert not np.array_equal(ep["actions"], ep["executed_actions"])
        for start, length in ep["strategy_info"]["pauses"]:  # labels: still zero deltas
            assert np.all(ep["actions"][start : start + length, :3] == 0)


def test_a_resume_with_another_demo_style_is_refused(tmp_path):
    _collect(tmp_path, episodes=1)
    with pytest.raises(CollectError, match="other settings.*demo_style"):
        _collect(tmp_path, episodes=1, demo_style="multimodal")
    other = tmp_path / "mm"
    _collect(other, episodes=1, demo_style="multimodal")
    with pytest.raises(CollectError, match="other settings.*demo_style"):
        _collect(other, episodes=1)
    assert _collect(other, episodes=1, demo_style="multimodal")["tasks"][REACH]["reused_episodes"]
    # A staging directory written before the option existed is an expert-style one.
    config_file = tmp_path / "staging" / "metaworld__reach-v3" / "config.json"
    saved = json.loads(config_file.read_text())
    del saved["demo_style"]
    config_file.write_text(json.dumps(saved))
    assert _collect(tmp_path, episodes=1)["tasks"][REACH]["reused_episodes"] == 1
    with pytest.raises(CollectError, match="demo_style"):
        _collect(tmp_path, episodes=1, demo_style="multimodal")


def test_the_default_style_is_the_plain_expert(tmp_path):
    assert CollectConfig().demo_style == "expert"
    _collect(tmp_path / "default", episodes=2, max_episode_steps=100)
    _collect(tmp_path / "named", episodes=2, max_episode_steps=100, demo_style="expert")
    default = load_demonstrations(tmp_path / "default")
    named = load_demonstrations(tmp_path / "named")
    for a, b in zip(default, named, strict=True):
        assert a["strategy"] is None and a["strategy_info"] is None and b["strategy"] is None
        for key in ("observations", "actions", "executed_actions", "rewards", "step_success"):
            assert np.array_equal(a[key], b[key]), key
        # ... and equal to MetaWorld's scripted policy run by hand.
        run = _rollout(REACH, MetaWorldExpert("reach-v3"), a["seed"], 100, stop=False)
        assert np.array_equal(a["actions"], run["actions"])
        assert np.array_equal(a["observations"][:, :3], run["hands"])
    staged = tmp_path / "default" / "staging" / "metaworld__reach-v3" / "ep_000000.npz"
    with np.load(staged, allow_pickle=False) as f:
        assert set(f.files) == {
            "observations", "actions", "executed_actions", "rewards", "terminations",
            "truncations", "step_success", "success", "seed", "speed", "index",
        }  # fmt: skip
    assert type(expert_for_task(REACH)) is MetaWorldExpert


def test_multimodal_outside_metaworld_and_bad_styles_are_refused(tmp_path, capsys):
    with pytest.raises(CollectError, match="multimodal is for MetaWorld"):
        collect(tmp_path, ["robotics/FetchReach-v4"], CollectConfig(demo_style="multimodal"))
    with pytest.raises(ValueError, match="demo_style"):
        CollectConfig(demo_style="human")
    assert not list(tmp_path.iterdir())
    args = ["collect", "--task", REACH, "--out", str(tmp_path / "cli"), "--quiet"]
    assert main([*args, "--demo-style", "human"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    code = main(
        [*args, "--episodes", "1", "--max-episode-steps", "200", "--demo-style", "multimodal"]
    )
    assert code == 0
    manifest = json.loads((tmp_path / "cli" / "manifest.json").read_text())
    assert manifest["options"]["demo_style"] == "multimodal"
    assert load_demonstrations(tmp_path / "cli")[0]["strategy"] in STRATEGIES
