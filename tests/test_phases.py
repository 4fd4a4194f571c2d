"""``geoaac_gym.harness.phases``: the motion primitive of a decision, and its place in the records."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from tiny_policies import random_policy

from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.harness.phases import (
    PRIMITIVES,
    WINDOW,
    has_primitives,
    mean_gripper,
    motion_primitive,
)
from geoaac_gym.types import ActionLayout

LAYOUT = ActionLayout(translation=(0, 1, 2), gripper=3)


def chunk(speed: float, grip: float, horizon: int = 16) -> np.ndarray:
    """Moving along x at ``speed`` per step with a constant gripper command ``grip``."""
    return np.tile([speed, 0.0, 0.0, grip], (horizon, 1))


@pytest.mark.parametrize(
    ("speed", "grip", "start", "expected"),
    [
        (1.0, 0.0, 0.0, "reach"),  # MetaWorld pick-place: open is 0
        (0.1, 0.0, 0.0, "align"),
        (0.6, 0.6, 0.0, "transport"),  # closed at 0.6, moving
        (0.1, 1.0, -1.0, "place"),
        (0.6, -1.0, 1.0, "transport"),  # Fetch: open is +1, closing goes down
        (0.25, 1.0, 1.0, "reach"),  # exactly SLOW_SPEED is fast; a gripper closed from the start
        (0.2499, 1.0, 1.0, "align"),
        (1.0, 0.29, 0.0, "reach"),  # a change of at most GRIP_CHANGE is no change
    ],
)
def test_primitives_by_hand(speed, grip, start, expected):
    assert motion_primitive(chunk(speed, grip), LAYOUT, start) == expected


def test_a_gripper_change_within_the_window_is_grasp_or_release():
    actions = chunk(1.0, 0.0)
    actions[WINDOW - 1, 3] = 0.6  # closes at the window's last step
    assert motion_primitive(actions, LAYOUT, 0.0) == "grasp/release"
    actions = chunk(1.0, 0.0)
    actions[WINDOW:, 3] = 1.0  # after the window: not this decision's business
    assert motion_primitive(actions, LAYOUT, 0.0) == "reach"
    # The translation norm is over the three dims: 0.15 along each of x, y, z is 0.26.
    diagonal = np.tile([0.15, 0.15, 0.15, 0.0], (16, 1))
    assert motion_primitive(diagonal, LAYOUT, 0.0) == "reach"
    assert mean_gripper(chunk(0.0, 0.6), LAYOUT) == pytest.approx(0.6)


@settings(max_examples=200, deadline=None)
@given(
    head=arrays(np.float64, (WINDOW, 4), elements=st.floats(-1, 1)),
    tail=arrays(np.float64, (16 - WINDOW, 4), elements=st.floats(-1, 1)),
    other=arrays(np.float64, (16 - WINDOW, 4), elements=st.floats(-1, 1)),
    start=st.floats(-1, 1),
)
def test_only_the_window_counts_and_the_label_is_a_primitive(head, tail, other, start):
    label = motion_primitive(np.vstack([head, tail]), LAYOUT, start)
    assert label in PRIMITIVES
    assert motion_primitive(np.vstack([head, other]), LAYOUT, start) == label


def test_bad_input_is_named():
    assert not has_primitives(ActionLayout(translation=(), gripper=None))
    assert not has_primitives(None)
    with pytest.raises(ValueError, match="no gripper or no translation"):
        motion_primitive(np.zeros((4, 2)), ActionLayout(translation=(0, 1)), 0.0)
    with pytest.raises(ValueError, match=r"actions must be \(H, D\) with D > 3.*\(16, 3\)"):
        motion_primitive(np.zeros((16, 3)), LAYOUT, 0.0)


def test_records_hold_one_primitive_per_decision():
    task = "metaworld/reach-v3"
    result = evaluate(random_policy(task), task, "geoaac", episodes=2, seed=5, max_episode_steps=40)
    for record in result.records:
        assert len(record.phases) == record.inferences > 1
        assert set(record.phases) <= set(PRIMITIVES)
        assert record.to_dict()["phases"] == record.phases


class _SplitSamplesPolicy:
    """Sample 0 (the prediction's ``actions``) moves fast with an open hand; every other
    sample moves slowly. The sample nearest the mean chunk is a slow one, so
    ``ms[executed_sample=mean]`` executes an ``align`` chunk while ``actions`` says ``reach``."""

    chunk_size, action_dim, tasks, denoising_steps = 8, 4, (), None

    def predict_batch(self, obs, *, tasks=None, num_samples=1, record_attention=False,
                      attention_step=3, rngs=None):  # fmt: skip
        from geoaac_gym.types import ChunkBatch

        rows = []
        for rng in rngs:
            samples = np.tile(chunk(0.05, -1.0, self.chunk_size), (num_samples, 1, 1))
            samples[0] = chunk(1.0, -1.0, self.chunk_size)
            samples[..., :3] += 0.01 * rng.standard_normal(samples[..., :3].shape)
            rows.append(samples)
        samples = np.stack(rows)
        return ChunkBatch(samples[:, 0].copy(), samples=samples)


@pytest.mark.parametrize("vector", ["none", "sync"])
def test_phases_label_the_chunk_the_wrapper_executed(vector):
    # Issue 12, bug 2: the label came from sample 0 (``pred.actions``), not from the chunk the
    # wrapper ran (``info["executed_chunk"]``); in a vector env that info arrives batched.
    result = evaluate(
        _SplitSamplesPolicy(), "metaworld/reach-v3", "ms[executed_sample=mean, num_samples=4]",
        episodes=2, seed=2, num_envs=2 if vector != "none" else 1, vector=vector,
        max_episode_steps=24, stop_on_success=False,
    )  # fmt: skip
    for record in result.records:
        assert 0 not in record.diagnostics["executed_sample"]  # a slow sample ran every time
        assert record.phases == ["align"] * record.inferences  # sample 0 would say "reach"


@pytest.mark.parametrize("executed", ["first", "mean", "backward"])
def test_the_observer_sees_what_the_labels_come_from(executed):
    from geoaac_gym.harness.evaluation import rollout

    seen: list[tuple[int, str]] = []

    def observer(episode, obs, info):
        assert obs.shape == (39,) and obs.dtype == np.float64
        seen.append((episode, motion_primitive(info["executed_chunk"], LAYOUT, -1.0)))

    result = rollout(
        _SplitSamplesPolicy(), "metaworld/reach-v3",
        f"ms[executed_sample={executed}, num_samples=4]", iter([1, 0]), seed=2,
        max_episode_steps=24, stop_on_success=False, observer=observer,
    )  # fmt: skip
    first, second = result.records
    assert [first.episode, second.episode] == [1, 0]  # in the order they were drawn
    assert [p for _, p in seen] == first.phases + second.phases
    assert [e for e, _ in seen] == [1] * first.inferences + [0] * second.inferences
