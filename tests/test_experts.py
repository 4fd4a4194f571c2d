"""Experts on the real environments (no mocks): scripted Fetch/MetaWorld, NumPy SAC actors."""

from __future__ import annotations

import json

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest

from geoaac_gym.envs import experts, make_env
from geoaac_gym.envs.experts import Expert, MLPActor, expert_for, expert_tasks
from geoaac_gym.harness.experts import evaluate_task

gym.register_envs(gymnasium_robotics)


def _fetch_successes(task: str, seeds, flat: bool = False) -> int:
    env = gym.make(task)
    expert = expert_for(f"robotics/{task}")
    wins = 0
    for s in seeds:
        obs, _ = env.reset(seed=s)
        expert.reset()
        for _ in range(50):
            x = np.concatenate([obs["observation"], obs["desired_goal"]]) if flat else obs
            a = expert(x)
            assert a.shape == (4,) and env.action_space.contains(a.astype(np.float32))
            obs, _, terminated, truncated, info = env.step(a)
            if terminated or truncated:
                break
        wins += bool(info["is_success"])
    env.close()
    return wins


@pytest.mark.parametrize("task", ["FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4"])
def test_fetch_controller_succeeds(task):
    assert _fetch_successes(task, range(5)) >= 4


def test_fetch_expert_takes_flat_observation():
    assert _fetch_successes("FetchPush-v4", [7], flat=True) == 1
    with pytest.raises(TypeError, match="dict observation"):
        expert_for("robotics/FetchPush-v4")(np.zeros(25))


@pytest.mark.parametrize("name", ["reach-v3", "push-v3"])
def test_metaworld_expert_succeeds(name):
    env = make_env(f"metaworld/{name}")
    expert = expert_for(f"metaworld/{name}")
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        success = False
        for _ in range(500):
            a = expert(obs)
            assert env.action_space.contains(a)
            obs, _, _, truncated, info = env.step(a)
            if info["success"]:
                success = True
                break
            if truncated:
                break
        assert success, f"{name} seed {seed}"


def test_metaworld_evaluation_is_reproducible():
    a = evaluate_task("metaworld/reach-v3", episodes=2, seed0=3)
    b = evaluate_task("metaworld/reach-v3", episodes=2, seed0=3)
    a.pop("wall_s"), b.pop("wall_s")
    assert a == b


def test_fetch_evaluation_can_end_at_the_first_success_as_policy_evaluation_does():
    full = evaluate_task("robotics/FetchReach-v4", episodes=3, seed0=5)
    stopped = evaluate_task("robotics/FetchReach-v4", episodes=3, seed0=5, stop_on_success=True)
    assert full["mean_length"] == 50 and stopped["mean_length"] < 50
    assert stopped["success_rate"] == stopped["success_any_step"] == full["success_any_step"]


def _plain_loop(task: str, seeds, stop_on_success: bool) -> dict:
    """The expert evaluation written as its own loop on the raw registry env (what
    ``evaluate_task`` did before it ran in the one rollout loop): the reference it must equal."""
    family = task.split("/")[0]
    expert, env = expert_for(task), make_env(task)
    rows = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        expert.reset()
        ret, steps, ever = 0.0, 0, False
        while True:
            obs, reward, terminated, truncated, info = env.step(expert(obs))
            ret, steps, ever = ret + float(reward), steps + 1, ever or info["success"]
            if (family == "metaworld" or stop_on_success) and info["success"]:
                success = True
                break
            if terminated or truncated:
                success = info["success"] if family != "metaworld" else ever
                break
        rows.append((success, ever, ret, steps))
    env.close()
    success, ever, ret, steps = (list(c) for c in zip(*rows, strict=True))
    return {
        "success_rate": float(np.mean(success)), "n_success": int(np.sum(success)),
        "success_any_step": float(np.mean(ever)), "mean_return": float(np.mean(ret)),
        "mean_length": float(np.mean(steps)),
    }  # fmt: skip


@pytest.mark.parametrize(
    ("task", "stop"),
    [("metaworld/reach-v3", False), ("robotics/FetchPush-v4", False),
     ("robotics/FetchReach-v4", True), ("mujoco/Reacher-v5", False)],
)  # fmt: skip
def test_evaluate_task_equals_the_plain_loop(task, stop):
    # evaluate_task runs the expert in harness.evaluation.rollout (fixed-1 chunks of one
    # action): success (last step or first success), returns and lengths must not change.
    row = evaluate_task(task, episodes=2, seeds=[4, 9], stop_on_success=stop)
    expected = _plain_loop(task, [4, 9], stop)
    assert {k: row[k] for k in expected} == expected


def test_all_metaworld_tasks_have_experts():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    names = experts.metaworld_names()
    assert len(names) == 50 and set(names) == set(ALL_V3_ENVIRONMENTS)
    assert isinstance(expert_for("metaworld/assembly-v3"), Expert)
    assert len(expert_tasks()) == 55


@pytest.mark.parametrize(
    "task", ["robotics/FetchSlide-v4", "metaworld/push-v2", "mujoco/Ant-v5", "push-v3", ""]
)
def test_unknown_task_lists_the_tasks_with_experts(task):
    with pytest.raises(ValueError) as err:
        expert_for(task)
    msg = str(err.value)
    for name in ("metaworld/<name>", "push-v3", "robotics/FetchPush-v4", "mujoco/Pusher-v5"):
        assert name in msg
    assert "FetchSlide-v4 has no expert" in msg


@pytest.mark.parametrize("env_id", ["Reacher-v5", "Pusher-v5"])
def test_sac_numpy_actor_reproduces_sb3_actions(env_id):
    actor = expert_for(f"mujoco/{env_id}")
    assert isinstance(actor, MLPActor) and isinstance(actor, Expert)
    meta = json.loads((experts.DATA_DIR / f"sac_{env_id}.json").read_text())
    obs = np.asarray(meta["reference"]["obs"])
    ref = np.asarray(meta["reference"]["sb3_action"])
    assert obs.shape[0] == 5
    np.testing.assert_allclose(actor(obs), ref, atol=1e-5)  # batch
    np.testing.assert_allclose(np.stack([actor(o) for o in obs]), ref, atol=1e-5)  # one by one
    env = gym.make(env_id)
    assert actor(env.observation_space.sample()).shape == env.action_space.shape
    assert meta["env_id"] == env_id and meta["training_steps"] > 0
    assert {"mean_return", "success_rate"} <= set(meta["final_eval"])


def test_sac_reacher_reaches():
    env = gym.make("Reacher-v5")
    actor = expert_for("mujoco/Reacher-v5")
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(actor(obs))
            done = terminated or truncated
        assert np.linalg.norm(obs[8:10]) < 0.02, f"seed {seed}"


def test_missing_checkpoint_says_how_to_train(tmp_path):
    with pytest.raises(FileNotFoundError, match="geoaac-gym train-sac-expert"):
        expert_for("mujoco/Reacher-v5", data_dir=tmp_path)


@pytest.mark.slow
def test_train_script_exports_a_verified_actor(tmp_path):
    from geoaac_gym import cli

    out, ckpt = tmp_path / "out", tmp_path / "ckpt"
    common = ["train-sac-expert", "--env", "Reacher-v5", "--seed", "1", "--out", str(out)]
    common += ["--ckpt-dir", str(ckpt), "--eval-episodes", "2", "--learning-starts", "100"]
    common += ["--save-every", "150"]
    assert cli.main([*common, "--steps", "300"]) == 0
    assert cli.main([*common, "--steps", "400", "--resume"]) == 0
    meta = json.loads((out / "sac_Reacher-v5.json").read_text())
    assert meta["training_steps"] == 400 and meta["numpy_vs_sb3_max_abs_err"] < 1e-5
    actor = expert_for("mujoco/Reacher-v5", data_dir=out)
    np.testing.assert_allclose(
        actor(np.asarray(meta["reference"]["obs"])), meta["reference"]["sb3_action"], atol=1e-5
    )
    with np.load(out / "sac_Reacher-v5.npz", allow_pickle=False) as f:
        assert all(f[k].dtype == np.float32 for k in f.files)
