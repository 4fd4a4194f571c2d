"""Inference latency in ChunkedExecutionWrapper: ``delay_mode`` "hold" and "async"."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

from geoaac_gym import ActionLayout, ChunkedExecutionWrapper, ChunkPrediction
from geoaac_gym.selectors import Fixed

D = 4  # xyz + gripper, like MetaWorld


class Recorder(gym.Env):
    """Records every action it is stepped with; reward = step index; obs = steps so far."""

    def __init__(self) -> None:
        self.action_space = spaces.Box(-100.0, 100.0, (D,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), dtype=np.float64)
        self.actions: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.actions = []
        return np.zeros(1), {}

    def step(self, action):
        self.actions.append(np.array(action))
        n = len(self.actions)
        return np.array([float(n)]), float(n), False, False, {}


LAYOUT = ActionLayout(translation=(0, 1, 2), gripper=3)


def make(h: int, limit: int = 1000, **kwargs) -> ChunkedExecutionWrapper:
    env = gym.wrappers.TimeLimit(Recorder(), limit)
    return ChunkedExecutionWrapper(env, Fixed(h), chunk_size=8, layout=LAYOUT, **kwargs)


def chunk(j: int, gripper: float = 1.0) -> ChunkPrediction:
    """Chunk j: action i is (j, i, 10 j + i, gripper) so every executed action names itself."""
    index = np.arange(8.0)
    return ChunkPrediction(np.stack([np.full(8, j), index, 10 * j + index, np.full(8, gripper)], 1))


def executed(env) -> list[tuple[int, int]]:
    """(chunk, index) of each action the inner env ran; (-1, -1) for a hold action."""
    out = []
    for a in env.unwrapped.actions:
        out.append((-1, -1) if a[0] == 0 and a[1] == 0 and a[2] == 0 else (int(a[0]), int(a[1])))
    return out


def test_zero_delay_is_the_plain_wrapper_bit_for_bit():
    for mode in ("hold", "async"):
        plain, delayed = make(3), make(3, inference_delay=0, delay_mode=mode)
        for env in (plain, delayed):
            env.reset(seed=0)
        for j in range(4):
            a, b = plain.step(chunk(j)), delayed.step(chunk(j))
            np.testing.assert_array_equal(a[0], b[0])
            assert a[1:4] == b[1:4] and a[4]["substep_rewards"] == b[4]["substep_rewards"]
            assert "held" not in b[4] and "overlap" not in b[4]
        assert executed(plain) == executed(delayed)


def test_hold_runs_d_hold_actions_before_each_chunk():
    env = make(3, inference_delay=2, delay_mode="hold")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(chunk(1, gripper=0.5))
    assert (info["held"], info["executed"], info["env_steps"]) == (2, 3, 5)
    assert reward == sum(range(1, 6)) and info["substep_rewards"] == [1.0, 2.0, 3.0, 4.0, 5.0]
    env.step(chunk(2, gripper=-0.7))
    assert executed(env) == [(-1, -1)] * 2 + [(1, 0), (1, 1), (1, 2)] + [(-1, -1)] * 2 + [
        (2, 0),
        (2, 1),
        (2, 2),
    ]
    actions = env.unwrapped.actions
    # Hold = zero deltas, the gripper keeps its last command (0 before the first one).
    np.testing.assert_array_equal(actions[0], [0, 0, 0, 0])
    np.testing.assert_array_equal(actions[5], [0, 0, 0, 0.5])
    env.reset(seed=1)
    env.step(chunk(3))
    np.testing.assert_array_equal(env.unwrapped.actions[0], [0, 0, 0, 0])  # reset forgets it


def test_async_overlaps_the_next_inference_with_the_current_chunk():
    env = make(4, inference_delay=2, delay_mode="async")
    env.reset(seed=0)
    infos = [env.step(chunk(j))[4] for j in range(1, 4)]
    # Step 1: hold during the first inference, then a1[2:4]; a1[4:6] queued.
    # Step 2: a1[4:6] while chunk 2 was computed, then a2[2:4]; and so on.
    assert executed(env) == [(-1, -1)] * 2 + [(1, 2), (1, 3)] + [(1, 4), (1, 5), (2, 2), (2, 3)] + [
        (2, 4),
        (2, 5),
        (3, 2),
        (3, 3),
    ]
    for info in infos:
        assert (info["horizon"], info["overlap"], info["executed"], info["env_steps"]) == (
            4,
            2,
            4,
            4,
        )
        assert not info["clamped"] and info["requested_horizon"] == 4


@pytest.mark.parametrize(("requested", "clamped_to"), [(1, 3), (2, 3), (3, 3), (6, 6), (8, 6)])
def test_async_clamps_the_horizon_and_says_so(requested, clamped_to):
    env = make(requested, inference_delay=2, delay_mode="async")
    env.reset(seed=0)
    info = env.step(chunk(1))[4]
    assert info["horizon"] == clamped_to and info["requested_horizon"] == requested
    assert info["clamped"] == (requested != clamped_to)
    assert info["executed"] == 2 + clamped_to - 2


def test_async_needs_room_for_the_delay():
    with pytest.raises(
        ValueError, match=r"needs chunk_size >= 2 \* inference_delay \+ 1 = 9, got 8"
    ):
        make(4, inference_delay=4, delay_mode="async")
    with pytest.raises(ValueError, match="delay_mode must be one of"):
        make(4, inference_delay=1, delay_mode="wait")
    with pytest.raises(ValueError, match="inference_delay must be an integer >= 0, got -1"):
        make(4, inference_delay=-1)
    with pytest.raises(ValueError, match=r"hold_action must be a finite array of shape \(4,\)"):
        make(4, inference_delay=1, hold_action=[0.0, 0.0])


@settings(max_examples=60, deadline=None)
@given(
    mode=st.sampled_from(["hold", "async"]),
    delay=st.integers(0, 3),
    horizons=st.lists(st.integers(1, 8), min_size=1, max_size=30),
    limit=st.integers(1, 40),
)
def test_step_accounting_and_the_limit_hold(mode, delay, horizons, limit):
    """env steps = executed + held (hold) or executed incl. overlap (async); never over the limit."""
    total = 0
    env = None
    for j, h in enumerate(horizons):
        if env is None:
            env = make(h, limit=limit, inference_delay=delay, delay_mode=mode)
            env.reset(seed=0)
        env.selector = Fixed(h)
        _, _, terminated, truncated, info = env.step(chunk(j))
        steps = info["env_steps"]
        if mode == "hold" and delay:
            assert steps == info["held"] + info["executed"] and info["held"] <= delay
        else:
            assert steps == info["executed"]
        assert len(info["substep_rewards"]) == steps
        total += steps
        assert total == len(env.unwrapped.actions) <= limit
        if truncated:
            assert total == limit
            break
        # Without an end, a step runs exactly its horizon (async) or delay + horizon (hold).
        assert steps == (info["horizon"] if mode == "async" and delay else h + delay)


def test_latency_suffixes_and_latency_ms_reach_the_wrapper():
    import geoaac_gym
    from geoaac_gym.make import latency_steps
    from geoaac_gym.tasks import split_latency

    env = geoaac_gym.make("metaworld/reach-v3@shift-0.2@async-3", selector="fixed-8")
    assert (env.inference_delay, env.delay_mode) == (3, "async")
    assert env.unwrapped.dt == pytest.approx(0.0125)  # MetaWorld: 80 Hz control
    assert geoaac_gym.make("metaworld/reach-v3", latency_ms=37.5).inference_delay == 3
    assert geoaac_gym.make("metaworld/reach-v3", latency_ms=37.6).inference_delay == 4
    assert latency_steps(0.0, 0.01) == 0
    with pytest.raises(ValueError, match="contradicts the task name's latency suffix"):
        geoaac_gym.make("metaworld/reach-v3@delay-2", inference_delay=3)
    with pytest.raises(ValueError, match="not both"):
        geoaac_gym.make("metaworld/reach-v3@delay-2", latency_ms=10.0)
    with pytest.raises(ValueError, match="one latency suffix, got two"):
        split_latency(("delay-1", "async-2"))
    with pytest.raises(ValueError, match="latency_ms must be a finite number >= 0"):
        latency_steps(-1.0, 0.01)
