"""``geoaac-gym train``: the loss falls, checkpoints round-trip, an interrupted run resumes."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from geoaac_gym.cli import main
from geoaac_gym.envs.collect import CollectConfig, collect, load_demonstrations
from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.harness.model_card import training_evaluation
from geoaac_gym.policies import load, load_policy
from geoaac_gym.policies.checkpoint import CheckpointError
from geoaac_gym.policies.train import TrainConfig, build_chunks, train

TASKS = ["metaworld/reach-v3", "metaworld/button-press-topdown-v3"]
TINY = dict(
    d_model=16,
    num_layers=1,
    num_heads=2,
    ff_mult=1,
    obs_hidden=16,
    batch_size=32,
    warmup_steps=5,
    log_every=5,
    lr=3e-3,
)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(out, TASKS, CollectConfig(episodes=2, seed=0, stop_on_success=True), progress=False)
    return out


def run_train(data, out, config, *, eval_episodes=0, eval_horizon=8, **kwargs):
    """``geoaac-gym train`` as a call: the demonstrations of ``data``, the final evaluation."""
    evaluate_fn = training_evaluation(eval_episodes, eval_horizon)
    return train(
        load_demonstrations(data), out, config, source=data, evaluate_fn=evaluate_fn, **kwargs
    )


def state_of(directory):
    return {k: v.clone() for k, v in load_policy(directory).model.state_dict().items()}


def test_build_chunks_pads_with_the_last_action_and_masks_it():
    episode = {
        "task": "t",
        "observations": np.arange(4 * 2, dtype=np.float64).reshape(4, 2),
        "actions": np.array([[1.0], [2.0], [3.0]]),
    }
    out = build_chunks([episode], chunk_size=4, tasks=["t"])
    assert out["obs"].shape == (3, 2) and out["actions"].shape == (3, 4, 1)
    np.testing.assert_array_equal(
        out["obs"], [[0, 1], [2, 3], [4, 5]]
    )  # the last obs has no action
    np.testing.assert_array_equal(out["actions"][1, :, 0], [2, 3, 3, 3])
    np.testing.assert_array_equal(out["valid"][1], [1, 1, 0, 0])
    np.testing.assert_array_equal(out["valid"][2], [1, 0, 0, 0])
    with pytest.raises(ValueError, match="dict observations; collect with --flat-obs"):
        build_chunks(
            [{**episode, "observations": {"observation": episode["observations"]}}], 4, ["t"]
        )


def test_build_chunks_zero_pads_observations_of_different_sizes_to_obs_dim():
    def episode(task, width):
        obs = np.ones((3, width))
        return {"task": task, "observations": obs, "actions": np.zeros((2, 1))}

    episodes = [episode("reach", 2), episode("push", 4)]
    with pytest.raises(ValueError, match=r"different sizes \[2, 4\]: pass obs_dim"):
        build_chunks(episodes, 4, ["reach", "push"])
    out = build_chunks(episodes, 4, ["reach", "push"], obs_dim=4)
    np.testing.assert_array_equal(out["obs"], [[1, 1, 0, 0]] * 2 + [[1, 1, 1, 1]] * 2)
    with pytest.raises(ValueError, match="observation of 4 entries does not fit .* obs_dim 3"):
        build_chunks(episodes, 4, ["reach", "push"], obs_dim=3)


def test_fetch_tasks_of_different_observation_sizes_train_and_evaluate(tmp_path):
    # FetchReach's flat observation has 10 + 3 entries, FetchPush's 25 + 3: one policy pads.
    fetch = ["robotics/FetchReach-v4", "robotics/FetchPush-v4"]
    data = tmp_path / "fetch"
    config = CollectConfig(episodes=2, seed=0, stop_on_success=True, flat_obs=True)
    collect(data, fetch, config, progress=False)
    out = tmp_path / "ckpt"
    metadata = run_train(
        data, out, TrainConfig(steps=10, save_every=10, **TINY), progress=False, eval_episodes=1
    )
    assert set(metadata["evaluation"]["success"]) == set(fetch)  # train's own evaluation ran
    assert metadata["data"]["obs_dims"] == {fetch[0]: 13, fetch[1]: 28}
    policy = load(out)
    assert policy.config.obs_dim == 28 and policy.config.pad_obs
    assert json.loads((out / "config.json").read_text())["config"]["pad_obs"] is True
    for task in fetch:
        result = evaluate(policy, task, "geoaac", episodes=2, seed=1000, num_envs=2)
        assert len(result.records) == 2 and all(r.length >= 1 for r in result.records)
    sync = evaluate(policy, fetch[0], "fixed-4", episodes=2, num_envs=2, vector="sync")
    serial = evaluate(policy, fetch[0], "fixed-4", episodes=2)
    assert [r.horizons for r in sync.records] == [r.horizons for r in serial.records]
    # One observation size: no padding, the config says so.
    single = run_train(
        data, tmp_path / "push", TrainConfig(steps=2, save_every=2, **TINY),
        tasks=[fetch[1]], progress=False, eval_episodes=0,
    )  # fmt: skip
    assert single["training"]["step"] == 2
    assert not load(tmp_path / "push").config.pad_obs


def test_training_lowers_the_loss_and_saves_a_loadable_checkpoint(demos, tmp_path):
    out = tmp_path / "ckpt"
    config = TrainConfig(steps=60, save_every=30, seed=1, **TINY)
    metadata = run_train(demos, out, config, progress=False, eval_episodes=1, eval_horizon=8)
    losses = [
        json.loads(line)["loss"]
        for line in (out / "train" / "losses.jsonl").read_text().splitlines()
    ]
    assert len(losses) == 12 and losses[-1] < 0.6 * losses[0]
    assert (out / "train" / "loss.png").stat().st_size > 1000
    assert metadata["data"]["tasks"] == TASKS and set(metadata["evaluation"]["success"]) == set(
        TASKS
    )
    policy = load(out)  # a directory works as well as a bundled name
    assert policy.tasks == tuple(TASKS) and policy.metadata["training"]["step"] == 60
    # Save/load is bit-exact: same weights, same predictions.
    again = load_policy(out)
    for key, value in policy.model.state_dict().items():
        assert torch.equal(value, again.model.state_dict()[key]), key
    obs = np.zeros(policy.config.obs_dim)
    np.testing.assert_array_equal(
        policy.predict(obs, task=TASKS[0], rng=4).actions,
        again.predict(obs, task=TASKS[0], rng=4).actions,
    )


def test_an_interrupted_run_resumes_bit_for_bit(demos, tmp_path, capsys):
    config = TrainConfig(steps=40, save_every=10, seed=2, **TINY)
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    run_train(demos, whole, config, progress=False, eval_episodes=0)
    partial = run_train(demos, parts, config, progress=False, eval_episodes=0, stop_after=17)
    assert partial["training"]["step"] == 17
    capsys.readouterr()
    # the same call resumes, and may save at another --save-every (no step depends on it)
    resumed = TrainConfig(steps=40, save_every=7, seed=2, **TINY)
    run_train(demos, parts, resumed, progress=False, eval_episodes=0)
    assert "resuming: 17/40 steps already done" in capsys.readouterr().err
    for name in ("", "train/raw"):
        a, b = state_of(whole / name), state_of(parts / name)
        for key in a:
            assert torch.equal(a[key], b[key]), (name, key)
    assert (whole / "train" / "losses.jsonl").read_text() == (
        parts / "train" / "losses.jsonl"
    ).read_text()
    with pytest.raises(
        ValueError, match=r"different options: --steps \(40 there, 41 now\).*--overwrite"
    ):
        run_train(
            demos,
            parts,
            TrainConfig(steps=41, save_every=10, seed=2, **TINY),
            progress=False,
            eval_episodes=0,
        )


def test_a_corrupted_checkpoint_is_refused(demos, tmp_path):
    out = tmp_path / "ckpt"
    run_train(
        demos, out, TrainConfig(steps=5, save_every=5, **TINY), progress=False, eval_episodes=0
    )
    weights = out / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="model.safetensors"):
        load_policy(out)


def test_a_config_that_does_not_match_the_weights_is_refused(demos, tmp_path):
    out = tmp_path / "ckpt"
    run_train(
        demos, out, TrainConfig(steps=5, save_every=5, **TINY), progress=False, eval_episodes=0
    )
    config = json.loads((out / "config.json").read_text())
    config["config"]["d_model"] = 32
    (out / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match="shape"):
        load_policy(out)


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["train", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 2
    assert "no manifest.json" in capsys.readouterr().err
    assert (
        main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--steps", "0"]) == 2
    )
    assert "steps must be an integer >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no bundled policy or checkpoint directory 'nope'"):
        load("nope")


def synthetic_demos(tasks=("a", "b")):
    rng = np.random.default_rng(0)
    return [
        {"task": t, "observations": rng.normal(size=(6, 3)), "actions": rng.normal(size=(5, 2))}
        for t in tasks
        for _ in range(2)
    ]


def test_train_takes_demonstrations_and_an_injected_evaluation(tmp_path):
    calls = []

    def evaluate_fn(policy, tasks):
        calls.append((policy.tasks, list(tasks)))
        return {"success": {t: 1.0 for t in tasks}}

    config = TrainConfig(steps=4, save_every=2, chunk_size=4, **TINY)
    out = tmp_path / "c"
    metadata = train(synthetic_demos(), out, config, progress=False, evaluate_fn=evaluate_fn)
    assert calls == [(("a", "b"), ["a", "b"])]  # once, with the trained policy and its tasks
    assert metadata["evaluation"] == {"success": {"a": 1.0, "b": 1.0}}
    assert load(out).metadata["evaluation"] == metadata["evaluation"]
    assert metadata["data"]["path"] is None and metadata["training"]["step"] == 4
    assert "evaluation" not in train(synthetic_demos(), tmp_path / "e", config, progress=False)
    with pytest.raises(ValueError, match=r"the data has no demonstrations of \['z'\]"):
        train(synthetic_demos(), tmp_path / "d", config, tasks=["z"], progress=False)
    with pytest.raises(ValueError, match="the data holds no finished demonstrations"):
        train([], tmp_path / "d", config, progress=False)


def test_a_save_interrupted_between_its_files_is_not_resumed(tmp_path):
    config = TrainConfig(steps=6, save_every=2, chunk_size=4, **TINY)
    out = tmp_path / "c"
    train(synthetic_demos(), out, config, progress=False, stop_after=2)
    # As if the raw weights of step 4 were written and the run died before the others.
    raw = out / "train" / "raw" / "config.json"
    document = json.loads(raw.read_text())
    document["metadata"]["training"]["step"] = 4
    raw.write_text(json.dumps(document))
    with pytest.raises(ValueError, match=r"different steps \[2, 4\].*--overwrite"):
        train(synthetic_demos(), out, config, progress=False)
    assert (
        train(synthetic_demos(), out, config, progress=False, overwrite=True)["training"]["step"]
        == 6
    )


def test_training_state_layout(tmp_path):
    out = tmp_path / "c"
    train(
        synthetic_demos(),
        out,
        TrainConfig(steps=2, save_every=2, chunk_size=4, **TINY),
        progress=False,
    )
    state = out / "train" / "training_state"
    assert sorted(p.name for p in state.iterdir()) == [
        "training_state.json",
        "training_state.safetensors",
    ]
    document = json.loads((state / "training_state.json").read_text())
    assert document["step"] == 2 and document["optimizer"]["tuple_keys"][0] == ["betas"]
    assert set(document["extra"]) == {"seconds", "window"}
