"""ChunkedExecutionWrapper inside Gymnasium's vector envs (Sync and Async) on Reacher-v5.

Dict actions batch to Dicts of (num_envs, ...) arrays; the per-env infos merge with
Gymnasium's rules (arrays of equal shape stack, other objects go into object arrays, each
key gets a ``_key`` mask). The sub-envs here have different episode limits, so that their
episodes end at different vector steps and the default next-step autoreset kicks in for
one sub-env while the other is still running.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AsyncVectorEnv, SyncVectorEnv

from geoaac_gym import ChunkedExecutionWrapper

H, T, N = 16, 8, 20
SELECTORS = ("fixed-8", "geoaac", "geoaac-uncorrected", "ms", "sa")
NEEDED = {
    "fixed-8": (),
    "geoaac": ("velocities",),
    "geoaac-uncorrected": ("velocities",),
    "ms": ("samples",),
    "sa": ("attention",),
}
LIMITS = (20, 37)  # sub-env episode lengths: they end at different vector steps
SEEDS = [11, 12]


def make_env(selector: str, max_steps: int) -> ChunkedExecutionWrapper:
    return ChunkedExecutionWrapper(
        gym.make("Reacher-v5", max_episode_steps=max_steps), selector, chunk_size=H
    )


def env_fns(selector: str):
    return [functools.partial(make_env, selector, limit) for limit in LIMITS]


def batched_prediction(rng: np.random.Generator, fields, num_envs: int) -> dict:
    out = {"actions": rng.uniform(-1.2, 1.2, (num_envs, H, 2)).astype(np.float32)}
    if "velocities" in fields:
        ramp = np.linspace(0.2, 2.0, H)[None, None, :, None]
        out["velocities"] = (rng.normal(size=(num_envs, T, H, 2)) * ramp).astype(np.float32)
    if "samples" in fields:
        out["samples"] = rng.uniform(-1, 1, (num_envs, N, H, 2)).astype(np.float32)
    if "attention" in fields:
        att = np.exp(rng.normal(scale=3.0, size=(num_envs, H, H)))
        out["attention"] = (att / att.sum(axis=-1, keepdims=True)).astype(np.float32)
    return out


def run(vec: gym.vector.VectorEnv, selector: str, steps: int = 8):
    rng = np.random.default_rng(0)
    obs, _ = vec.reset(seed=SEEDS)
    out = [(obs,)]
    actions = []
    for _ in range(steps):
        action = batched_prediction(rng, NEEDED[selector], vec.num_envs)
        actions.append(action)
        out.append(vec.step(action))
    vec.close()
    return out, actions


def reference(selector: str, actions):
    """The same episodes, one plain wrapped env per sub-env, with next-step autoreset."""
    results = []
    for i, limit in enumerate(LIMITS):
        env = make_env(selector, limit)
        obs, _ = env.reset(seed=SEEDS[i])
        rows, done = [], False
        for action in actions:
            if done:  # the vector env resets this sub-env and ignores its action
                obs, _ = env.reset()
                rows.append((obs, 0.0, False, False, None))
                done = False
                continue
            obs, reward, terminated, truncated, info = env.step(
                {k: v[i] for k, v in action.items()}
            )
            rows.append((obs, reward, terminated, truncated, info))
            done = terminated or truncated
        results.append(rows)
    return results


@pytest.mark.parametrize("selector", SELECTORS)
def test_vector_action_space_is_the_batched_dict(selector):
    vec = SyncVectorEnv(env_fns(selector))
    single = make_env(selector, 50).action_space
    assert vec.single_action_space == single
    assert set(vec.action_space.keys()) == {"actions", *NEEDED[selector]}
    for key, space in vec.action_space.items():
        assert space.shape == (2, *single[key].shape)
    vec.close()


@pytest.mark.parametrize("selector", SELECTORS)
def test_sync_matches_single_envs_and_merges_infos(selector):
    out, actions = run(SyncVectorEnv(env_fns(selector)), selector)
    ref = reference(selector, actions)
    ended = np.zeros(2, dtype=int)
    for step, (obs, reward, terminated, truncated, info) in enumerate(out[1:]):
        for i in range(2):
            r_obs, r_reward, r_term, r_trunc, r_info = ref[i][step]
            np.testing.assert_array_equal(obs[i], r_obs)
            assert reward[i] == r_reward
            assert (terminated[i], truncated[i]) == (r_term, r_trunc)
            if r_info is None:  # the autoreset step: no chunk ran in this sub-env
                assert not info["_horizon"][i] and not info["_substep_rewards"][i]
                continue
            assert info["_horizon"][i] and info["_executed"][i]
            assert info["horizon"][i] == r_info["horizon"]
            assert info["executed"][i] == r_info["executed"]
            assert info["substep_rewards"][i] == r_info["substep_rewards"]
            assert sum(info["substep_rewards"][i]) == reward[i]
            assert info["selector"][i] == selector
            assert bool(info["success"][i]) is r_info["success"]
            for key, value in r_info["diagnostics"].items():
                np.testing.assert_array_equal(info["diagnostics"][key][i], value)
            if truncated[i]:
                ended[i] += 1
    # both sub-envs ended inside the run, at different vector steps
    assert (ended >= 1).all()
    assert info["substep_rewards"].dtype == object  # lists of different lengths, never stacked


def _assert_same_outputs(a, b):
    np.testing.assert_array_equal(a[0][0], b[0][0])
    for x, y in zip(a[1:], b[1:], strict=True):
        for k in range(4):
            np.testing.assert_array_equal(x[k], y[k])
        info_x, info_y = x[4], y[4]
        assert set(info_x) == set(info_y)
        for key in ("horizon", "executed", "_horizon", "_executed", "success"):
            np.testing.assert_array_equal(info_x[key], info_y[key])
        assert list(info_x["substep_rewards"]) == list(info_y["substep_rewards"])


@pytest.mark.parametrize("selector", ["fixed-8", "geoaac", "ms", "sa"])
def test_sync_and_async_agree(selector):
    sync, _ = run(SyncVectorEnv(env_fns(selector)), selector)
    asynchronous, _ = run(AsyncVectorEnv(env_fns(selector)), selector)
    _assert_same_outputs(sync, asynchronous)


def test_async_with_substeps_and_same_step_autoreset():
    fns = [
        functools.partial(
            lambda limit: ChunkedExecutionWrapper(
                gym.make("Reacher-v5", max_episode_steps=limit),
                "fixed-8",
                chunk_size=H,
                return_substeps=True,
            ),
            limit,
        )
        for limit in LIMITS
    ]
    mode = gym.vector.AutoresetMode.SAME_STEP
    sync = SyncVectorEnv(fns, autoreset_mode=mode)
    asynchronous = AsyncVectorEnv(fns, autoreset_mode=mode)
    sync.reset(seed=SEEDS)
    asynchronous.reset(seed=SEEDS)
    ends = []
    for step in range(6):  # sub-env 0 ends on step 2 (8 + 8 + 4), sub-env 1 on step 4 (+5)
        action = {"actions": np.full((2, H, 2), 0.1 * step, np.float32)}
        out_s, out_a = sync.step(action), asynchronous.step(action)
        for k in range(4):
            np.testing.assert_array_equal(out_s[k], out_a[k])
        reward, truncated, info = out_a[1], out_a[3], out_a[4]
        for i in range(2):
            if not truncated[i]:
                assert info["_executed"][i] and info["executed"][i] == 8
                assert len(info["substep_observations"][i]) == 8
                continue
            # reset in the same step: its info is the reset info, the chunk's is final_info
            ends.append((step, i))
            assert not info["_executed"][i] and info["_final_info"][i]
            final = info["final_info"]
            assert final["horizon"][i] == 8 and final["executed"][i] == LIMITS[i] % 8
            assert len(final["substep_observations"][i]) == final["executed"][i]
            np.testing.assert_array_equal(
                info["final_obs"][i], final["substep_observations"][i][-1]
            )
            assert sum(final["substep_rewards"][i]) == reward[i]
    assert ends == [(2, 0), (4, 1), (5, 0)]
    sync.close()
    asynchronous.close()


@pytest.mark.parametrize("selector", SELECTORS)
def test_one_select_batch_and_step_with_decision_match_the_vector_env(selector):
    """A list of wrappers stepped with one ``select_batch`` per round (what in-process
    ``evaluate`` does with several envs) gives what the vector env's sub-envs give, each
    deciding in its own ``step``."""
    out, actions = run(SyncVectorEnv(env_fns(selector)), selector)
    envs = [make_env(selector, limit) for limit in LIMITS]
    done, resets = [False] * len(envs), 0
    for i, env in enumerate(envs):
        env.reset(seed=SEEDS[i])
    for step, action in enumerate(actions):
        decisions = envs[0].selector.select_batch(action, envs[0].layout)
        obs, reward, terminated, truncated, info = out[step + 1]
        for i, env in enumerate(envs):
            if done[i]:  # the vector env's next-step autoreset: no chunk runs
                np.testing.assert_array_equal(env.reset()[0], obs[i])
                done[i], resets = False, resets + 1
                continue
            row = {k: v[i] for k, v in action.items()}
            r_obs, r_reward, r_term, r_trunc, r_info = env.step_with_decision(row, decisions[i])
            np.testing.assert_array_equal(obs[i], r_obs)
            assert (reward[i], terminated[i], truncated[i]) == (r_reward, r_term, r_trunc)
            assert info["horizon"][i] == r_info["horizon"] == decisions[i].horizon
            assert info["substep_rewards"][i] == r_info["substep_rewards"]
            for key, value in r_info["diagnostics"].items():
                np.testing.assert_array_equal(info["diagnostics"][key][i], value)
            done[i] = r_term or r_trunc
    assert resets >= 1  # an episode ended inside the run and the next one went on
