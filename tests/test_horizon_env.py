"""HorizonSelectionEnv (``geoaac_gym/HorizonSelection-v0``) and ``geoaac-gym train-horizon``:
the Gymnasium API, seeds, vector envs, the same decisions as the ``learned`` selector in
``evaluate``, and training end to end (a few hundred timesteps of a tiny random policy on
``metaworld/reach-v3``)."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from tiny_policies import random_policy, saved_random_policy

import geoaac_gym
from geoaac_gym.cli import main
from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.harness.horizon_env import HorizonSelectionEnv
from geoaac_gym.harness.train_horizon import CURVE_FIELDS, check_training_seeds, latest_checkpoint
from geoaac_gym.make import HORIZON_ENV_ID
from geoaac_gym.seeding import episode_seed
from geoaac_gym.selectors import LearnedHorizon
from geoaac_gym.selectors.learned import CONFIG_FILE, WEIGHTS_FILE, feature_size, save_export

TASK = "metaworld/reach-v3"
ASYNC = f"{TASK}@async-4"
STEPS = 40  # the tasks' episode limit here: short episodes

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def policy():
    return random_policy(TASK)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


@pytest.fixture(scope="module")
def env(policy):
    env = HorizonSelectionEnv(ASYNC, policy, max_task_steps=STEPS)
    yield env
    env.close()


def rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [(obs, info)]
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        out.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return out


def test_the_spaces_and_check_env(env):
    from gymnasium.utils.env_checker import check_env

    assert env.action_space == gym.spaces.Discrete(16)
    assert env.observation_space.shape == (feature_size(16),)
    assert env.observation_space.dtype == np.float32
    check_env(env, skip_render_check=True)


def test_gym_make_builds_it():
    made = gym.make(HORIZON_ENV_ID, task=TASK, policy=random_policy(TASK), max_task_steps=STEPS)
    try:
        obs, _ = made.reset(seed=5000)
        assert made.observation_space.contains(obs)
        assert made.unwrapped.chunked.inference_delay == 0
    finally:
        made.close()
    assert HORIZON_ENV_ID in gym.registry and geoaac_gym.make.__module__ == "geoaac_gym.make"


def test_seeds_follow_the_pairing_contract_and_reproduce(env):
    actions = [0, 15, 7, 3, 11, 2, 9, 5, 1, 12]
    first, again = rollout(env, 5000, actions), rollout(env, 5000, actions)
    assert len(first) == len(again)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:] == b[1:]
    other = rollout(env, 5001, actions)
    assert not np.array_equal(first[1][0], other[1][0])
    # reset(seed=s) is episode 0 of run s; reset() the next; options pick one
    _, info = env.reset(seed=5000)
    assert info == {"episode_index": 0, "episode_seed": episode_seed(5000, 0)}
    _, info = env.reset()
    assert info == {"episode_index": 1, "episode_seed": episode_seed(5000, 1)}
    _, info = env.reset(options={"episode": 7})
    assert info["episode_seed"] == episode_seed(5000, 7)
    with pytest.raises(ValueError, match="reset options are"):
        env.reset(options={"task": "x"})


def test_rewards_and_infos(env):
    steps = rollout(env, 5000, [0] * 50)
    *_, last = steps
    rewards = [s[1] for s in steps[1:]]
    assert last[3] and not last[2]  # truncated at the task's limit, no success
    assert rewards == [-0.01] * len(rewards)  # no success: the inference cost alone
    infos = [s[-1] for s in steps[1:]]
    assert [i["requested_horizon"] for i in infos] == [1] * len(infos)
    assert {i["horizon"] for i in infos} == {5}  # the async clamp: d + 1
    assert sum(i["env_steps"] for i in infos) == STEPS
    assert infos[-1]["is_success"] is False and infos[-1]["inferences"] == len(infos)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(0)
    env.reset(seed=5000)
    for bad in (16, -1, 2.0, True):
        with pytest.raises(ValueError, match=r"action must be an integer in \[0, 15\]"):
            env.step(bad)


def test_the_observations_are_the_selectors_features(env, tmp_path):
    """At every decision the env's observation is what ``learned`` computes from the same
    chunk: its latency (async, clamped horizons) and the steps the wrapper ran."""
    rng = np.random.default_rng(0)
    layers = [(rng.standard_normal((16, feature_size(16))).astype(np.float32), np.zeros(16, np.float32))]  # fmt: skip
    save_export(tmp_path / "rule", layers, chunk_size=16, geometry_features=True, activation="tanh")
    rule = LearnedHorizon(str(tmp_path / "rule"))
    rule.bind(env.chunked.context)
    obs, _ = env.reset(seed=5002)
    done, horizons = False, []
    while not done:
        step = env.chunked.decision_step()
        np.testing.assert_array_equal(rule.features(env.prediction, env.chunked.layout, step), obs)
        horizon = rule.select(env.prediction, env.chunked.layout, step).horizon
        obs, _, terminated, truncated, info = env.step(horizon - 1)
        horizons.append(info["horizon"])
        done = terminated or truncated
    assert len(horizons) > 3 and len(set(horizons)) > 1


def test_the_env_decides_as_the_learned_selector_does_in_evaluate(policy, tmp_path):
    """The export's argmax in the env gives the horizons ``evaluate`` records for
    ``learned[path=...]`` on the same episode: one feature vector, one seed contract."""
    rng = np.random.default_rng(1)
    size, k = feature_size(16), np.arange(16.0)
    # logits_k = 16 k t - k² / 2 (+ a little geometry): the horizon grows with the time t
    weight = 0.3 * rng.standard_normal((16, size))
    weight[:, -1] = 16 * k
    layers = [(weight.astype(np.float32), (-(k**2) / 2).astype(np.float32))]
    path = save_export(
        tmp_path / "rule", layers, chunk_size=16, geometry_features=True, activation="tanh"
    )
    rule = LearnedHorizon(str(path))
    env = HorizonSelectionEnv(f"{TASK}@delay-2", policy, max_task_steps=STEPS)
    try:
        obs, _ = env.reset(seed=5003)
        horizons, done = [], False
        while not done:
            action = int(np.argmax(rule.export.logits(obs)))
            obs, _, terminated, truncated, info = env.step(action)
            horizons.append(info["horizon"])
            done = terminated or truncated
    finally:
        env.close()
    record = evaluate(
        policy, f"{TASK}@delay-2", f"learned[path={path}]", episodes=1, seed=5003,
        max_episode_steps=STEPS,
    ).records[0]  # fmt: skip
    assert record.horizons == horizons
    assert len(set(horizons)) > 1


def test_sync_and_async_vector_envs_agree(checkpoint):
    make = [
        lambda: HorizonSelectionEnv(ASYNC, str(checkpoint), max_task_steps=STEPS) for _ in range(2)
    ]
    sync = gym.vector.SyncVectorEnv(make)
    parallel = gym.vector.AsyncVectorEnv(make, context="forkserver")
    try:
        results = []
        for vec in (sync, parallel):
            obs, _ = vec.reset(seed=[5000, 5001])
            steps = [obs]
            for a in ([3, 9], [15, 0], [7, 7]):
                obs, reward, *_ = vec.step(np.array(a))
                steps.append(obs)
                steps.append(reward)
            results.append(steps)
        for a, b in zip(*results, strict=True):
            np.testing.assert_array_equal(a, b)
        assert not np.array_equal(results[0][0][0], results[0][0][1])  # two runs, two seeds
    finally:
        sync.close()
        parallel.close()


# --- training ---------------------------------------------------------------------------------


def train_args(checkpoint, out, *extra):
    return [
        "train-horizon", "--policy", str(checkpoint), "--task", ASYNC, "--out", str(out),
        "--num-envs", "2", "--n-steps", "16", "--batch-size", "32", "--n-epochs", "1",
        "--max-task-steps", str(STEPS), "--save-every", "32", "--quiet", *extra,
    ]  # fmt: skip


def test_train_horizon_end_to_end_and_resume(checkpoint, tmp_path, policy, capsys):
    out = tmp_path / "run"
    assert main(train_args(checkpoint, out, "--timesteps", "64")) == 0
    assert latest_checkpoint(out)[1]["timesteps"] == 64
    files = {p.name for p in out.iterdir()}
    assert files == {
        CONFIG_FILE,
        WEIGHTS_FILE,
        "README.md",
        "curve.csv",
        "curve.png",
        "checkpoints",
    }
    rows = (out / "curve.csv").read_text().splitlines()
    assert rows[0] == ",".join(CURVE_FIELDS) and len(rows) == 3  # a rollout is 32 decisions
    config = json.loads((out / CONFIG_FILE).read_text())
    training = config["training"]
    assert training["timesteps"] == 64 and training["data"]["run_seeds"] == [5000, 5001]
    assert training["numpy_vs_sb3"]["agree"] == training["numpy_vs_sb3"]["observations"]
    assert config["max_episode_steps"] == STEPS
    card = (out / "README.md").read_text()
    assert "geoaac-gym train-horizon --policy" in card and "run seeds 5000..5001" in card

    # the same command again resumes, the step count goes on; --resume is accepted, ignored
    episodes = latest_checkpoint(out)[1]["episodes"]
    capsys.readouterr()
    assert main(train_args(checkpoint, out, "--timesteps", "96")) == 0
    assert "resuming: 64/96 steps already done" in capsys.readouterr().err
    assert main(train_args(checkpoint, out, "--timesteps", "128", "--resume")) == 0
    path, state = latest_checkpoint(out)
    assert path.name == "ppo_128.zip" and state["timesteps"] == 128
    assert sorted(p.name for p in (out / "checkpoints").glob("*.zip")) == [
        "ppo_128.zip",
        "ppo_96.zip",
    ]
    assert [r["timesteps"] for r in state["curve"]] == [32, 64, 96, 128]
    assert len(state["commands"]) == 3 and state["commands"][2].endswith("--resume")
    assert all(after > before for after, before in zip(state["episodes"], episodes, strict=True))
    assert json.loads((out / CONFIG_FILE).read_text())["training"]["timesteps"] == 128

    # a rerun that changes the training is refused, naming the option and both values
    assert main(train_args(checkpoint, out, "--timesteps", "160", "--no-geometry")) == 2
    assert "--no-geometry: geometry (True there, False now)" in capsys.readouterr().err
    assert main(train_args(checkpoint, out, "--timesteps", "160", "--num-envs", "3")) == 2
    assert "--num-envs (2 there, 3 now)" in capsys.readouterr().err
    assert latest_checkpoint(out)[1]["timesteps"] == 128

    # the export is a selector: learned[path=OUT] in an evaluation
    result = evaluate(
        policy, ASYNC, f"learned[path={out}]", episodes=1, seed=5000, max_episode_steps=STEPS
    )
    assert result.selector == "learned[path=run]" and result.records[0].inferences > 0

    # --overwrite starts over
    assert main(train_args(checkpoint, out, "--timesteps", "32", "--overwrite")) == 0
    assert "resuming" not in capsys.readouterr().err
    path, state = latest_checkpoint(out)
    assert [p.name for p in (out / "checkpoints").glob("*.zip")] == ["ppo_32.zip"]
    assert state["timesteps"] == 32 and len(state["commands"]) == 1


def test_train_horizon_refuses_evaluation_seeds_and_bad_options(checkpoint, tmp_path, capsys):
    assert main(train_args(checkpoint, tmp_path / "a", "--seed", "999", "--timesteps", "8")) == 2
    err = capsys.readouterr().err
    assert "run seeds 999..1000 (one per sub-env) overlap the evaluation seeds 1000-1999" in err
    assert main(train_args(checkpoint, tmp_path / "c", "--timesteps", "0")) == 2
    assert "--timesteps must be" in capsys.readouterr().err
    assert (
        main(train_args(checkpoint, tmp_path / "d", "--num-envs", "1", "--task", f"{TASK}@delay-4"))
        == 2
    )
    assert "num_envs must be at least the number of tasks (2" in capsys.readouterr().err
    assert check_training_seeds(2000, 4) == range(2000, 2004)
    with pytest.raises(ValueError, match="overlap the evaluation seeds"):
        check_training_seeds(1999, 1)


# --- the bundled rules ------------------------------------------------------------------------

BUNDLED = {"mt10": True, "mt10-nogeometry": False}  # name: trained with the geometry features


@pytest.mark.parametrize("name", sorted(BUNDLED))
def test_a_bundled_rule_is_a_small_export_trained_on_tuning_seeds(name):
    from geoaac_gym.harness.train_horizon import EVALUATION_SEEDS
    from geoaac_gym.selectors.learned import BUNDLED_DIR

    directory = BUNDLED_DIR / name
    assert sorted(p.name for p in directory.iterdir()) == sorted(
        ["README.md", "config.json", "curve.csv", "curve.png", "model.safetensors"]
    )  # the export and its model card; never SB3's pickled checkpoints
    assert sum(p.stat().st_size for p in directory.iterdir()) < 200_000
    config = json.loads((directory / CONFIG_FILE).read_text())
    assert config["features"]["geometry"] is BUNDLED[name]
    data = config["training"]["data"]
    assert data["policy"] == "metaworld-mt10" and len(data["tasks"]) == 30
    first, last = data["run_seeds"]
    assert not set(range(first, last + 1)) & set(EVALUATION_SEEDS)
    card = (directory / "README.md").read_text()
    assert "geoaac-gym train-horizon" in card and f"{config['training']['timesteps']}" in card
    rule = geoaac_gym.selectors.make_selector(f"learned[path={name}]")
    assert isinstance(rule, LearnedHorizon) and rule.label == f"learned[path={name}]"


def test_the_bundled_rule_and_its_ablation_share_their_training_but_the_features():
    from geoaac_gym.selectors.learned import BUNDLED_DIR

    configs = [json.loads((BUNDLED_DIR / n / CONFIG_FILE).read_text())["training"] for n in BUNDLED]
    settings = [{k: v for k, v in c["settings"].items() if k != "geometry"} for c in configs]
    assert settings[0] == settings[1]  # same tasks, seeds, reward and PPO settings
    assert configs[0]["timesteps"] == configs[1]["timesteps"]


def test_the_bundled_rule_runs_the_bundled_policy_on_a_real_task():
    from geoaac_gym.policies import load

    result = evaluate(
        load("metaworld-mt10"), "metaworld/push-v3@async-4", "learned[path=mt10]",
        episodes=1, seed=5000, max_episode_steps=60,
    )  # fmt: skip
    (record,) = result.records
    assert result.selector == "learned[path=mt10]" and record.horizons
    assert all(5 <= h <= 12 for h in record.horizons)  # the async clamp, d = 4
