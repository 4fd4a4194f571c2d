"""ACT's temporal ensembling (``temporal-ensemble``): the hand cases, invariants against an
offline weighted average written here from the rule, the latency timelines and a real env.

The offline reference takes, for each time t, the predictions of every chunk that covers t
(query time q with q <= t - d and t - q < H), oldest first, and averages them with weights
exp(-k · i): the rule as stated, computed from scratch, never through the running averages.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

import geoaac_gym
from geoaac_gym import ActionLayout, ChunkBatch, ChunkedExecutionWrapper, ChunkPrediction
from geoaac_gym.selectors import (
    SELECTOR_NAMES,
    MethodKind,
    TemporalEnsemble,
    make_selector,
    method_spec,
)

ONE_DIM = ActionLayout(translation=(0,))
FAST = settings(max_examples=60, deadline=None)


def hand_chunks() -> list[np.ndarray]:
    """The hand cases' stream: 1-D actions, H = 3, q_t = [t, 10 + t, 20 + t], q_0[0] = 0.5."""
    chunks = [np.array([t, 10.0 + t, 20.0 + t])[:, None] for t in range(5)]
    chunks[0][0, 0] = 0.5
    return chunks


def run(selector: TemporalEnsemble, chunks: list[np.ndarray], layout=None) -> np.ndarray:
    """The executed action of each decision (one each), through ``select``."""
    layout = layout or ActionLayout(translation=tuple(range(min(3, chunks[0].shape[1]))))
    out = []
    for chunk in chunks:
        decision = selector.select(ChunkPrediction(chunk), layout)
        assert decision.horizon == 1 and decision.actions.shape == (1, chunk.shape[1])
        out.append(decision.actions[0])
    return np.array(out)


def offline(chunks: list[np.ndarray], queries: list[int], coeff: float, t: int, delay: int = 0):
    """The rule from scratch: the weighted average of the predictions made for time t by the
    chunks queried at ``queries`` at least ``delay`` steps before t, oldest first."""
    predictions = [
        chunk[t - q]
        for chunk, q in zip(chunks, queries, strict=True)
        if q <= t - delay and t - q < len(chunk)
    ]
    weights = np.exp(-coeff * np.arange(len(predictions)))
    return (weights[:, None] * np.array(predictions)).sum(axis=0) / weights.sum(), predictions


def offline_stream(chunks: list[np.ndarray], coeff: float) -> np.ndarray:
    """The executed actions of a stream queried at every step, from scratch."""
    queries = list(range(len(chunks)))
    return np.array([offline(chunks, queries, coeff, t)[0] for t in range(len(chunks))])


# --- hand cases ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("coeff", "expected"),
    [
        (math.log(2), [0.5, 7.0, 14.857143, 15.857143, 16.857143]),  # T1: weights 1, 1/2, 1/4
        (0.0, [0.5, 5.5, 11.0, 12.0, 13.0]),  # T2: the uniform mean
        (0.01, [0.5, 5.5225, 11.059999, 12.059999, 13.059999]),  # T3: ACT's coefficient
    ],
    ids=["T1-ln2", "T2-uniform", "T3-act"],
)
def test_hand_cases(coeff, expected):
    executed = run(TemporalEnsemble(coeff=coeff), hand_chunks(), ONE_DIM)[:, 0]
    np.testing.assert_allclose(executed, expected, atol=5e-7)


def test_hand_case_exact_values():
    executed = run(TemporalEnsemble(coeff=math.log(2)), hand_chunks(), ONE_DIM)[:, 0]
    assert executed[1] == pytest.approx((1 * 10 + 0.5 * 1) / 1.5, rel=1e-15)
    assert executed[2] == pytest.approx((1 * 20 + 0.5 * 11 + 0.25 * 2) / 1.75, rel=1e-15)
    act = run(TemporalEnsemble(), hand_chunks(), ONE_DIM)[:, 0]
    w = math.exp(-0.01)
    assert act[1] == pytest.approx((10 + w * 1) / (1 + w), rel=1e-15)


def test_t4_no_zero_sentinel():
    """An exact 0 is a prediction like any other (LeRobot's form, not the original buffer's)."""
    chunks = hand_chunks()
    chunks[1][0, 0] = 0.0
    executed = run(TemporalEnsemble(coeff=math.log(2)), chunks, ONE_DIM)[:, 0]
    assert executed[1] == pytest.approx(10 / 1.5, rel=1e-15)  # 6.666667, not 10
    others = [0.5, 14.857143, 15.857143, 16.857143]  # as T1
    np.testing.assert_allclose(executed[[0, 2, 3, 4]], others, atol=5e-7)


def test_t5_reset_forgets_the_episode():
    ensemble = TemporalEnsemble(coeff=math.log(2))
    run(ensemble, hand_chunks()[:3], ONE_DIM)
    ensemble.reset(seed=7)
    assert run(ensemble, hand_chunks()[:1], ONE_DIM)[0, 0] == 0.5
    np.testing.assert_allclose(
        run(ensemble, hand_chunks()[1:], ONE_DIM)[:, 0],
        [7.0, 14.857143, 15.857143, 16.857143],
        atol=5e-7,
    )


# --- invariants ------------------------------------------------------------------------------


@st.composite
def streams(draw, uniform: bool = False):
    """(chunks, coeff): a stream of 1 … 20 random chunks of one (H, D); coeff 0 if
    ``uniform``, else in [-1, 1]."""
    size, dim, length = draw(st.integers(1, 8)), draw(st.integers(1, 4)), draw(st.integers(1, 20))
    seed = draw(st.integers(0, 2**32 - 1))
    chunks = list(np.random.default_rng(seed).normal(0.0, 3.0, (length, size, dim)))
    return chunks, 0.0 if uniform else draw(st.floats(-1.0, 1.0))


@FAST
@given(stream=streams())
def test_online_equals_the_offline_rule(stream):
    chunks, coeff = stream
    np.testing.assert_allclose(
        run(TemporalEnsemble(coeff=coeff), chunks),
        offline_stream(chunks, coeff),
        rtol=1e-10,
        atol=1e-10,
    )


@FAST
@given(stream=streams(uniform=True))
def test_zero_coeff_is_the_uniform_mean(stream):
    chunks, _ = stream
    executed = run(TemporalEnsemble(coeff=0.0), chunks)
    for t, action in enumerate(executed):
        predictions = [chunks[q][t - q] for q in range(max(0, t - len(chunks[0]) + 1), t + 1)]
        np.testing.assert_allclose(action, np.mean(predictions, axis=0), rtol=1e-10, atol=1e-10)


@FAST
@given(
    value=st.lists(st.floats(-50, 50), min_size=1, max_size=4),
    size=st.integers(1, 8),
    length=st.integers(1, 20),
    coeff=st.floats(-1.0, 1.0),
)
def test_a_constant_stream_gives_the_constant(value, size, length, coeff):
    chunk = np.tile(np.array(value), (size, 1))
    executed = run(TemporalEnsemble(coeff=coeff), [chunk] * length)
    np.testing.assert_allclose(executed, np.tile(value, (length, 1)), rtol=1e-12, atol=1e-12)


@FAST
@given(stream=streams())
def test_the_action_is_a_convex_combination_of_the_predictions(stream):
    chunks, coeff = stream
    executed = run(TemporalEnsemble(coeff=coeff), chunks)
    queries = list(range(len(chunks)))
    for t, action in enumerate(executed):
        predictions = np.array(offline(chunks, queries, coeff, t)[1])
        assert np.all(action >= predictions.min(axis=0) - 1e-9)
        assert np.all(action <= predictions.max(axis=0) + 1e-9)


@FAST
@given(stream=streams(), cut=st.integers(1, 20))
def test_episodes_are_independent(stream, cut):
    chunks, coeff = stream
    ensemble = TemporalEnsemble(coeff=coeff)
    run(ensemble, [2.0 * c + 1.0 for c in chunks[::-1][:cut]])  # another episode first
    ensemble.reset()
    np.testing.assert_array_equal(run(ensemble, chunks), run(TemporalEnsemble(coeff=coeff), chunks))


def test_diagnostics_count_the_averaged_predictions():
    chunks = [np.random.default_rng(i).normal(size=(4, 2)) for i in range(6)]
    ensemble, layout = TemporalEnsemble(), ActionLayout(translation=(0, 1))
    decisions = [ensemble.select(ChunkPrediction(c), layout) for c in chunks]
    assert [d.diagnostics["averaged"] for d in decisions] == [1, 2, 3, 4, 4, 4]
    assert decisions[0].diagnostics["shift"] == 0.0
    assert decisions[3].diagnostics["shift"] == pytest.approx(
        np.linalg.norm(decisions[3].actions[0] - chunks[3][0])
    )


# --- the name, options and refusals ----------------------------------------------------------


def test_registered_name_and_label():
    assert "temporal-ensemble" in SELECTOR_NAMES
    assert make_selector("temporal-ensemble").label == "temporal-ensemble"
    named = make_selector("temporal-ensemble[coeff=0.01]")
    assert isinstance(named, TemporalEnsemble) and named.coeff == 0.01
    assert named.label == "temporal-ensemble[coeff=0.01]"
    assert make_selector("temporal-ensemble", coeff=-0.1).label == "temporal-ensemble[coeff=-0.1]"
    assert make_selector("temporal-ensemble[coeff=-0.1]").coeff == -0.1
    spec = method_spec("temporal-ensemble")
    assert spec.kind is MethodKind.ADAPTIVE and spec.inferences_per_decision == 1
    assert TemporalEnsemble.stateful and not spec.kind.is_ours


@pytest.mark.parametrize("coeff", ["abc", float("nan"), float("inf"), True])
def test_bad_coeff(coeff):
    with pytest.raises(ValueError, match="coeff must be a finite number"):
        TemporalEnsemble(coeff=coeff)


def test_a_coeff_that_overflows_is_refused_at_bind():
    with pytest.raises(ValueError, match="coeff=-200.0 overflows"):
        geoaac_gym.make(
            "mujoco/Reacher-v5", selector="temporal-ensemble[coeff=-200.0]", chunk_size=8
        )


def test_rtc_with_a_delay_is_refused():
    with pytest.raises(ValueError, match="delay_mode='rtc' with inference_delay=2"):
        geoaac_gym.make("mujoco/Reacher-v5@rtc-2", selector="temporal-ensemble", chunk_size=8)


def test_one_running_average_per_env():
    ensemble = TemporalEnsemble()
    with pytest.raises(ValueError, match="one running average per env"):
        ensemble.select_batch(ChunkBatch(np.zeros((2, 4, 3))))
    single = ensemble.select_batch(ChunkBatch(np.ones((1, 4, 3))))
    assert single[0].horizon == 1 and single[0].actions.tolist() == [[1.0, 1.0, 1.0]]
    first = geoaac_gym.make("mujoco/Reacher-v5", selector=ensemble, chunk_size=4)
    with pytest.raises(ValueError, match="keeps per-episode state for one env"):
        ChunkedExecutionWrapper(first.env, ensemble, chunk_size=4)


def test_chunks_of_one_episode_keep_their_shape():
    ensemble = TemporalEnsemble()
    ensemble.select(ChunkPrediction(np.zeros((4, 3))))
    with pytest.raises(ValueError, match=r"must keep their shape \(H, D\) = \(4, 3\)"):
        ensemble.select(ChunkPrediction(np.zeros((5, 3))))


# --- on an env -------------------------------------------------------------------------------


def test_reacher_runs_one_ensembled_action_per_decision():
    """Random chunks on Reacher: each decision runs one action, the by-hand ensemble of the
    chunks given, and a reset starts the next episode afresh."""
    env = geoaac_gym.make("mujoco/Reacher-v5", selector="temporal-ensemble", chunk_size=8)
    rng = np.random.default_rng(0)
    for episode in range(2):
        env.reset(seed=episode)
        chunks = []
        for t in range(20):
            chunks.append(rng.uniform(-1.0, 1.0, (8, 2)))
            *_, info = env.step({"actions": chunks[-1]})
            expected = offline_stream(chunks, 0.01)[t]
            assert info["horizon"] == info["executed"] == info["env_steps"] == 1
            assert info["diagnostics"]["averaged"] == min(t + 1, 8)
            np.testing.assert_allclose(info["executed_chunk"][0], expected, rtol=1e-12)
            # what MuJoCo ran: the action, as the env's float32 Box holds it
            np.testing.assert_array_equal(
                env.unwrapped.data.ctrl, expected.astype(np.float32).astype(np.float64)
            )
        assert env.decision_step().env_steps == 20


class Recorder(gym.Env):
    """Records every action it is stepped with (wide float64 bounds: nothing is clipped)."""

    def __init__(self, dim: int = 2) -> None:
        self.action_space = spaces.Box(-1e6, 1e6, (dim,), dtype=np.float64)
        self.observation_space = spaces.Box(-np.inf, np.inf, (1,), dtype=np.float64)
        self.actions: list[np.ndarray] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.actions = []
        return np.zeros(1), {}

    def step(self, action):
        self.actions.append(np.array(action))
        return np.zeros(1), 0.0, False, False, {}


def latency_run(delay: int, mode: str, size: int, decisions: int, coeff: float):
    """The chunks a wrapper with this latency was stepped with, its infos and the actions
    its env received."""
    inner = Recorder()
    env = ChunkedExecutionWrapper(
        inner,
        TemporalEnsemble(coeff=coeff),
        chunk_size=size,
        layout=ActionLayout(translation=(0, 1)),
        inference_delay=delay,
        delay_mode=mode,
    )
    env.reset(seed=0)
    rng = np.random.default_rng(delay * 100 + size)
    chunks, infos = [], []
    for _ in range(decisions):
        chunks.append(rng.normal(0.0, 2.0, (size, 2)))
        infos.append(env.step({"actions": chunks[-1]})[-1])
    return chunks, infos, np.array(inner.actions)


@pytest.mark.parametrize(("delay", "size"), [(1, 3), (2, 8), (3, 16)])
def test_hold_latency_holds_and_then_ensembles_as_without_delay(delay, size):
    chunks, infos, executed = latency_run(delay, "hold", size, 12, 0.3)
    assert all(i["held"] == delay and i["executed"] == 1 for i in infos)
    ran = executed.reshape(12, delay + 1, 2)
    np.testing.assert_array_equal(ran[:, :delay], 0.0)  # the hold actions
    np.testing.assert_allclose(ran[:, delay], offline_stream(chunks, 0.3), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("delay", "size"), [(1, 3), (2, 8), (3, 16), (2, 5)])
def test_async_averages_the_predictions_made_at_least_d_steps_before(delay, size):
    """Our async form: decision j queries at t_j = j (d + 1); the action at time t averages
    the chunks queried at q <= t - d that cover t; the first d steps hold."""
    chunks, infos, executed = latency_run(delay, "async", size, 10, 0.2)
    assert all(i["horizon"] == delay + 1 and not i["clamped"] for i in infos)
    queries = [j * (delay + 1) for j in range(len(chunks))]
    np.testing.assert_array_equal(executed[:delay], 0.0)  # no chunk yet
    for t in range(delay, len(executed)):
        expected, _ = offline(chunks, queries, 0.2, t, delay)
        np.testing.assert_allclose(executed[t], expected, rtol=1e-12, atol=1e-12)
    for query, info in zip(queries, infos, strict=True):  # the action run at t_j + d
        predictions = offline(chunks, queries, 0.2, query + delay, delay)[1]
        assert info["diagnostics"]["averaged"] == len(predictions)


def test_no_delay_in_any_mode_is_the_plain_rule():
    plain = latency_run(0, "hold", 8, 10, 0.1)
    for mode in ("async", "rtc"):
        other = latency_run(0, mode, 8, 10, 0.1)
        np.testing.assert_array_equal(other[2], plain[2])
