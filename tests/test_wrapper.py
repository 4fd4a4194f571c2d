"""Integration tests of ChunkedExecutionWrapper on real MuJoCo envs (Reacher-v5, MetaWorld reach-v3).

What is checked against the inner env itself, never against the wrapper's own bookkeeping:
the number of inner steps, the actions the inner env received (clipped), every sub-step
reward and the final observation (by replaying the same actions on a second env made with
the same seed), truncation and termination inside a chunk, the ``info`` contract, each
selector's action space, the spec round-trip and Gymnasium's env checker.

MetaWorld traps: ``reset(seed=)`` is ignored, so the seed is given
to ``gym.make``; the Sawyer env truncates at 500 steps and raises ``ValueError`` on a step
past it, so the wrapper must stop a chunk at truncation.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import geoaac_gym
from geoaac_gym import ActionLayout, ChunkedExecutionWrapper, ChunkPrediction, Decision
from geoaac_gym.selectors import Fixed, GeoAAC, HorizonSelector, MultiSample, make_selector

H, T, N = 16, 8, 20
REACHER_D = 2
MW_LAYOUT = ActionLayout(translation=(0, 1, 2), gripper=3)
SELECTORS = ("fixed-8", "geoaac", "geoaac-uncorrected", "ms", "sa")
#: The action-space fields each selector needs, besides ``actions``.
NEEDED = {
    "fixed-8": (),
    "geoaac": ("velocities",),
    "geoaac-uncorrected": ("velocities",),
    "ms": ("samples",),
    "sa": ("attention",),
}


# --- helpers ---------------------------------------------------------------------------------


class StepRecorder(gym.Wrapper):
    """Counts and records what reaches the inner env: every action, reward and flag."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        self.actions.append(np.array(action, copy=True))
        self.rewards.append(float(reward))
        return obs, reward, terminated, truncated, info


class InjectAt(gym.Wrapper):
    """Sets ``info[key] = value`` (and optionally ``terminated``) at the inner step ``at``."""

    def __init__(self, env: gym.Env, at: int, key: str | None = None, terminate: bool = False):
        super().__init__(env)
        self.at, self.key, self.terminate, self.count = at, key, terminate, 0

    def reset(self, **kwargs):
        self.count = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.count += 1
        if self.count == self.at:
            if self.key is not None:
                info = {**info, self.key: True}
            terminated = terminated or self.terminate
        return obs, reward, terminated, truncated, info


class CountingResets(Fixed):
    """Fixed(h) that counts its ``reset`` calls (selectors may hold per-episode state)."""

    def __init__(self, h: int = 4) -> None:
        super().__init__(h)
        self.resets = 0

    def reset(self, seed=None) -> None:
        self.resets += 1


def reacher(**kwargs) -> gym.Env:
    return gym.make("Reacher-v5", **kwargs)


def metaworld_env(seed: int, **kwargs) -> gym.Env:
    import metaworld  # noqa: F401 - registers the Meta-World ids

    return gym.make(
        "Meta-World/MT1", env_name="reach-v3", seed=seed, disable_env_checker=True, **kwargs
    )


def prediction(rng: np.random.Generator, fields, dim: int, scale: float = 1.0) -> dict:
    """A random prediction dict with ``actions`` (float32, in [-scale, scale]) and ``fields``."""
    out = {"actions": rng.uniform(-scale, scale, (H, dim)).astype(np.float32)}
    if "velocities" in fields:
        # Later actions vary more across the trace, so that GeoAAC's boundary moves around.
        ramp = np.linspace(0.2, 2.0, H)[None, :, None]
        out["velocities"] = (rng.normal(size=(T, H, dim)) * ramp).astype(np.float32)
    if "samples" in fields:
        out["samples"] = rng.uniform(-1, 1, (N, H, dim)).astype(np.float32)
    if "attention" in fields:
        logits = rng.normal(scale=3.0, size=(H, H))
        att = np.exp(logits - logits.max(axis=1, keepdims=True))
        out["attention"] = (att / att.sum(axis=1, keepdims=True)).astype(np.float32)
    return out


def expected_actions(chunk: np.ndarray, executed: int, space: gym.spaces.Box) -> np.ndarray:
    """What the inner env must receive: the first ``executed`` actions, clipped, in its dtype."""
    return np.clip(np.asarray(chunk, np.float64)[:executed], space.low, space.high).astype(
        space.dtype
    )


def replay(env: gym.Env, actions, seed: int | None = None):
    """Step ``actions`` on a fresh env; returns (rewards, last obs, terminated, truncated)."""
    env.reset(seed=seed)
    rewards, obs, terminated, truncated = [], None, False, False
    for action in actions:
        obs, reward, terminated, truncated, _ = env.step(action)
        rewards.append(float(reward))
    return rewards, obs, terminated, truncated


def find_chunked(env: gym.Env) -> ChunkedExecutionWrapper:
    while not isinstance(env, ChunkedExecutionWrapper):
        env = env.env
    return env


def wrapper_chain(env: gym.Env) -> list[type]:
    chain = [type(env)]
    while hasattr(env, "env"):
        env = env.env
        chain.append(type(env))
    return chain


def elapsed(env: gym.Env) -> int:
    """The inner TimeLimit's step count (the env's own count, not the wrapper's)."""
    while not isinstance(env, gym.wrappers.TimeLimit):
        env = env.env
    return env._elapsed_steps


# --- inner steps, rewards, observations ---------------------------------------------------------


@pytest.mark.parametrize("selector", SELECTORS)
def test_inner_env_advances_exactly_executed_steps_and_replays_exactly(selector):
    rng = np.random.default_rng(1)
    recorder = StepRecorder(reacher())
    env = ChunkedExecutionWrapper(recorder, selector, chunk_size=H, denoising_steps=T)
    env.reset(seed=5)
    total, chunks, substep_rewards, executed_list = 0, [], [], []
    done = False
    while not done:
        pred = prediction(rng, NEEDED[selector], REACHER_D)
        obs, reward, terminated, truncated, info = env.step(pred)
        done = terminated or truncated
        total += info["executed"]
        executed_list.append(info["executed"])
        assert recorder.steps == total == elapsed(env)
        assert 1 <= info["executed"] <= info["horizon"] <= H
        if not done:
            assert info["executed"] == info["horizon"]
        chunks.append(expected_actions(pred["actions"], info["executed"], env.env.action_space))
        substep_rewards += info["substep_rewards"]
        assert reward == sum(info["substep_rewards"])
    assert truncated and not terminated and total == 50  # Reacher-v5's TimeLimit
    sent = np.concatenate(chunks)
    np.testing.assert_array_equal(np.stack(recorder.actions), sent)
    assert substep_rewards == recorder.rewards

    rewards, last_obs, r_terminated, r_truncated = replay(reacher(), sent, seed=5)
    assert rewards == substep_rewards  # reward by reward, exactly
    np.testing.assert_array_equal(last_obs, obs)
    assert (r_terminated, r_truncated) == (terminated, truncated)


def test_clipping_to_the_inner_action_space():
    recorder = StepRecorder(reacher())
    env = ChunkedExecutionWrapper(recorder, Fixed(6), chunk_size=H)
    env.reset(seed=0)
    chunk = np.zeros((H, REACHER_D))
    chunk[:, 0] = np.linspace(-7.0, 7.0, H)
    chunk[:, 1] = 0.25
    chunk[2, 1] = 1e6
    env.step({"actions": chunk})
    sent = np.stack(recorder.actions)
    assert sent.shape == (6, REACHER_D) and sent.dtype == np.float32
    np.testing.assert_array_equal(sent[:, 0], np.clip(chunk[:6, 0], -1, 1).astype(np.float32))
    np.testing.assert_array_equal(sent[:, 1], np.float32([0.25, 0.25, 1.0, 0.25, 0.25, 0.25]))
    assert env.action_space["actions"].contains(np.clip(chunk, -1, 1).astype(np.float32))


def test_nonfinite_actions_are_rejected_before_any_step():
    env = ChunkedExecutionWrapper(reacher(), "fixed-4", chunk_size=H)
    env.reset(seed=0)
    chunk = np.zeros((H, REACHER_D))
    chunk[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"actions must be finite"):
        env.step({"actions": chunk})
    assert elapsed(env) == 0


def test_metaworld_same_seed_same_trajectory_and_replay():
    rng = np.random.default_rng(3)
    recorder = StepRecorder(metaworld_env(seed=11))
    env = ChunkedExecutionWrapper(recorder, "geoaac", chunk_size=H, layout=MW_LAYOUT)
    env.reset()  # MetaWorld ignores reset(seed=): the seed was given at make time
    obs_list, substep_rewards = [], []
    for _ in range(6):
        obs, reward, _, _, info = env.step(prediction(rng, ("velocities",), 4, scale=1.5))
        obs_list.append(obs)
        substep_rewards += info["substep_rewards"]
    assert recorder.steps == len(substep_rewards) == elapsed(env)
    rewards, last_obs, _, _ = replay(metaworld_env(seed=11), recorder.actions)
    assert rewards == substep_rewards
    np.testing.assert_array_equal(last_obs, obs_list[-1])
    assert np.abs(np.stack(recorder.actions)).max() <= 1.0  # scale 1.5 was clipped


# --- truncation and termination inside a chunk -----------------------------------------------


def test_metaworld_truncation_at_500_stops_the_16th_chunk():
    rng = np.random.default_rng(0)
    recorder = StepRecorder(metaworld_env(seed=2))
    env = ChunkedExecutionWrapper(recorder, Fixed(32), chunk_size=32, layout=MW_LAYOUT)
    env.reset()
    executed, sent = [], []
    for i in range(16):
        chunk = rng.uniform(-1, 1, (32, 4)).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step({"actions": chunk})
        executed.append(info["executed"])
        sent.append(chunk[: info["executed"]])
        assert info["horizon"] == 32
        assert truncated == (i == 15) and not terminated
        assert len(info["substep_rewards"]) == info["executed"]
    assert executed == [32] * 15 + [500 - 15 * 32]
    assert recorder.steps == 500
    # The raw Sawyer env would raise ValueError past 500 steps; the wrapper refuses first.
    with pytest.raises(RuntimeError, match=r"terminated or truncated; call reset\(\)"):
        env.step({"actions": np.zeros((32, 4))})
    assert recorder.steps == 500

    rewards, last_obs, _, r_truncated = replay(metaworld_env(seed=2), np.concatenate(sent))
    assert rewards == recorder.rewards and r_truncated
    np.testing.assert_array_equal(last_obs, obs)

    env.reset()  # a new episode runs whole chunks again
    _, _, _, truncated, info = env.step({"actions": np.zeros((32, 4))})
    assert info["executed"] == 32 and not truncated and recorder.steps == 532


@pytest.mark.parametrize("max_steps", [50, 20])
def test_reacher_truncation_mid_chunk(max_steps):
    kwargs = {} if max_steps == 50 else {"max_episode_steps": max_steps}
    recorder = StepRecorder(reacher(**kwargs))
    env = ChunkedExecutionWrapper(recorder, Fixed(16), chunk_size=16)
    env.reset(seed=0)
    executed, truncated = [], False
    while not truncated:
        *_, truncated, info = env.step({"actions": np.full((16, 2), 0.1)})
        executed.append(info["executed"])
    full, rest = divmod(max_steps, 16)
    assert executed == [16] * full + ([rest] if rest else [])
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({"actions": np.zeros((16, 2))})
    assert recorder.steps == max_steps
    env.reset(seed=0)
    assert env.step({"actions": np.zeros((16, 2))})[4]["executed"] == 16


def test_termination_mid_chunk_stops_the_chunk():
    recorder = StepRecorder(InjectAt(reacher(), at=11, terminate=True))
    env = ChunkedExecutionWrapper(recorder, Fixed(8), chunk_size=H)
    env.reset(seed=0)
    assert env.step({"actions": np.zeros((H, 2))})[4]["executed"] == 8
    _, _, terminated, truncated, info = env.step({"actions": np.zeros((H, 2))})
    assert terminated and not truncated
    assert (info["horizon"], info["executed"], recorder.steps) == (8, 3, 11)
    with pytest.raises(RuntimeError, match=r"after the episode terminated .* call reset\(\) first"):
        env.step({"actions": np.zeros((H, 2))})
    assert recorder.steps == 11


@pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")
def test_metaworld_success_terminates_inside_a_chunk():
    from metaworld.policies import ENV_POLICY_MAP

    policy = ENV_POLICY_MAP["reach-v3"]()
    env = ChunkedExecutionWrapper(
        metaworld_env(seed=0, terminate_on_success=True),
        "fixed-5",
        chunk_size=8,
        layout=MW_LAYOUT,
        return_substeps=True,
    )
    obs, _ = env.reset()
    for _ in range(100):
        obs, _, terminated, truncated, info = env.step(
            {"actions": np.tile(policy.get_action(obs), (8, 1))}
        )
        if terminated or truncated:
            break
    assert terminated and not truncated
    assert info["success"] is True
    assert info["executed"] <= info["horizon"] == 5
    assert info["substep_infos"][-1]["success"] == 1.0  # MetaWorld's own flag at that step
    assert not any(i["success"] for i in info["substep_infos"][:-1])


# --- info ------------------------------------------------------------------------------------


def test_info_contents():
    env = ChunkedExecutionWrapper(reacher(), "geoaac", chunk_size=H)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    pred = prediction(rng, ("velocities",), 2)
    _, reward, _, _, info = env.step(pred)
    decision = env.selector.select(ChunkPrediction.from_dict(pred), env.layout)
    assert info["horizon"] == decision.horizon
    assert info["executed"] == decision.horizon
    assert isinstance(info["substep_rewards"], list)
    assert len(info["substep_rewards"]) == info["executed"]
    assert reward == sum(info["substep_rewards"])
    assert all(isinstance(r, float) for r in info["substep_rewards"])
    assert info["success"] is False
    assert info["selector"] == "geoaac"
    assert set(info["diagnostics"]) == set(decision.diagnostics)
    for key, value in decision.diagnostics.items():
        np.testing.assert_array_equal(info["diagnostics"][key], value)
    assert {"reward_dist", "reward_ctrl"} <= set(info)  # the last sub-step's own info
    assert "substep_observations" not in info and "substep_infos" not in info


@pytest.mark.parametrize("key", ["success", "is_success"])
def test_success_is_any_substep(key):
    env = ChunkedExecutionWrapper(InjectAt(reacher(), at=3, key=key), Fixed(6), chunk_size=H)
    env.reset(seed=0)
    info = env.step({"actions": np.zeros((H, 2))})[4]
    assert info["success"] is True  # reported at sub-step 3 of 6 only
    info = env.step({"actions": np.zeros((H, 2))})[4]
    assert info["success"] is False


def test_return_substeps():
    recorder = StepRecorder(reacher())
    env = ChunkedExecutionWrapper(recorder, Fixed(7), chunk_size=H, return_substeps=True)
    env.reset(seed=4)
    obs, _, _, _, info = env.step({"actions": np.full((H, 2), 0.3)})
    assert len(info["substep_observations"]) == len(info["substep_infos"]) == 7
    np.testing.assert_array_equal(info["substep_observations"][-1], obs)
    assert all("reward_dist" in i for i in info["substep_infos"])
    # the observations are the inner env's, in order: replay and compare each
    check = reacher()
    check.reset(seed=4)
    for sub_obs in info["substep_observations"]:
        np.testing.assert_array_equal(check.step(np.full(2, 0.3, np.float32))[0], sub_obs)
    # truncation: the lists stop with the episode (7 x 7 = 49, then 1 of 7)
    truncated = False
    while not truncated:
        obs, _, _, truncated, info = env.step({"actions": np.zeros((H, 2))})
    assert recorder.steps == 50 and info["executed"] == 1
    assert len(info["substep_observations"]) == len(info["substep_infos"]) == 1
    np.testing.assert_array_equal(info["substep_observations"][0], obs)


# --- selectors through the wrapper -------------------------------------------------------------


@pytest.mark.parametrize("selector", SELECTORS)
def test_action_space_has_exactly_the_needed_fields(selector):
    env = ChunkedExecutionWrapper(reacher(), selector, chunk_size=H, denoising_steps=T)
    shapes = {
        "actions": (H, 2),
        "velocities": (T, H, 2),
        "samples": (N, H, 2),
        "attention": (H, H),
    }
    assert set(env.action_space.keys()) == {"actions", *NEEDED[selector]}
    for key, space in env.action_space.items():
        assert space.shape == shapes[key], key
    np.testing.assert_array_equal(env.action_space["actions"].low, -np.ones((H, 2)))
    assert env.selector.label == selector
    assert env.selector.required_fields == NEEDED[selector]


def test_action_space_follows_num_samples_and_inner_bounds():
    env = ChunkedExecutionWrapper(
        metaworld_env(seed=0), "ms", chunk_size=8, num_samples=5, layout=MW_LAYOUT
    )
    assert env.action_space["samples"].shape == (5, 8, 4)
    assert env.action_space["actions"].shape == (8, 4)
    assert env.num_samples == 5
    np.testing.assert_array_equal(env.layout.low, -np.ones(4))
    assert env.layout.gripper == 3


@pytest.mark.parametrize("selector", SELECTORS)
def test_each_selector_runs_and_matches_its_own_decision(selector):
    env = ChunkedExecutionWrapper(
        reacher(max_episode_steps=1000), selector, chunk_size=H, denoising_steps=T
    )
    reference = make_selector(selector)
    env.reset(seed=0)
    env.action_space.seed(0)
    rng = np.random.default_rng(7)
    horizons = []
    for i in range(6):
        pred = env.action_space.sample() if i % 2 else prediction(rng, NEEDED[selector], 2)
        assert env.action_space.contains({k: np.asarray(v, np.float32) for k, v in pred.items()})
        *_, info = env.step(pred)
        expected = reference.select(ChunkPrediction.from_dict(pred), env.layout)
        assert info["horizon"] == expected.horizon
        assert info["executed"] == info["horizon"]
        assert info["selector"] == selector
        horizons.append(info["horizon"])
    assert all(1 <= h <= H for h in horizons)
    if selector == "fixed-8":
        assert horizons == [8] * 6


@pytest.mark.parametrize("selector", SELECTORS)
def test_chunkprediction_and_dict_inputs_are_identical(selector):
    env_a = ChunkedExecutionWrapper(reacher(), selector, chunk_size=H)
    env_b = ChunkedExecutionWrapper(reacher(), selector, chunk_size=H)
    obs_a, _ = env_a.reset(seed=9)
    obs_b, _ = env_b.reset(seed=9)
    np.testing.assert_array_equal(obs_a, obs_b)
    rng = np.random.default_rng(2)
    for _ in range(3):
        pred = prediction(rng, NEEDED[selector], 2)
        out_a = env_a.step(pred)
        out_b = env_b.step(ChunkPrediction(**pred))
        np.testing.assert_array_equal(out_a[0], out_b[0])
        assert out_a[1:4] == out_b[1:4]
        info_a, info_b = out_a[4], out_b[4]
        assert info_a["horizon"] == info_b["horizon"]
        assert info_a["substep_rewards"] == info_b["substep_rewards"]
        assert set(info_a["diagnostics"]) == set(info_b["diagnostics"])
        for key in info_a["diagnostics"]:
            np.testing.assert_array_equal(info_a["diagnostics"][key], info_b["diagnostics"][key])


BAD_INPUTS = [
    ("fixed-8", {"actions": np.zeros((15, 2))}, r"actions must have shape \(16, 2\)"),
    ("fixed-8", {"actions": np.zeros((16, 3))}, r"actions must have shape \(16, 2\)"),
    ("fixed-8", {"actions": np.zeros(16)}, r"actions must have shape \(H, D\)"),
    ("fixed-8", {}, r"actions is required"),
    ("fixed-8", {"actions": np.zeros((16, 2)), "foo": 1}, r"unknown prediction field"),
    ("fixed-8", np.zeros((16, 2)), r"takes a ChunkPrediction or a dict"),
    (
        "geoaac",
        {"actions": np.zeros((16, 2))},
        r"needs ChunkPrediction field\(s\) \['velocities'\]",
    ),
    (
        "geoaac",
        {"actions": np.zeros((16, 2)), "velocities": np.ones((7, 16, 2))},
        r"velocities must have shape \(8, 16, 2\)",
    ),
    (
        "geoaac",
        {"actions": np.zeros((16, 2)), "velocities": np.ones((8, 15, 2))},
        r"velocities must have shape \(T, H, D\)",
    ),
    (
        "geoaac",
        {"actions": np.zeros((16, 2)), "velocities": np.ones((8, 16, 2)), "times": np.ones(8)},
        r"times must be strictly",
    ),
    ("ms", {"actions": np.zeros((16, 2))}, r"needs ChunkPrediction field\(s\) \['samples'\]"),
    (
        "ms",
        {"actions": np.zeros((16, 2)), "samples": np.zeros((5, 16, 2))},
        r"samples must have shape \(20, 16, 2\)",
    ),
    (
        "sa",
        {"actions": np.zeros((16, 2)), "attention": np.ones((15, 15))},
        r"attention must have shape \(H, H\)",
    ),
    (
        "sa",
        {"actions": np.zeros((16, 2)), "attention": -np.ones((16, 16))},
        r"attention must be non-negative",
    ),
]


@pytest.mark.parametrize(("selector", "action", "match"), BAD_INPUTS)
def test_wrong_inputs_raise_clear_errors_without_stepping(selector, action, match):
    env = ChunkedExecutionWrapper(reacher(), selector, chunk_size=H, denoising_steps=T)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)
    assert elapsed(env) == 0
    # the episode is still usable
    good = prediction(np.random.default_rng(0), NEEDED[selector], 2)
    assert env.step(good)[4]["executed"] >= 1


@pytest.mark.parametrize(
    ("selector", "action", "message"),
    [
        (  # a policy trained for D=7 on this D=2 env: the action dimension is what is wrong
            "geoaac",
            {"actions": np.zeros((16, 7)), "velocities": np.ones((8, 16, 7))},
            "this env's actions have D=2 dims (chunk_size=16): actions must have shape (16, 2), "
            "got (16, 7)",
        ),
        (
            "ms",
            {"actions": np.zeros((8, 2)), "samples": np.zeros((20, 8, 2))},
            "this env's actions have D=2 dims (chunk_size=16): actions must have shape (16, 2), "
            "got (8, 2)",
        ),
        (
            "geoaac",
            {"actions": np.zeros((16, 2)), "velocities": np.ones((4, 16, 2))},
            "this env's actions have D=2 dims (chunk_size=16), denoising_steps=8: velocities "
            "must have shape (8, 16, 2), got (4, 16, 2)",
        ),
        (
            "ms",
            {"actions": np.zeros((16, 2)), "samples": np.zeros((5, 16, 2))},
            "num_samples=20: samples must have shape (20, 16, 2), got (5, 16, 2)",
        ),
    ],
)
def test_a_wrong_shape_names_what_this_env_expects(selector, action, message):
    env = ChunkedExecutionWrapper(reacher(), selector, chunk_size=H, denoising_steps=T)
    env.reset(seed=0)
    with pytest.raises(ValueError) as err:
        env.step(action)
    assert message in str(err.value)
    if "actions must" in message:  # nothing about the other fields' sizes
        assert "num_samples" not in str(err.value) and "velocities" not in str(err.value)


def test_constructor_errors():
    with pytest.raises(ValueError, match="Box of shape"):
        ChunkedExecutionWrapper(gym.make("CartPole-v1"), "fixed-4")
    with pytest.raises(ValueError, match="chunk_size must be an integer >= 1"):
        ChunkedExecutionWrapper(reacher(), "fixed-4", chunk_size=0)
    with pytest.raises(ValueError, match="unknown selector"):
        ChunkedExecutionWrapper(reacher(), "nope")
    with pytest.raises(ValueError, match="out of range"):
        ChunkedExecutionWrapper(reacher(), "geoaac", layout=MW_LAYOUT)  # gripper 3, D = 2


def test_times_argument_labels_the_trace():
    times = np.linspace(1.0, 0.0, T, endpoint=False)  # openpi/LeRobot: descending
    env = ChunkedExecutionWrapper(reacher(), "geoaac", chunk_size=H, times=times)
    env.reset(seed=0)
    rng = np.random.default_rng(5)
    selector = GeoAAC()
    for _ in range(3):
        pred = prediction(rng, ("velocities",), 2)
        uneven = np.cumsum(rng.uniform(0.05, 0.3, T))
        with_times = selector.select(ChunkPrediction(**pred, times=times), env.layout)
        assert env.step(pred)[4]["horizon"] == with_times.horizon
        own = selector.select(ChunkPrediction(**pred, times=uneven), env.layout)
        assert env.step({**pred, "times": uneven})[4]["horizon"] == own.horizon


def test_ms_executed_sample_mean_executes_the_chosen_sample():
    recorder = StepRecorder(reacher())
    selector = MultiSample(executed_sample="mean", move_threshold=100.0)
    env = ChunkedExecutionWrapper(recorder, selector, chunk_size=H)
    env.reset(seed=0)
    pred = prediction(np.random.default_rng(0), ("samples",), 2)
    *_, info = env.step(pred)
    index = info["diagnostics"]["executed_sample"]
    np.testing.assert_array_equal(
        np.stack(recorder.actions), pred["samples"][index][: info["executed"]]
    )


def test_reset_resets_the_selector_and_the_episode_flag():
    selector = CountingResets(4)
    env = ChunkedExecutionWrapper(reacher(max_episode_steps=4), selector, chunk_size=8)
    assert env.selector is selector
    env.reset(seed=0)
    assert selector.resets == 1
    assert env.step({"actions": np.zeros((8, 2))})[3]  # truncated after 4
    env.reset()
    assert selector.resets == 2
    assert env.step({"actions": np.zeros((8, 2))})[4]["executed"] == 4


def test_custom_selector_instance():
    class Two(HorizonSelector):
        name = "two"

        def _select(self, pred, layout, step):
            from geoaac_gym import Decision

            return Decision(2, {"note": "always two"})

    env = ChunkedExecutionWrapper(reacher(), Two(), chunk_size=H)
    env.reset(seed=0)
    *_, info = env.step({"actions": np.zeros((H, 2))})
    assert (info["horizon"], info["executed"], info["selector"]) == (2, 2, "two")
    assert info["diagnostics"] == {"note": "always two"}


# --- MetaWorld with a layout ------------------------------------------------------------------


@pytest.mark.parametrize("selector", ["geoaac", "ms"])
def test_metaworld_with_layout(selector):
    fields = NEEDED[selector]
    env = ChunkedExecutionWrapper(
        metaworld_env(seed=4), selector, chunk_size=H, layout=MW_LAYOUT, return_substeps=True
    )
    assert env.layout.translation == (0, 1, 2) and env.layout.gripper == 3
    assert env.layout.rotation == ()
    np.testing.assert_array_equal(env.layout.high, np.ones(4))
    reference = make_selector(selector)
    env.reset()
    rng = np.random.default_rng(8)
    for _ in range(4):
        pred = prediction(rng, fields, 4, scale=0.6)
        *_, info = env.step(pred)
        assert info["horizon"] == reference.select(ChunkPrediction(**pred), env.layout).horizon
        assert info["success"] == any(i["success"] for i in info["substep_infos"])
        if selector == "geoaac":
            # the motion bound sees the translation only: the gripper column does not count
            actions = np.asarray(pred["actions"], np.float64)
            assert info["diagnostics"]["motion"] == pytest.approx(
                np.linalg.norm(actions[:, :3].sum(axis=0))
            )


# --- spec round-trip --------------------------------------------------------------------------


def _trajectory(env: gym.Env, seed: int, steps: int = 4):
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    fields = tuple(k for k in find_chunked(env).action_space.keys() if k != "actions")
    for _ in range(steps):
        ob, reward, terminated, truncated, info = env.step(prediction(rng, fields, 2))
        out.append((ob, reward, terminated, truncated, info["horizon"], info["executed"]))
        if terminated or truncated:
            break
    return out


def _assert_same_trajectory(a, b):
    assert len(a) == len(b)
    np.testing.assert_array_equal(a[0], b[0])
    for x, y in zip(a[1:], b[1:], strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]


def _assert_rebuilt(original: gym.Env, rebuilt: gym.Env):
    assert wrapper_chain(rebuilt) == wrapper_chain(original)
    a, b = find_chunked(original), find_chunked(rebuilt)
    assert b.selector.label == a.selector.label
    assert (b.chunk_size, b.denoising_steps, b.num_samples) == (
        a.chunk_size,
        a.denoising_steps,
        a.num_samples,
    )
    assert b.layout == a.layout
    assert b.action_space == a.action_space
    assert rebuilt.spec == original.spec
    _assert_same_trajectory(_trajectory(original, 3), _trajectory(rebuilt, 3))


@pytest.mark.parametrize("selector", ["geoaac", "fixed-8", "ms"])
def test_spec_round_trip_of_a_wrapped_env(selector):
    env = ChunkedExecutionWrapper(reacher(), selector, chunk_size=H)
    assert env.spec.additional_wrappers[-1].name == "ChunkedExecutionWrapper"
    _assert_rebuilt(env, gym.make(env.spec))


def test_spec_round_trip_keeps_a_layout_and_selector_kwargs():
    env = ChunkedExecutionWrapper(
        reacher(),
        "geoaac",
        chunk_size=12,
        denoising_steps=5,
        layout=ActionLayout(translation=(0,)),
        selector_kwargs={"k_min": 2, "alpha": 0.5},
    )
    rebuilt = gym.make(env.spec)
    assert (rebuilt.selector.k_min, rebuilt.selector.alpha) == (2, 0.5)
    assert rebuilt.layout.translation == (0,)
    assert rebuilt.action_space["velocities"].shape == (5, 12, 2)


def test_spec_round_trip_of_the_registered_id():
    env = gym.make(
        geoaac_gym.CHUNKED_ENV_ID,
        env_id="Reacher-v5",
        selector="geoaac",
        chunk_size=16,
        denoising_steps=8,
    )
    chunked = find_chunked(env)
    assert (chunked.selector.label, chunked.chunk_size, chunked.denoising_steps) == (
        "geoaac",
        16,
        8,
    )
    assert env.spec.id == geoaac_gym.CHUNKED_ENV_ID
    # The entry point builds the wrapper itself: the spec must not also list it (or the inner
    # env's TimeLimit) as wrappers to re-apply around the rebuilt env.
    assert env.spec.additional_wrappers == ()
    assert env.spec.max_episode_steps is None
    assert env.spec.to_json()  # plain kwargs: serialisable (Minari stores env.spec)
    rebuilt = gym.make(env.spec)
    _assert_rebuilt(env, rebuilt)
    _assert_rebuilt(env, gym.make(rebuilt.spec))  # and again: the rebuild is a fixed point


def test_spec_round_trip_of_the_registered_id_with_a_chunk_time_limit():
    env = gym.make(
        geoaac_gym.CHUNKED_ENV_ID, env_id="Reacher-v5", selector="fixed-4", max_episode_steps=3
    )
    assert isinstance(env, gym.wrappers.TimeLimit)  # 3 chunks, outside the wrapper
    rebuilt = gym.make(env.spec)
    _assert_rebuilt(env, rebuilt)
    assert len(_trajectory(rebuilt, 0, steps=10)) == 1 + 3


def test_spec_round_trip_of_the_make_helper():
    env = geoaac_gym.make("Reacher-v5", selector="sa", chunk_size=H, max_episode_steps=40)
    assert env.spec.max_episode_steps == 40
    rebuilt = gym.make(env.spec)
    _assert_rebuilt(env, rebuilt)
    assert rebuilt.env._max_episode_steps == 40


def test_registered_id_rejects_unknown_arguments():
    with pytest.raises(ValueError, match="unknown argument"):
        gym.make(geoaac_gym.CHUNKED_ENV_ID, env_id="Reacher-v5", chunk=16)


def test_spec_round_trip_of_the_registered_id_on_metaworld():
    import metaworld  # noqa: F401

    env = gym.make(
        geoaac_gym.CHUNKED_ENV_ID,
        env_id="Meta-World/MT1",
        env_kwargs={"env_name": "reach-v3", "seed": 6, "disable_env_checker": True},
        selector="geoaac",
        chunk_size=H,
        layout=MW_LAYOUT,
    )
    rebuilt = gym.make(env.spec)
    assert wrapper_chain(rebuilt) == wrapper_chain(env)
    assert find_chunked(rebuilt).layout == find_chunked(env).layout
    rng_a, rng_b = np.random.default_rng(0), np.random.default_rng(0)
    np.testing.assert_array_equal(env.reset()[0], rebuilt.reset()[0])
    for _ in range(5):
        out_a = env.step(prediction(rng_a, ("velocities",), 4))
        out_b = rebuilt.step(prediction(rng_b, ("velocities",), 4))
        np.testing.assert_array_equal(out_a[0], out_b[0])
        assert out_a[1] == out_b[1] and out_a[4]["executed"] == out_b[4]["executed"]


# --- Gymnasium's env checker ----------------------------------------------------------------


@pytest.mark.parametrize("selector", SELECTORS)
def test_check_env_passes_on_the_wrapped_reacher(selector):
    env = ChunkedExecutionWrapper(reacher(), selector, chunk_size=H)
    # The render check would open a "human" window (no display here); all else is checked.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "env differs from env.unwrapped", infinite obs bounds
        check_env(env, skip_render_check=True)


def test_check_env_passes_on_the_registered_id():
    env = gym.make(geoaac_gym.CHUNKED_ENV_ID, env_id="Reacher-v5", selector="geoaac")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)


# --------------------------------------------------------- the env's own action layout


def test_raw_wrapper_uses_the_tasks_layout_like_make():
    """Bug fixed in 0.2.0: ``ChunkedExecutionWrapper(gym.make(task), "ms")`` used
    ``ActionLayout.for_box`` (no gripper), so MS's toggle term and the hold action differed
    from ``geoaac_gym.make(task, ...)``. The task's env now carries its layout."""
    raw = ChunkedExecutionWrapper(
        gym.make("metaworld/push-v3"), "ms", inference_delay=1, delay_mode="hold"
    )
    made = geoaac_gym.make("metaworld/push-v3", selector="ms", inference_delay=1)
    assert raw.layout == made.layout
    assert raw.layout.gripper == 3 and raw.layout.translation == (0, 1, 2)
    assert raw.unwrapped.action_layout.gripper == 3

    # The gripper's toggle term of MS's movement (0.2 per prefix once the binarised gripper
    # toggles) is in the raw wrapper's decision too, and the hold action repeats the gripper.
    rng = np.random.default_rng(0)
    actions = np.zeros((16, 4))
    actions[8:, 3] = 1.0  # the gripper closes at action 9: +0.2 from prefix 9 on
    samples = np.clip(actions + 0.01 * rng.standard_normal((20, 16, 4)), -1, 1)
    samples[0] = actions
    pred = ChunkPrediction(actions, samples=samples)
    for env in (raw, made):
        env.reset(seed=0)
        _, _, _, _, info = env.step(pred)
        movement = info["diagnostics"]["movement"]
        assert movement[8] == pytest.approx(movement[7] + 0.2)
        assert env.hold_action()[3] == pytest.approx(1.0)


def test_wrapper_without_a_carried_layout_falls_back_to_the_box():
    env = ChunkedExecutionWrapper(gym.make("Reacher-v5"), "fixed-4")
    assert env.layout.translation == (0, 1) and env.layout.gripper is None


def test_info_reports_the_chunk_it_executed_from():
    env = geoaac_gym.make("metaworld/reach-v3", selector="ms[executed_sample=mean]")
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    samples = np.clip(0.3 * rng.standard_normal((20, 16, 4)), -1, 1)
    pred = ChunkPrediction(samples[0], samples=samples)
    _, _, _, _, info = env.step(pred)
    chosen = info["diagnostics"]["executed_sample"]
    assert chosen != 0  # the mean-nearest sample is not sample 0 here
    np.testing.assert_array_equal(info["executed_chunk"], samples[chosen])


# --- step_with_decision: the second half of step ------------------------------------------------


def same_step(out_a, out_b) -> None:
    """Two steps' (obs, reward, terminated, truncated, info) are equal, diagnostics included."""
    np.testing.assert_array_equal(out_a[0], out_b[0])
    assert out_a[1:4] == out_b[1:4]
    info_a, info_b = out_a[4], out_b[4]
    assert set(info_a) == set(info_b)
    for key in info_a:
        if key == "diagnostics":
            assert set(info_a[key]) == set(info_b[key])
            for name in info_a[key]:
                np.testing.assert_array_equal(info_a[key][name], info_b[key][name])
        else:
            np.testing.assert_array_equal(info_a[key], info_b[key])


@settings(max_examples=12, deadline=None)
@given(
    selector=st.sampled_from(SELECTORS + ("ms[executed_sample=mean]",)),
    delay=st.integers(0, 3),
    mode=st.sampled_from(["hold", "async"]),
    seed=st.integers(0, 2**16),
)
def test_step_is_select_then_step_with_decision(selector, delay, mode, seed):
    """Property: ``step(pred)`` == ``step_with_decision(pred, selector.select(pred, layout))``
    step by step (obs, rewards, flags, the whole info), with or without inference latency."""
    kwargs = dict(chunk_size=H, inference_delay=delay, delay_mode=mode, return_substeps=True)
    env_a = ChunkedExecutionWrapper(reacher(max_episode_steps=60), selector, **kwargs)
    env_b = ChunkedExecutionWrapper(reacher(max_episode_steps=60), selector, **kwargs)
    env_a.reset(seed=seed)
    env_b.reset(seed=seed)
    rng = np.random.default_rng(seed)
    fields = NEEDED[selector.split("[")[0]]
    done = False
    while not done:
        pred = prediction(rng, fields, REACHER_D)
        decision = env_b.selector.select(ChunkPrediction(**pred), env_b.layout)
        out_a, out_b = env_a.step(pred), env_b.step_with_decision(pred, decision)
        same_step(out_a, out_b)
        done = out_a[2] or out_a[3]


def test_step_with_decision_runs_the_given_decision_not_the_selectors():
    recorder = StepRecorder(reacher())
    env = ChunkedExecutionWrapper(recorder, "fixed-4", chunk_size=H)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    pred = prediction(rng, (), REACHER_D)
    chosen = rng.uniform(-1, 1, (H, REACHER_D))
    *_, info = env.step_with_decision(pred, Decision(7, {"why": "given"}, actions=chosen))
    assert (info["horizon"], info["executed"], recorder.steps) == (7, 7, 7)
    assert info["selector"] == "fixed-4" and info["diagnostics"] == {"why": "given"}
    np.testing.assert_array_equal(info["executed_chunk"], chosen)
    np.testing.assert_array_equal(
        np.stack(recorder.actions), expected_actions(chosen, 7, env.env.action_space)
    )


@pytest.mark.parametrize(
    ("decision", "match"),
    [
        (Decision(H + 1), r"decision.horizon must be in \[1, chunk_size=16\], got 17"),
        (8, r"decision must be a Decision, got int"),
        ({"horizon": 8}, r"decision must be a Decision, got dict"),
        (
            Decision(8, actions=np.zeros((H, 3))),
            r"decision.actions must be None or have shape \(k, 2\) with horizon=\d+ <= k <= chunk_size=16, got \(16, 3\)",
        ),
    ],
)
def test_step_with_decision_rejects_a_bad_decision_without_stepping(decision, match):
    env = ChunkedExecutionWrapper(reacher(), "fixed-8", chunk_size=H)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step_with_decision({"actions": np.zeros((H, REACHER_D))}, decision)
    assert elapsed(env) == 0
    assert (
        env.step_with_decision({"actions": np.zeros((H, REACHER_D))}, Decision(H))[4]["executed"]
        == H
    )


def test_step_with_decision_validates_the_action_as_step_does():
    env = ChunkedExecutionWrapper(reacher(), "geoaac", chunk_size=H, denoising_steps=T)
    env.reset(seed=0)
    bad = {"actions": np.zeros((H, REACHER_D)), "velocities": np.ones((7, H, REACHER_D))}
    with pytest.raises(ValueError, match=r"velocities must have shape \(8, 16, 2\)"):
        env.step_with_decision(bad, Decision(4))
    with pytest.raises(ValueError, match=r"needs ChunkPrediction field\(s\) \['velocities'\]"):
        env.step({"actions": np.zeros((H, REACHER_D))})
    assert elapsed(env) == 0


def test_step_with_decision_after_the_episode_ended_raises():
    env = ChunkedExecutionWrapper(reacher(max_episode_steps=4), "fixed-8", chunk_size=8)
    env.reset(seed=0)
    assert env.step_with_decision({"actions": np.zeros((8, 2))}, Decision(8))[3]
    with pytest.raises(RuntimeError, match=r"step_with_decision\(\) called after the episode"):
        env.step_with_decision({"actions": np.zeros((8, 2))}, Decision(8))
