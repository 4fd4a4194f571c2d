"""The learned horizon rule's core: the feature vector, the export format, the selector
(``learned[path=DIR]``), and the export of an SB3 PPO policy (no simulator here)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from geoaac_gym import ActionLayout, ChunkPrediction
from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors import GeoAAC, LearnedHorizon, make_selector
from geoaac_gym.selectors.learned import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    feature_names,
    feature_size,
    horizon_features,
    load_export,
    max_chunk_motion,
    save_export,
)

H = 16
LAYOUT = ActionLayout(translation=(0, 1, 2), gripper=3, low=-np.ones(4), high=np.ones(4))


def known_trace() -> ChunkPrediction:
    """GeoAAC's doctest trace: actions 11..16 change across the denoising steps (k50 = 11);
    every action moves +1 along x, so the chunk's net motion M is 16."""
    v = np.ones((8, H, 4))
    v[:, 10:] *= np.linspace(1, 3, 8)[:, None, None]
    actions = np.zeros((H, 4))
    actions[:, 0] = 1.0
    return ChunkPrediction(actions, velocities=v)


def features(pred: ChunkPrediction, **kwargs) -> np.ndarray:
    args = {"inference_delay": 4, "delay_mode": "async", "step": 125, "max_steps": 500}
    return horizon_features(pred, LAYOUT, **{**args, **kwargs})


# --- the features -------------------------------------------------------------------------------


def test_the_features_of_a_constructed_trace_by_hand():
    pred = known_trace()
    x = features(pred)
    assert x.dtype == np.float32 and x.shape == (2 * H + 6,) == (feature_size(H),)
    profile, cdf = x[:H], x[H : 2 * H]
    # actions 1..10 have the same velocity at every step: no change, Ũ_k = 0 and F_k = 0
    assert np.all(profile[:10] == 0) and np.all(cdf[:10] == 0)
    assert profile.max() == 1.0 and cdf[-1] == 1.0  # normalised by the max; F_H = 1
    assert x[2 * H + 1] == 11 / 16  # k50 = 11, GeoAAC's doctest
    diagnostics = GeoAAC().select(pred, LAYOUT).diagnostics
    assert x[2 * H] == np.float32(diagnostics["k_hat"] / H)
    np.testing.assert_array_equal(cdf, diagnostics["F"].astype(np.float32))
    np.testing.assert_array_equal(
        profile, (diagnostics["profile"] / diagnostics["profile"].max()).astype(np.float32)
    )
    # M = 16 (16 unit steps along x) over s = 16 · ‖(1, 1, 1)‖ = 16 √3: q = 1 / √3
    assert x[2 * H + 2] == np.float32(1 / math.sqrt(3))
    assert (
        x[2 * H + 3] == 0.25 and x[2 * H + 4] == 1.0 and x[2 * H + 5] == 0.25
    )  # 4/16, async, 125/500


def test_the_ablation_keeps_the_size_and_zeroes_the_geometry():
    pred = known_trace()
    full, plain = features(pred), features(pred, geometry_features=False)
    assert plain.shape == full.shape
    assert np.all(plain[: 2 * H + 3] == 0)
    np.testing.assert_array_equal(plain[2 * H + 3 :], full[2 * H + 3 :])
    # the ablation needs no velocity trace
    no_trace = ChunkPrediction(pred.actions)
    np.testing.assert_array_equal(features(no_trace, geometry_features=False), plain)
    with pytest.raises(ValueError, match="need the prediction's velocity trace"):
        features(no_trace)


def test_latency_mode_and_time_entries():
    pred = known_trace()
    hold = features(pred, delay_mode="hold", step=600)
    assert hold[2 * H + 4] == 0.0 and hold[2 * H + 5] == 1.0  # hold: not async; t/L clipped
    none = features(pred, inference_delay=0, step=0)
    assert none[2 * H + 3] == 0.0 and none[2 * H + 4] == 0.0 and none[2 * H + 5] == 0.0
    one_step = ChunkPrediction(pred.actions, velocities=pred.velocities[:1])  # T = 1: no geometry
    x = features(one_step)
    assert np.all(x[: 2 * H + 2] == 0) and x[2 * H + 2] > 0
    with pytest.raises(ValueError, match="delay_mode must be one of"):
        features(pred, delay_mode="later")
    with pytest.raises(ValueError, match="max_steps must be"):
        features(pred, max_steps=0)


def test_feature_names_and_max_chunk_motion():
    assert len(feature_names(H)) == feature_size(H) == 38
    assert feature_names(H)[2 * H :] == ["k_hat", "k50", "q", "delay", "async", "time"]
    assert max_chunk_motion(LAYOUT, 16) == 16 * math.sqrt(3)
    rotation = ActionLayout(
        translation=(0, 1), rotation=(2, 3, 4), low=-2 * np.ones(5), high=np.ones(5)
    )
    assert max_chunk_motion(rotation, 10) == 10 * math.sqrt(8) + math.pi  # max(|low|, |high|) = 2
    unbounded = ActionLayout(translation=(0, 1, 2))
    assert max_chunk_motion(unbounded, 4) == 4 * math.sqrt(3)
    assert max_chunk_motion(ActionLayout(translation=()), 4) == 1.0


@pytest.mark.parametrize(
    ("horizon", "delay", "mode", "steps"),
    [(5, 0, "hold", 5), (5, 4, "hold", 9), (1, 4, "async", 5), (8, 4, "async", 8),
     (16, 4, "rtc", 12), (16, 0, "async", 16)],
)  # fmt: skip
def test_a_decisions_env_steps(horizon, delay, mode, steps):
    context = ExecutionContext(chunk_size=16, inference_delay=delay, delay_mode=mode)
    assert context.env_steps(horizon) == steps


# --- the export and the selector ------------------------------------------------------------


def random_layers(seed: int = 0, hidden=(8, 8), size: int = 2 * H + 6):
    """Weights of spread 3/sqrt(fan-in): the hidden units do not all saturate."""
    rng = np.random.default_rng(seed)
    widths = [size, *hidden, H]
    return [
        (
            (3 / np.sqrt(i) * rng.standard_normal((o, i))).astype(np.float32),
            rng.standard_normal(o).astype(np.float32),
        )
        for i, o in zip(widths[:-1], widths[1:], strict=True)
    ]


@pytest.fixture
def export(tmp_path: Path) -> Path:
    return save_export(
        tmp_path / "rule", random_layers(), chunk_size=H, geometry_features=True,
        activation="tanh", max_episode_steps=500, training={"tasks": ["metaworld/reach-v3"]},
    )  # fmt: skip


def by_hand(layers, x: np.ndarray) -> int:
    """The MLP written out in float64: tanh hidden layers, then the logits; h = argmax + 1."""
    (w0, b0), (w1, b1), (w2, b2) = [(w.astype(float), b.astype(float)) for w, b in layers]
    h = np.tanh(w0 @ x.astype(float) + b0)
    h = np.tanh(w1 @ h + b1)
    return int(np.argmax(w2 @ h + b2)) + 1


def context(delay=4, mode="async", limit=500, chunk_size=H):
    return ExecutionContext(
        chunk_size=chunk_size,
        layout=LAYOUT,
        inference_delay=delay,
        delay_mode=mode,
        max_episode_steps=limit,
    )  # fmt: skip  # one call


def test_the_selector_is_the_hand_computed_mlp_and_reads_the_steps_run(export):
    rule = make_selector(f"learned[path={export}]")
    assert isinstance(rule, LearnedHorizon) and rule.label == "learned[path=rule]"
    assert not rule.stateful and rule.required_fields == ("velocities",)
    assert rule.spec.kind.value == "learned" and rule.spec.kind.is_ours
    rule.bind(context())
    rng = np.random.default_rng(1)
    step, chosen = 0, []
    for _ in range(8):
        v = np.ones((8, H, 4))  # a boundary at a random k, growth of a random size
        v[:, rng.integers(1, H) :] *= np.linspace(1, rng.uniform(1, 5), 8)[:, None, None]
        pred = ChunkPrediction(rng.uniform(-1, 1, (H, 4)) * rng.uniform(), velocities=v)
        x = horizon_features(
            pred, LAYOUT, inference_delay=4, delay_mode="async", step=step, max_steps=500
        )
        decision = rule.select(pred, LAYOUT, DecisionStep(env_steps=step))
        assert decision.horizon == by_hand(load_export(export).layers, x)
        assert decision.diagnostics["step"] == step
        step += rule.context.env_steps(decision.horizon)
        chosen.append(decision.horizon)
    assert len(set(chosen)) > 1  # the weights are not degenerate: the test can fail
    assert rule.select(pred, LAYOUT).diagnostics["step"] == 0  # no step: the first decision


def test_export_files_and_round_trip(export):
    assert sorted(p.name for p in export.iterdir()) == [CONFIG_FILE, WEIGHTS_FILE]
    config = json.loads((export / CONFIG_FILE).read_text())
    assert config["features"]["size"] == 38 and config["network"]["hidden"] == [8, 8]
    assert config["training"] == {"tasks": ["metaworld/reach-v3"]}
    loaded = load_export(export)
    for (w, b), (w2, b2) in zip(random_layers(), loaded.layers, strict=True):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)


def test_a_geometry_free_export_needs_no_trace(tmp_path):
    path = save_export(
        tmp_path / "plain", random_layers(), chunk_size=H, geometry_features=False,
        activation="relu", max_episode_steps=500,
    )  # fmt: skip
    rule = LearnedHorizon(str(path))
    assert rule.required_fields == ()
    decision = rule.select(ChunkPrediction(np.zeros((H, 4))), LAYOUT)  # unbound: no latency
    assert 1 <= decision.horizon <= H and "k50" not in decision.diagnostics


def test_errors_name_the_file_and_what_was_expected(tmp_path, export):
    with pytest.raises(
        ValueError, match="is neither a directory .*config.json and model.safetensors"
    ):
        make_selector(f"learned[path={tmp_path / 'nowhere'}]")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty/config.json is missing"):
        LearnedHorizon(str(tmp_path / "empty"))
    config = json.loads((export / CONFIG_FILE).read_text())
    (export / CONFIG_FILE).write_text(json.dumps({**config, "format": "other"}))
    with pytest.raises(
        ValueError, match="config.json: expected format 'geoaac-gym-learned-horizon'"
    ):
        LearnedHorizon(str(export))
    (export / CONFIG_FILE).write_text(
        json.dumps({**config, "network": {**config["network"], "hidden": [8, 9]}})
    )
    with pytest.raises(
        ValueError,
        match=r"model.safetensors: W1 has 8 rows, config.json says network.hidden\[1\] = 9",
    ):
        LearnedHorizon(str(export))
    (export / CONFIG_FILE).write_text(
        json.dumps({**config, "network": {**config["network"], "hidden": [8]}})
    )
    with pytest.raises(ValueError, match=r"expected the tensors \['W0', 'b0', 'W_out', 'b_out'\]"):
        LearnedHorizon(str(export))
    (export / CONFIG_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="config.json: not a JSON file"):
        LearnedHorizon(str(export))
    (export / CONFIG_FILE).write_text(json.dumps(config))
    (export / WEIGHTS_FILE).write_bytes(b"garbage")
    with pytest.raises(ValueError, match="model.safetensors: not a safetensors file"):
        LearnedHorizon(str(export))
    with pytest.raises(ValueError, match=r"W_out must have shape \(16, 8\)"):
        save_export(tmp_path / "bad", random_layers()[:-1] + [(np.zeros((15, 8)), np.zeros(15))],
                    chunk_size=H, geometry_features=True, activation="tanh")  # fmt: skip


def test_a_chunk_size_mismatch_is_refused(export):
    rule = LearnedHorizon(str(export))
    with pytest.raises(ValueError, match=r"trained for chunks of H = 16 actions .* got H = 8"):
        rule.bind(context(chunk_size=8, delay=2))
    with pytest.raises(ValueError, match=r"got H = 8"):
        rule.select(ChunkPrediction(np.zeros((8, 4)), velocities=np.ones((8, 8, 4))), LAYOUT)
    with pytest.raises(ValueError, match="needs ChunkPrediction field"):
        rule.select(ChunkPrediction(np.zeros((H, 4))), LAYOUT)
    rule.bind(context())
    steps = [DecisionStep(env_steps=0), DecisionStep(env_steps=250)]
    batch = rule.select_batch([known_trace(), known_trace()], LAYOUT, steps)
    assert [d.diagnostics["step"] for d in batch] == [0, 250]  # each row's own step


# --- SB3's PPO policy, exported -------------------------------------------------------------


def test_the_export_of_a_ppo_policy_equals_sb3_predict(tmp_path, one_torch_thread):
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO

    from geoaac_gym.harness.train_horizon import export_policy

    class Features(gym.Env):  # only the spaces matter: nothing is stepped
        observation_space = gym.spaces.Box(0.0, 1.0, (feature_size(H),), dtype=np.float32)
        action_space = gym.spaces.Discrete(H)

        def reset(self, *, seed=None, options=None):
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), 0.0, True, False, {}

    model = PPO("MlpPolicy", Features(), n_steps=8, batch_size=8, seed=0, device="cpu")
    with torch.no_grad():  # SB3 initialises the logits ~0 (gain 0.01): spread them out
        for parameter in model.policy.action_net.parameters():
            parameter.normal_(0.0, 1.0)
    check = export_policy(
        model, tmp_path / "ppo", chunk_size=H, geometry_features=True, max_episode_steps=500,
        training={"algorithm": "PPO"},
    )  # fmt: skip
    assert check["agree"] == check["observations"] == 256
    obs = np.random.default_rng(3).random((500, feature_size(H)), dtype=np.float32)
    expected, _ = model.predict(obs, deterministic=True)
    ours = np.argmax(load_export(tmp_path / "ppo").logits(obs), axis=1)
    np.testing.assert_array_equal(ours, expected)
    assert len(set(expected.tolist())) > 2
    config = json.loads((tmp_path / "ppo" / CONFIG_FILE).read_text())
    assert config["network"] == {
        "hidden": [64, 64], "activation": "tanh",
        "tensors": {"W0": [64, 38], "b0": [64], "W1": [64, 64], "b1": [64], "W_out": [16, 64], "b_out": [16]},
    }  # fmt: skip
