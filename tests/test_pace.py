"""PACE (``pace``): the hand cases of the published rule, the calibration of its threshold,
the delta reading (ours), its null control, the ``pace-thresholds`` command and the bundled
MT10 thresholds.

Hand cases P1-P5 use fps 1, min_distance 1 and window 1 (no smoothing); one arm per channel,
positions the cumulative sum of the listed speeds from 0, so T = len(speeds) + 1.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import geoaac_gym
from geoaac_gym import ActionLayout, ChunkPrediction
from geoaac_gym.cli import main
from geoaac_gym.selectors import SELECTOR_NAMES, MethodKind, make_selector, method_spec
from geoaac_gym.selectors.pace import Pace, PaceConfig, parse_arms, resolve_arms
from geoaac_gym.selectors.pace_calibration import (
    THRESHOLDS_FORMAT,
    load_pace_thresholds,
    pace_threshold,
)
from geoaac_gym.types import ChunkBatch

REACH = "metaworld/reach-v3"
#: A layout of absolute joint positions: no translation dims, no gripper.
JOINTS = ActionLayout(translation=())
TINY = dict(fps=1, min_distance=1, smoothing_window=1, polynomial_order=0, mode="position")


def positions(*speeds: list[float]) -> np.ndarray:
    """(T, arms) positions whose finite differences are ``speeds`` (one list per arm)."""
    return np.stack([np.concatenate([[0.0], np.cumsum(s)]) for s in speeds], axis=1)


def tiny_horizon(speeds, threshold, max_horizon=50, min_distance=1) -> int:
    chunk = positions(*speeds)
    arms = tuple((i, i + 1) for i in range(chunk.shape[1]))
    options = {**TINY, "min_distance": min_distance}
    pace = Pace(threshold, max_horizon=max_horizon, arms=arms, **options)
    return pace.select(ChunkPrediction(chunk), JOINTS).horizon


def example_chunk() -> np.ndarray:
    """The official example's (50, 14) chunk: channel 0 moves at 0.05 + sin²(πj/24), j < 49."""
    speed = 0.05 + np.sin(np.pi * np.arange(49) / 24) ** 2
    actions = np.zeros((50, 14))
    actions[1:, 0] = np.cumsum(speed) / 50
    return actions


# --- the hand cases ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "case, speeds, threshold, max_horizon, min_distance, expected",
    [
        ("P1a", [[1, 3, 4, 1, 2, 5, 5]], 2.0, 50, 1, 3),
        ("P1b", [[1, 3, 4, 1, 2, 5, 5]], 3.5, 50, 1, 8),
        ("P1c", [[1, 3, 4, 1, 2, 5, 5]], 3.5, 5, 1, 5),
        ("P2", [[1, 3, 4, 3, 2, 1, 2, 3]], 0.5, 4, 1, 4),
        ("P3", [[1, 2, 1.5, 4, 0.5, 3]], 1.0, 50, 1, 4),
        ("P3'", [[3, 2, 1, 0.5, 1.5, 2.5, 2.5]], 0.1, 50, 1, 8),
        ("P4", [[0.5, 2, 1.0, 2.2, 0.8, 2, 3, 3]], 0.9, 50, 1, 2),
        ("P4'", [[0.5, 2, 1.0, 2.2, 0.8, 2, 3, 3]], 0.9, 50, 3, 4),
        ("P5", [[1, 2, 3, 4, 2, 1, 3, 4], [1, 3, 1, 3, 3, 3, 3, 3]], 1.0, 50, 1, 2),
    ],
    ids=lambda x: x if isinstance(x, str) else "",
)
def test_hand_cases(case, speeds, threshold, max_horizon, min_distance, expected):
    assert tiny_horizon(speeds, threshold, max_horizon, min_distance) == expected


def test_the_official_example_cuts_at_its_one_valley():  # P6
    chunk = ChunkPrediction(example_chunk())
    for threshold, expected in ((0.5, 24), (0.96, 24), (2.0, 50)):
        decision = Pace(threshold, mode="position").select(chunk, JOINTS)
        assert decision.horizon == expected, threshold
    diagnostics = Pace(0.5, mode="position").select(chunk, JOINTS).diagnostics
    left = diagnostics["speed"][0]
    assert diagnostics["speed"].shape == (2, 49)  # the two ALOHA arms of a 14-D chunk
    assert left[0] == pytest.approx(0.05222, abs=1e-5)
    assert left[24] == pytest.approx(0.05655, abs=1e-5)
    assert left[:25].max() == pytest.approx(1.04345, abs=1e-5)
    assert diagnostics["contrast"] == pytest.approx(0.98689, abs=1e-5)
    assert (diagnostics["valley_arm"], diagnostics["mode"], diagnostics["delta_mode"]) == (
        0,
        "position",
        0,
    )


def test_calibration_of_the_official_example():  # C1
    demo = example_chunk()
    demo[:, 7] = demo[:, 0] / 2  # the right arm at half the speed: the left one is more active
    calibration = pace_threshold([demo], mode="position")
    assert calibration.threshold == pytest.approx(0.986894, abs=1e-6)
    assert calibration.contrasts == pytest.approx([0.986894, 0.986894], abs=1e-6)
    entry = calibration.to_dict()
    assert entry["num_episodes_analyzed"] == 1 and entry["num_segments_analyzed"] == 2
    assert entry["selector"] == {
        "fps": 50.0,
        "min_distance": 10,
        "smoothing_window": 11,
        "polynomial_order": 3,
    }
    assert entry["mode"] == "position" and "note" not in entry


# --- edges and errors ----------------------------------------------------------------------


def test_edges():
    pace = Pace(0.1, mode="position")
    one = pace.select(ChunkPrediction(np.zeros((1, 3))), JOINTS)  # T < 2: no speed at all
    assert one.horizon == 1 and one.diagnostics["speed"].shape == (1, 0)
    short = np.cumsum([[0.0], [1], [3], [0.1], [3], [3], [3], [3], [3]], axis=0)  # T = 9
    assert pace.select(ChunkPrediction(short), JOINTS).horizon == 9  # shorter than min_distance
    slowing = np.cumsum(np.linspace(5, 1, 40))[:, None]  # only decelerates: contrast 0
    assert pace.select(ChunkPrediction(slowing), JOINTS).horizon == 40
    assert (
        Pace(0.1, mode="position", max_horizon=7).select(ChunkPrediction(slowing), JOINTS).horizon
        == 7
    )


def test_default_arms_leave_the_gripper_out():
    assert resolve_arms(None, ActionLayout(translation=(), gripper=2), 4, "position") == (
        (0, 1, 3),
    )
    assert resolve_arms(None, JOINTS, 14, "position") == (tuple(range(6)), tuple(range(7, 13)))
    assert resolve_arms(None, ActionLayout(gripper=3), 4, "delta") == ((0, 1, 2),)
    assert resolve_arms(((1, 3),), ActionLayout(), 4, "delta") == ((1, 2),)
    # a gripper that opens and closes never sets a boundary
    chunk = np.zeros((30, 2))
    chunk[:, 1] = np.cumsum(np.r_[np.ones(10), np.zeros(5), np.ones(15)])
    gripper = ActionLayout(translation=(), gripper=1)
    assert Pace(1e-6, mode="position").select(ChunkPrediction(chunk), gripper).horizon == 30


@pytest.mark.parametrize(
    "options, message",
    [
        ({"threshold": 0.0}, r"threshold must be a finite number > 0.0, got 0.0"),
        ({"threshold": math.nan}, r"threshold must be a finite number > 0.0, got nan"),
        ({"threshold": 1, "max_horizon": 0}, r"max_horizon must be an integer >= 1, got 0"),
        ({"threshold": 1, "smoothing_window": 4}, r"smoothing_window must be a positive odd"),
        ({"threshold": 1, "polynomial_order": 11}, r"polynomial_order must be an integer in \["),
        ({"threshold": 1, "min_distance": 0}, r"min_distance must be an integer >= 1, got 0"),
        ({"threshold": 1, "fps": -1.0}, r"fps must be a finite number > 0.0, got -1.0"),
        ({"threshold": 1, "arms": "3:3"}, r"arms must be one \(start, stop\) channel range"),
        ({"threshold": 1, "arms": ()}, r"arms must be one"),
        ({"threshold": 1, "mode": "joint"}, r"mode must be one of \('position', 'delta'\)"),
    ],
)
def test_bad_options_are_value_errors(options, message):
    with pytest.raises(ValueError, match=message):
        Pace(**options)


def test_a_decision_without_a_threshold_names_the_calibration_command():
    pace = make_selector("pace")  # builds: sweeps and controls can name it
    with pytest.raises(ValueError, match=r"geoaac-gym pace-thresholds --dataset DIR --out FILE"):
        pace.select(ChunkPrediction(np.zeros((16, 4))))
    with pytest.raises(ValueError, match=r"outside the chunk's 4 channels"):
        Pace(1.0, arms="0:5").select(ChunkPrediction(np.zeros((16, 4))))
    with pytest.raises(ValueError, match=r"delta mode reads the translation dims"):
        Pace(1.0, mode="delta").select(ChunkPrediction(np.zeros((16, 4))), JOINTS)


# --- names, modes, rates -------------------------------------------------------------------


def test_names_labels_and_kind():
    assert "pace[threshold=<task threshold>]" in SELECTOR_NAMES
    pace = make_selector("pace[threshold=0.5]")
    assert isinstance(pace, Pace) and pace.threshold == 0.5
    assert pace.label == "pace[threshold=0.5]" and pace.spec.kind is MethodKind.ADAPTIVE
    tuned = make_selector("pace", threshold=0.5, arms=[(0, 6), (7, 13)], mode="position")
    assert tuned.label == "pace[arms=0:6/7:13,mode=position,threshold=0.5]"
    again = make_selector(tuned.label)
    assert again.arms == parse_arms("0:6/7:13") == ((0, 6), (7, 13)) and again.label == tuned.label
    with pytest.raises(ValueError, match=r"selector 'pace\[threshold=-1\]': threshold must"):
        make_selector("pace[threshold=-1]")


def test_the_mode_follows_the_layout_unless_given():
    chunk = ChunkPrediction(np.cumsum(np.ones((16, 4)), axis=0))
    delta = Pace(1.0).select(chunk, ActionLayout(gripper=3)).diagnostics
    position = Pace(1.0).select(chunk, JOINTS).diagnostics
    assert (delta["mode"], delta["delta_mode"], delta["speed"].shape) == ("delta", 1, (1, 16))
    assert (position["mode"], position["delta_mode"], position["speed"].shape) == (
        "position",
        0,
        (1, 15),
    )
    forced = Pace(1.0, mode="position").select(chunk, ActionLayout(gripper=3)).diagnostics
    assert forced["mode"] == "position" and forced["speed"].shape == (1, 15)


def test_fps_is_the_envs_control_rate():
    env = geoaac_gym.make(REACH, selector="pace[threshold=1.0]", chunk_size=16)
    assert env.selector.config.fps == 80.0  # MetaWorld's 80 Hz, not the default 50
    env.close()
    with pytest.raises(ValueError, match=r"fps=20.0 disagrees with the env's control rate 80.0"):
        geoaac_gym.make(REACH, selector="pace[threshold=1.0,fps=20.0]", chunk_size=16)
    shared = Pace(1.0)
    geoaac_gym.make(REACH, selector=shared, chunk_size=16).close()
    with pytest.raises(ValueError, match=r"bound to wrappers of envs at 80.0 and 50.0 Hz"):
        geoaac_gym.make("mujoco/Reacher-v5", selector=shared, chunk_size=16)


# --- invariants ------------------------------------------------------------------------------


def _same_decision(a, b) -> bool:
    da, db = a.diagnostics, b.diagnostics
    return (
        a.horizon == b.horizon
        and da.keys() == db.keys()
        and all(
            np.array_equal(da[k], db[k], equal_nan=True)
            if isinstance(da[k], np.ndarray | float)
            else da[k] == db[k]
            for k in da
        )
    )


chunks = st.tuples(
    st.integers(0, 2**32 - 1),  # seed
    st.integers(1, 24),  # H
    st.integers(1, 5),  # B
    st.sampled_from([None, "position", "delta"]),
    st.sampled_from([None, 1, 5, 30]),  # max_horizon
    st.floats(1e-3, 200.0),  # threshold
    st.sampled_from([(10, 11, 3), (1, 1, 0), (3, 5, 2), (2, 7, 1)]),
)


@settings(max_examples=60, deadline=None)
@given(chunks)
def test_horizons_in_range_and_the_batch_is_the_rows_bit_for_bit(case):
    seed, horizon, rows, mode, max_horizon, threshold, (distance, window, order) = case
    rng = np.random.default_rng(seed)
    actions = np.cumsum(rng.normal(size=(rows, horizon, 4)), axis=1) * rng.uniform(0.01, 2)
    pace = Pace(
        threshold,
        min_distance=distance,
        smoothing_window=window,
        polynomial_order=order,
        max_horizon=max_horizon,
        mode=mode,
    )
    layout = ActionLayout(gripper=3)
    batched = pace.select_batch(ChunkBatch(actions), layout)
    alone = [pace.select(ChunkPrediction(a), layout) for a in actions]
    limit = horizon if max_horizon is None else min(horizon, max_horizon)
    assert all(1 <= d.horizon <= limit for d in alone)
    assert all(_same_decision(a, b) for a, b in zip(alone, batched, strict=True))


def _reference(speeds: list[np.ndarray], threshold: float, limit: int) -> int:
    """§4 written out plainly for unsmoothed speeds without ties and min_distance 1."""
    accepted = []
    for v in speeds:
        for k in range(1, len(v) - 1):
            if v[k] < v[k - 1] and v[k] < v[k + 1]:
                peak = max(v[: k + 1])
                if min(peak - v[0], peak - v[k]) >= threshold:
                    accepted.append(k)
                    break
    return min([limit, *accepted])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 30), st.integers(1, 3), st.floats(0.01, 3))
def test_the_rule_is_the_earliest_accepted_valley_of_any_arm(seed, steps, arms, threshold):
    rng = np.random.default_rng(seed)
    speeds = [rng.uniform(0, 4, size=steps - 1) for _ in range(arms)]
    chunk = positions(*speeds)
    pace = Pace(threshold, arms=[(i, i + 1) for i in range(arms)], **TINY)
    expected = _reference([np.diff(chunk[:, i]) for i in range(arms)], threshold, steps)
    assert pace.select(ChunkPrediction(chunk), JOINTS).horizon == expected


# --- calibration -----------------------------------------------------------------------------


def test_calibration_skips_short_demonstrations_keeps_float32_and_refuses_an_empty_pool():
    demo = example_chunk().astype(np.float32)
    calibration = pace_threshold([demo, demo[:19]], mode="position", percentile=50)
    assert (calibration.demonstrations, calibration.skipped_short) == (1, 1)
    # float32 speeds, as the official calibration keeps the recorded dtype
    assert calibration.threshold != pace_threshold([example_chunk()], mode="position").threshold
    with pytest.raises(ValueError, match=r"no positive segment contrast \(0 analysed, 1 shorter"):
        pace_threshold([demo[:19]], mode="position")
    with pytest.raises(ValueError, match=r"percentile must be a finite number in \[0.0, 100.0\]"):
        pace_threshold([demo], mode="position", percentile=101)
    with pytest.raises(ValueError, match=r"demonstration 1 must be finite"):
        pace_threshold([demo, np.full((30, 14), np.nan)], mode="position")


def test_delta_calibration_reads_the_translation_norms():
    # one delta demonstration: x moves fast, slows at step 30, moves again
    speed = 0.05 + np.sin(np.pi * np.arange(60) / 30) ** 2
    demo = np.zeros((60, 4))
    demo[:, 0], demo[:, 3] = speed, np.r_[np.zeros(30), np.ones(30)]  # the gripper is ignored
    calibration = pace_threshold(
        [demo], config=PaceConfig(fps=80.0), layout=ActionLayout(gripper=3)
    )
    assert calibration.mode == "delta" and calibration.arm_channels == ((0, 1, 2),)
    assert calibration.to_dict()["note"].startswith("delta mode")
    # the same profile as joint positions gives the same contrasts
    joints = positions(speed * 80.0)
    same = pace_threshold([joints], config=PaceConfig(fps=1.0), mode="position")
    assert calibration.contrasts == pytest.approx(same.contrasts)


# --- on a real env, the null control, the command --------------------------------------------


def test_a_real_env_runs_the_horizon_pace_picks():
    chunk = np.zeros((16, 4))
    chunk[:, 0] = 0.5 * np.array([1, 2, 3, 3, 2, 1, 0.2, 1, 2, 3, 3, 3, 2, 1, 1, 1])
    for threshold, expected in ((40.0, 6), (50.0, 16)):  # the valley's contrast: 44.2 at 80 Hz
        env = geoaac_gym.make(REACH, selector=f"pace[threshold={threshold}]", chunk_size=16)
        env.reset(seed=0)
        *_, info = env.step({"actions": chunk})
        assert info["horizon"] == info["executed"] == expected
        assert info["diagnostics"]["fps"] == 80.0 and info["diagnostics"]["mode"] == "delta"
        env.close()


def test_the_null_control_of_pace_draws_its_horizons():
    from tiny_policies import random_policy

    from geoaac_gym.harness.evaluation import evaluate
    from geoaac_gym.harness.sweep import SweepSpec, control_selectors

    name = "pace[threshold=20.0]"
    spec = method_spec(f"shuffled[of={name}]")
    assert (spec.kind, spec.family, spec.control_of) == (MethodKind.CONTROL, "pace", name)
    policy = random_policy(REACH)
    kwargs = dict(episodes=2, seed=3, max_episode_steps=48, stop_on_success=False)
    pace = evaluate(policy, REACH, name, **kwargs)
    sweep = SweepSpec("ckpt", [REACH], [name, f"shuffled[of={name}]"], episodes=2)
    done = {(REACH, name, i): {"horizons": r.horizons} for i, r in enumerate(pace.records)}
    filled = control_selectors(sweep, done)[REACH, f"shuffled[of={name}]"]
    assert filled is not None and filled.startswith(f"shuffled[of={name},horizons=")
    control = evaluate(policy, REACH, filled, **kwargs)
    drawn = {h for r in control.records for h in r.horizons}
    assert drawn <= {h for r in pace.records for h in r.horizons}
    assert all(r.diagnostics["fps"] == [80.0] * len(r.horizons) for r in pace.records)


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    from geoaac_gym.envs.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("reach")
    collect(out, [REACH], CollectConfig(episodes=2, max_episode_steps=150), progress=False)
    return out


def test_the_command_calibrates_a_collection_and_a_minari_dataset(collection, tmp_path, capsys):
    from geoaac_gym.envs.datasets import dataset_path, load_demonstrations

    out = tmp_path / "thresholds.json"
    assert main(["pace-thresholds", "--dataset", str(collection), "--out", str(out)]) == 0
    assert "metaworld/reach-v3: threshold" in capsys.readouterr().out
    document = json.loads(out.read_text())
    assert document["format"] == THRESHOLDS_FORMAT and document["source_command"] is None
    entry = document["tasks"][REACH]
    assert entry["selector"]["fps"] == 80.0 and entry["mode"] == "delta"
    demos = [e["actions"] for e in load_demonstrations(collection)]
    expected = pace_threshold(demos, config=PaceConfig(fps=80.0), layout=ActionLayout(gripper=3))
    assert load_pace_thresholds(out) == {REACH: expected.threshold}

    # the task's Minari dataset alone gives the same; an existing FILE needs --overwrite
    single = ["pace-thresholds", "--dataset", str(dataset_path(collection, REACH))]
    assert main([*single, "--out", str(out), "--quiet"]) == 2
    assert "exists: pass --overwrite" in capsys.readouterr().err
    assert main([*single, "--out", str(out), "--quiet", "--overwrite"]) == 0
    assert load_pace_thresholds(out) == {REACH: expected.threshold}
    assert main(["pace-thresholds", "--dataset", str(tmp_path / "nope"), "--out", "x"]) == 2
    assert "not a collect output" in capsys.readouterr().err


def test_the_bundled_mt10_thresholds():
    from geoaac_gym.policies.pretrained import BUNDLED_DIR

    path = BUNDLED_DIR / "metaworld-mt10" / "pace_thresholds.json"
    thresholds = load_pace_thresholds(path)
    config = json.loads((BUNDLED_DIR / "metaworld-mt10" / "config.json").read_text())
    assert list(thresholds) == config["config"]["tasks"]
    document = json.loads(path.read_text())
    assert document["source_command"][:2] == ["geoaac-gym", "collect"]
    for entry in document["tasks"].values():
        assert entry["selector"]["fps"] == 80.0 and entry["mode"] == "delta"
        assert entry["num_episodes_analyzed"] == 50 and entry["threshold"] > 0
    env = geoaac_gym.make(REACH, selector=f"pace[threshold={thresholds[REACH]}]", chunk_size=16)
    env.reset(seed=0)
    assert 1 <= env.step({"actions": np.zeros((16, 4))})[-1]["horizon"] <= 16
    env.close()
