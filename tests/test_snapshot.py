"""Exact snapshots (geoaac_gym.snapshot / restore): a branch replayed from a snapshot is the branch.

Every check compares what the env returned, never the snapshot's own bookkeeping: a branch of
random chunks (200 control steps, a new episode without a seed whenever one ends) is recorded
after the snapshot, the env is restored and the same chunks give bit-identical observations,
rewards, terminated/truncated and info -- again after a restore that follows a different
episode (other seeds, other model positions), for one task of every family, perturbed ones
and delayed ones. The chunks come from a generator carried by the snapshot (``rngs=``).
"""

from __future__ import annotations

import copy
import gc
import weakref
from typing import Any

import numpy as np
import pytest

import geoaac_gym
from geoaac_gym.snapshot import Snapshot

H = 16
STEPS = 200

TASKS = (
    "metaworld/push-v3",
    "metaworld/reach-v3",
    "metaworld/drawer-close-v3",  # its reset moves the drawer's body in the model
    "robotics/FetchPush-v4",
    "mujoco/Reacher-v5",
    "mujoco/Pusher-v5",
    "metaworld/push-v3@shift-0.2",
    "robotics/FetchPush-v4@shift-0.2",
    "metaworld/push-v3@disturb-0.05-0.03",
    "mujoco/Pusher-v5@disturb-0.1-0.05",
    "mujoco/Reacher-v5@obsnoise-0.01@actnoise-0.1",
    "metaworld/reach-v3@delay-4",
    "robotics/FetchPush-v4@async-4",
    "mujoco/Reacher-v5@async-4",
)


def _make(task: str, selector: str = "fixed-4") -> Any:
    return geoaac_gym.make(task, selector=selector, chunk_size=H)


def _chunk(env: Any, rng: np.random.Generator) -> dict[str, np.ndarray]:
    space = env.action_space["actions"]
    return {"actions": rng.uniform(space.low, space.high)}


def _branch(env: Any, rng: np.random.Generator, steps: int = STEPS) -> list[Any]:
    """Random chunks from ``rng`` for ``steps`` control steps: every chunk and what ``step``
    returned, and a reset without a seed (recorded too) whenever an episode ends."""
    records: list[Any] = []
    done = 0
    while done < steps:
        chunk = _chunk(env, rng)
        obs, reward, terminated, truncated, info = env.step(chunk)
        records.append((chunk, obs, reward, terminated, truncated, info))
        done += info["env_steps"]
        if terminated or truncated:
            records.append(env.reset())
    return records


def _identical(a: Any, b: Any) -> bool:
    """Bit-identical: the same types, dict keys, array dtypes, shapes and values."""
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(_identical(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return (
            type(a) is type(b)
            and len(a) == len(b)
            and all(_identical(x, y) for x, y in zip(a, b, strict=True))
        )
    if isinstance(a, np.ndarray):
        return (
            isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    return type(a) is type(b) and (a == b or (a != a and b != b))  # NaN is NaN


def _started(task: str, selector: str = "fixed-4", chunks: int = 3) -> tuple[Any, Any]:
    """An env reset with a seed and a few chunks into its episode, and the chunks' generator."""
    env = _make(task, selector)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    for _ in range(chunks):
        env.step(_chunk(env, rng))
    return env, rng


@pytest.mark.parametrize("task", TASKS)
def test_a_restored_env_replays_the_branch_bit_for_bit(task: str) -> None:
    env, rng = _started(task)
    snap = geoaac_gym.snapshot(env, rngs=(rng,))
    branch = _branch(env, rng)
    assert sum(r[-1]["env_steps"] for r in branch if len(r) == 6) >= STEPS

    geoaac_gym.restore(env, snap)
    assert _identical(_branch(env, rng), branch)

    env.reset(seed=11)  # another episode: other seeds, other positions in the model
    _branch(env, rng, steps=40)
    geoaac_gym.restore(env, snap)  # the same snapshot again
    assert _identical(_branch(env, rng), branch)
    env.close()


def test_the_comparison_sees_another_branch() -> None:
    env, rng = _started("mujoco/Reacher-v5")
    snap = geoaac_gym.snapshot(env)
    branch = _branch(env, np.random.default_rng(1))
    geoaac_gym.restore(env, snap)
    assert not _identical(_branch(env, np.random.default_rng(2)), branch)
    geoaac_gym.restore(env, snap)
    assert _identical(_branch(env, np.random.default_rng(1)), branch)


def test_a_stateful_selector_is_restored() -> None:
    """Shuffled draws its horizons from the episode's seed: a restore after an episode with
    another seed must bring the first seed's horizons back."""
    env, rng = _started("mujoco/Pusher-v5", "shuffled[of=geoaac,horizons=4:3/12:1]")
    selector = env.selector
    snap = geoaac_gym.snapshot(env, rngs=(rng,))
    assert "Shuffled" in snap.layers
    branch = _branch(env, rng)
    horizons = [r[-1]["horizon"] for r in branch if len(r) == 6]
    assert set(horizons) == {4, 12}

    env.reset(seed=7)
    other = [env.step(_chunk(env, rng))[-1]["horizon"] for _ in range(12)]
    assert other != horizons[:12]  # another seed, other horizons: the check can fail
    geoaac_gym.restore(env, snap)
    assert env.selector is selector
    assert _identical(_branch(env, rng), branch)


def test_the_async_timeline_is_restored() -> None:
    """The queued actions, the held gripper, the counters, the prefix and the episode seed."""
    env, rng = _started("robotics/FetchPush-v4@rtc-4")
    step, prefix = env.decision_step(), env.prefix
    hold, seed = env.hold_action(), env.episode_seed
    snap = geoaac_gym.snapshot(env, rngs=(rng,))
    first = env.step(_chunk(env, rng))
    env.step({"actions": np.full((H, 4), -1.0)})
    assert env.decision_step().decision == step.decision + 2

    geoaac_gym.restore(env, snap)
    now = env.decision_step()
    assert (now.decision, now.env_steps) == (step.decision, step.env_steps)
    assert _identical(now.tail, step.tail)
    assert _identical(
        (env.prefix.actions, env.prefix.committed), (prefix.actions, prefix.committed)
    )
    assert _identical(env.hold_action(), hold) and env.episode_seed == seed == 3
    assert _identical(env.step(_chunk(env, rng)), first)


def test_restore_keeps_the_objects_users_hold() -> None:
    env, rng = _started("metaworld/push-v3")
    base, data, model, selector = (
        env.unwrapped,
        env.unwrapped.data,
        env.unwrapped.model,
        env.selector,
    )
    qpos = data.qpos.copy()
    snap = geoaac_gym.snapshot(env)
    _branch(env, rng, steps=40)
    assert not np.array_equal(data.qpos, qpos)
    geoaac_gym.restore(env, snap)
    assert env.unwrapped is base and base.data is data and base.model is model
    assert env.selector is selector
    assert np.array_equal(data.qpos, qpos)


def test_policy_generators_travel_with_the_snapshot() -> None:
    env, _ = _started("mujoco/Reacher-v5")
    rng = np.random.default_rng(5)
    snap = geoaac_gym.snapshot(env, rngs=[rng])
    draws = rng.random(4)
    geoaac_gym.restore(env, snap)
    assert np.array_equal(rng.random(4), draws)  # the same generator object, set back
    with pytest.raises(ValueError, match=r"pass rngs=\(rng,\)"):
        geoaac_gym.snapshot(env, rngs=rng)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="numpy.random.Generator objects, got RandomState"):
        geoaac_gym.snapshot(env, rngs=(np.random.RandomState(0),))  # type: ignore[arg-type]


def test_a_snapshot_does_not_keep_the_env_alive() -> None:
    env, _ = _started("metaworld/push-v3@async-4")
    snap = geoaac_gym.snapshot(env)
    alive = weakref.ref(env)
    del env
    gc.collect()
    assert alive() is None
    assert isinstance(snap, Snapshot) and snap.time > 0


def test_unsupported_envs_and_foreign_snapshots_are_named() -> None:
    pendulum = geoaac_gym.make("Pendulum-v1", selector="fixed-4", chunk_size=H)
    pendulum.reset(seed=0)
    with pytest.raises(ValueError, match=r"supports MuJoCo envs .* env.unwrapped is PendulumEnv"):
        geoaac_gym.snapshot(pendulum)
    with pytest.raises(ValueError, match="env must be a gymnasium.Env, got str"):
        geoaac_gym.snapshot("mujoco/Reacher-v5")  # type: ignore[arg-type]

    env, other = _make("mujoco/Reacher-v5"), _make("mujoco/Reacher-v5")
    env.reset(seed=0)
    other.reset(seed=0)
    snap = geoaac_gym.snapshot(env)
    with pytest.raises(ValueError, match="snap was taken of another env"):
        geoaac_gym.restore(other, snap)
    with pytest.raises(ValueError, match="snap must be a Snapshot"):
        geoaac_gym.restore(env, {"time": 0.0})  # type: ignore[arg-type]


def test_camera_observations_are_restored() -> None:
    env = geoaac_gym.make(
        "metaworld/push-v3",
        selector="fixed-4",
        chunk_size=H,
        cameras=("corner2",),
        image_size=(32, 32),
    )
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    env.step(_chunk(env, rng))
    snap = geoaac_gym.snapshot(env, rngs=(rng,))
    first = [env.step(_chunk(env, rng))[0] for _ in range(3)]
    frames = [obs["pixels"].materialize() for obs in first]  # rendered after the snapshot
    geoaac_gym.restore(env, snap)
    again = [env.step(_chunk(env, rng))[0] for _ in range(3)]
    assert _identical([obs["agent_pos"] for obs in again], [obs["agent_pos"] for obs in first])
    assert _identical([obs["pixels"].materialize() for obs in again], frames)
    env.close()


def test_contacts_after_a_restore_are_those_of_the_restored_state() -> None:
    import mujoco  # here: after geoaac_gym.make set MUJOCO_GL

    env, rng = _started("metaworld/push-v3")
    base = env.unwrapped
    expected = copy.copy(base.data)  # the state at the snapshot, forward-computed
    mujoco.mj_forward(base.model, expected)
    snap = geoaac_gym.snapshot(env)
    _branch(env, rng, steps=40)
    geoaac_gym.restore(env, snap)
    assert base.data.ncon == expected.ncon > 0
    assert _identical(base.data.contact.pos.copy(), expected.contact.pos.copy())
    assert _identical(base.data.efc_force.copy(), expected.efc_force.copy())
