"""Batches of dict observations (geoaac_gym.utils.observations) and the harness on pixels."""

from __future__ import annotations

import numpy as np
import pytest

from geoaac_gym import ChunkBatch
from geoaac_gym.envs.pixels import PixelObservation
from geoaac_gym.harness.evaluation import TIMING_FIELDS, env_kwargs, evaluate, rollout
from geoaac_gym.utils.observations import (
    assign_rows,
    observation_row,
    select_rows,
    stack_observations,
    state_vector,
)

TASK = "metaworld/push-v3"
SIZE = (16, 16)


def obs_dict(value: float, shade: int) -> dict:
    return {
        "agent_pos": np.full(3, value, dtype=np.float32),
        "pixels": {"a": np.full((2, 2, 3), shade, np.uint8), "b": np.zeros((1, 1, 3), np.uint8)},
    }


# --- the batch helpers ------------------------------------------------------------------------


def test_array_observations_stack_exactly_as_before():
    rows = [np.arange(3, dtype=np.float32) / 7, [1, 2, 3], np.arange(3)]
    expected = np.stack([np.asarray(o, dtype=np.float64) for o in rows])
    batch = stack_observations(rows)
    assert batch.dtype == np.float64
    np.testing.assert_array_equal(batch, expected)
    assert observation_row(batch, 1) is not None and observation_row(batch, 1).tolist() == [1, 2, 3]
    ints = np.arange(12).reshape(4, 3)  # a vector env's batch: select_rows is asarray(float64)
    np.testing.assert_array_equal(
        select_rows(ints, [2, 0]), np.asarray(ints[[2, 0]], dtype=np.float64)
    )
    assert select_rows(ints, [2, 0]).dtype == np.float64
    assert state_vector(batch) is batch


def test_dict_observations_stack_key_by_key_keeping_image_dtypes():
    batch = stack_observations([obs_dict(0.5, 10), obs_dict(1.5, 20), obs_dict(2.5, 30)])
    assert batch["agent_pos"].dtype == np.float64 and batch["agent_pos"].shape == (3, 3)
    assert batch["pixels"]["a"].dtype == np.uint8 and batch["pixels"]["a"].shape == (3, 2, 2, 3)
    np.testing.assert_array_equal(batch["agent_pos"][:, 0], [0.5, 1.5, 2.5])
    row = observation_row(batch, 2)
    assert row["pixels"]["a"][0, 0, 0] == 30 and row["pixels"]["b"].shape == (1, 1, 3)
    np.testing.assert_array_equal(state_vector(row), [2.5, 2.5, 2.5])
    picked = select_rows(batch, np.array([True, False, True]))
    np.testing.assert_array_equal(picked["pixels"]["a"][:, 0, 0, 0], [10, 30])
    assert picked["pixels"]["a"].dtype == np.uint8
    np.testing.assert_array_equal(select_rows(batch, [1])["agent_pos"], [[1.5] * 3])


def test_assign_rows_replaces_the_masked_rows_in_place():
    batch = stack_observations([obs_dict(0, 0), obs_dict(1, 1), obs_dict(2, 2)])
    fresh = stack_observations([obs_dict(7, 70), obs_dict(8, 80), obs_dict(9, 90)])
    out = assign_rows(batch, np.array([False, True, False]), fresh)
    assert out is batch
    np.testing.assert_array_equal(batch["agent_pos"][:, 0], [0, 8, 2])
    np.testing.assert_array_equal(batch["pixels"]["a"][:, 0, 0, 0], [0, 80, 2])
    plain = np.zeros((3, 2))
    assign_rows(plain, np.array([True, False, False]), np.ones((3, 2)))
    np.testing.assert_array_equal(plain, [[1, 1], [0, 0], [0, 0]])
    with pytest.raises(ValueError, match="fresh must have the keys"):
        assign_rows(batch, [0], {"agent_pos": fresh["agent_pos"]})


def test_bad_batches_are_named():
    with pytest.raises(ValueError, match="at least one observation"):
        stack_observations([])
    with pytest.raises(ValueError, match="share their keys"):
        stack_observations([obs_dict(0, 0), {"agent_pos": np.zeros(3)}])
    with pytest.raises(ValueError, match="'agent_pos'"):
        state_vector({"state": np.zeros(3)})


# --- policy.make_kwargs -----------------------------------------------------------------------


class PixelPolicy:
    """A chunk policy on camera images: it checks the batch it is given and moves the hand
    toward the puck (``agent_pos[0:3]`` -> ``[4:7]``), the gripper set by the image's mean, with
    a constant velocity trace (a straight flow). ``means`` keeps every image's mean."""

    chunk_size, action_dim, tasks, denoising_steps = 8, 4, (), 4

    def __init__(self, cameras: tuple[str, ...] = ("corner2",)) -> None:
        self.make_kwargs = {"cameras": cameras, "image_size": SIZE}
        self.camera = cameras[0]
        self.means: list[float] = []

    def predict_batch(self, obs, *, tasks=None, num_samples=1, record_attention=False,
                      attention_step=3, rngs=None):  # fmt: skip
        state, images = obs["agent_pos"], obs["pixels"][self.camera]
        count = len(state)
        assert state.dtype == np.float64 and state.shape == (count, 39)
        assert images.dtype == np.uint8 and images.shape == (count, *SIZE, 3)
        assert len(rngs) == count
        actions = np.zeros((count, self.chunk_size, self.action_dim))
        actions[:, :, :3] = np.clip(10.0 * (state[:, 4:7] - state[:, 0:3]), -1, 1)[:, None]
        brightness = images.mean(axis=(1, 2, 3)) / 255.0
        actions[:, :, 3] = brightness[:, None] - 0.5
        self.means.extend(brightness.tolist())
        velocities = np.repeat(actions[:, None], self.denoising_steps, axis=1)
        return ChunkBatch(actions, velocities=velocities)

    def predict(self, obs, **kwargs):
        return self.predict_batch(stack_observations([obs]), rngs=[None], **kwargs)[0]

    def reset(self, seed=None) -> None:
        pass


def strip(records):
    return [{k: v for k, v in r.to_dict().items() if k not in TIMING_FIELDS} for r in records]


def test_env_kwargs_merge_the_policys_make_kwargs():
    policy = PixelPolicy()
    kwargs = env_kwargs(policy, TASK, max_episode_steps=20)
    assert kwargs["cameras"] == ("corner2",) and kwargs["image_size"] == SIZE
    assert kwargs["chunk_size"] == 8 and kwargs["denoising_steps"] == 4
    assert kwargs["max_episode_steps"] == 20
    policy.make_kwargs = {"cameras": ("corner2",), "chunk_size": 4}
    with pytest.raises(ValueError, match=r"make_kwargs sets \['chunk_size'\]"):
        env_kwargs(policy, TASK)
    policy.make_kwargs = [("cameras", ("corner2",))]
    with pytest.raises(ValueError, match="make_kwargs must be a mapping"):
        env_kwargs(policy, TASK)
    del policy.make_kwargs
    assert "cameras" not in env_kwargs(policy, TASK)


# --- the harness on dict observations ---------------------------------------------------------

RUN = dict(episodes=3, seed=11, max_episode_steps=16, stop_on_success=False)


@pytest.fixture(scope="module")
def serial():
    """One env in this process, its frames counted: the records and the render count."""
    policy = PixelPolicy()
    renders = []
    original = PixelObservation._render

    def counting(self, camera, state):
        renders.append(camera)
        return original(self, camera, state)

    PixelObservation._render = counting
    try:
        result = evaluate(policy, TASK, "geoaac", num_envs=1, **RUN)
    finally:
        PixelObservation._render = original
    return result, policy, len(renders)


def test_serial_run_on_pixels_renders_once_per_decision(serial):
    result, policy, renders = serial
    decisions = sum(r.inferences for r in result.records)
    assert len(result.records) == 3 and all(r.length == 16 for r in result.records)
    assert len(policy.means) == decisions == renders  # no frame for an episode's last obs
    assert len(set(np.round(policy.means, 6))) > 1  # the frames change


@pytest.mark.parametrize(
    ("num_envs", "vector"),
    [(2, "none"), (2, "sync"), (2, "async")],
)
def test_batched_and_vector_runs_on_pixels_give_the_serial_records(serial, num_envs, vector):
    result, policy, _ = serial
    batched = PixelPolicy()
    other = evaluate(batched, TASK, "geoaac", num_envs=num_envs, vector=vector, **RUN)
    assert strip(other.records) == strip(result.records)
    assert sorted(batched.means) == sorted(policy.means)  # the same frames, in another order


def test_observers_are_given_the_state_vector():
    seen = []
    rollout(
        PixelPolicy(("topview",)), TASK, "fixed-8", range(1), max_episode_steps=8,
        observer=lambda episode, obs, info: seen.append(obs),
    )  # fmt: skip
    assert len(seen) == 1 and seen[0].shape == (39,) and seen[0].dtype == np.float64
