"""The reference flow policy: the protocol, the fields of its predictions, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from geoaac_gym import ChunkBatch, ChunkPrediction
from geoaac_gym.policies import ChunkPolicy, FlowMatchingPolicy, FlowPolicyConfig
from geoaac_gym.policies.modeling_flow import FlowActionHead
from geoaac_gym.policies.processing_flow import fit_normalization, pad_observations

OBS, D, H, T = 7, 3, 16, 8
TASKS = ("metaworld/reach-v3", "metaworld/push-v3")


def random_policy(tasks=TASKS, seed=0, **kwargs) -> FlowMatchingPolicy:
    """A policy with random (not zero-initialised) weights, so every layer matters."""
    config = FlowPolicyConfig(
        obs_dim=OBS, action_dim=D, tasks=tasks, d_model=32, num_layers=2, obs_hidden=32, **kwargs
    )
    torch.manual_seed(seed)
    model = FlowActionHead(config)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.2)
    model.set_normalization(
        {
            "obs_mean": np.linspace(-1, 1, OBS),
            "obs_std": np.linspace(0.5, 2, OBS),
            "action_mean": np.array([0.1, -0.2, 0.3]),
            "action_std": np.array([0.5, 1.5, 2.0]),
        }
    )
    return FlowMatchingPolicy(model, task=tasks[0] if tasks else None)


@pytest.fixture(scope="module")
def policy() -> FlowMatchingPolicy:
    return random_policy()


def obs_batch(b: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(b, OBS))


def test_implements_the_protocol(policy):
    assert isinstance(policy, ChunkPolicy)
    assert (policy.chunk_size, policy.action_dim, policy.tasks) == (H, D, TASKS)
    assert policy.denoising_steps == T == policy.predict(obs_batch(1)[0], rng=0).velocities.shape[0]
    single = FlowMatchingPolicy.init(
        FlowPolicyConfig(obs_dim=3, action_dim=2, d_model=16, num_heads=2)
    )
    assert single.tasks == () and isinstance(single, ChunkPolicy)


def test_the_protocol_declares_what_the_harness_reads():
    """tasks and denoising_steps are part of the protocol: a policy without them is not one."""

    class Bare:
        chunk_size, action_dim = 4, 2

        def predict(self, obs, **kwargs): ...

        def predict_batch(self, obs, **kwargs): ...

        def reset(self, seed=None): ...

    assert not isinstance(Bare(), ChunkPolicy)
    Bare.tasks, Bare.denoising_steps = (), None  # e.g. a scripted expert: no velocity trace
    assert isinstance(Bare(), ChunkPolicy)
    members = {"chunk_size", "action_dim", "tasks", "denoising_steps", "predict", "predict_batch"}
    assert members <= set(dir(ChunkPolicy))


def test_prediction_fields_shapes_and_conventions(policy):
    pred = policy.predict(obs_batch(1)[0], num_samples=5, record_attention=True, rng=3)
    assert isinstance(pred, ChunkPrediction)
    assert pred.actions.shape == (H, D) and pred.velocities.shape == (T, H, D)
    assert pred.noise.shape == (H, D) and pred.samples.shape == (5, H, D)
    assert pred.attention.shape == (H, H)
    np.testing.assert_array_equal(pred.times, np.arange(T) / T)  # GR00T: 0 (noise) -> 1
    np.testing.assert_array_equal(pred.samples[0], pred.actions)  # the chunk is sample 0
    # The action tokens attend only to each other: every row is a full softmax.
    np.testing.assert_allclose(pred.attention.sum(axis=1), 1.0, atol=1e-5)
    assert (pred.attention >= 0).all()
    bare = policy.predict(obs_batch(1)[0], rng=3)
    assert bare.samples is None and bare.attention is None


def test_recorded_velocities_reintegrate_to_the_chunk(policy):
    """noise + Σ_t (1/T) v_t reproduces the returned chunk (in action units)."""
    for seed in range(3):
        pred = policy.predict(obs_batch(1, seed)[0], rng=seed)
        x = pred.noise.copy()
        for v in pred.velocities:
            x = x + v / T
        np.testing.assert_allclose(x, pred.actions, rtol=0, atol=1e-12)
        # ... and the trace is the network's: re-evaluating it at the visited points agrees.
    model = policy.model
    obs = obs_batch(1, 5)
    pred = policy.predict(obs[0], rng=9)
    std, mean = model.action_std.double().numpy(), model.action_mean.double().numpy()
    x = (pred.noise - mean) / std
    cond = model.condition(torch.as_tensor(obs, dtype=torch.float32), torch.tensor([0]))
    for t in range(T):
        with torch.no_grad():
            v, _ = model(torch.as_tensor(x[None], dtype=torch.float32), torch.tensor([t / T]), cond)
        np.testing.assert_allclose(
            v[0].double().numpy() * std, pred.velocities[t], rtol=1e-4, atol=2e-5
        )
        x = x + pred.velocities[t] / std / T


def test_samples_differ_and_are_reproducible(policy):
    obs = obs_batch(1)[0]
    a = policy.predict(obs, num_samples=4, rng=11)
    b = policy.predict(obs, num_samples=4, rng=11)
    c = policy.predict(obs, num_samples=4, rng=12)
    np.testing.assert_array_equal(a.samples, b.samples)
    assert not np.allclose(a.samples, c.samples)
    spread = np.abs(a.samples[:, None] - a.samples[None]).max(axis=(2, 3))
    assert (spread[~np.eye(4, dtype=bool)] > 1e-3).all()  # all four differ pairwise
    # The policy's own generator: reset(seed) makes a run reproducible.
    policy.reset(seed=5)
    first = [policy.predict(obs).actions for _ in range(2)]
    policy.reset(seed=5)
    again = [policy.predict(obs).actions for _ in range(2)]
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first[0], first[1])


@pytest.mark.parametrize("b", [1, 3, 5, 16])
def test_batched_equals_one_by_one_bit_for_bit(policy, b):
    obs = obs_batch(b, seed=b)
    tasks = [TASKS[i % 2] for i in range(b)]
    batch = policy.predict_batch(
        obs, tasks=tasks, num_samples=3, record_attention=True, rngs=list(range(b))
    )
    assert isinstance(batch, ChunkBatch) and len(batch) == b
    for i in range(b):
        one = policy.predict(obs[i], task=tasks[i], num_samples=3, record_attention=True, rng=i)
        for name in ("actions", "velocities", "times", "samples", "attention", "noise"):
            np.testing.assert_array_equal(getattr(batch[i], name), getattr(one, name), err_msg=name)


def test_task_conditioning_matters_and_is_checked():
    policy = random_policy()
    obs = obs_batch(1)[0]
    a = policy.predict(obs, task=TASKS[0], rng=0).actions
    b = policy.predict(obs, task=TASKS[1], rng=0).actions
    assert not np.allclose(a, b)
    # A perturbation suffix names the same task.
    np.testing.assert_array_equal(
        policy.predict(obs, task=TASKS[1] + "@shift-0.2", rng=0).actions, b
    )
    with pytest.raises(
        ValueError, match="not one of this policy's tasks: metaworld/reach-v3, metaworld/push-v3"
    ):
        policy.predict(obs, task="metaworld/door-open-v3")
    policy.task = None
    with pytest.raises(ValueError, match="multi-task; pass task=.*metaworld/reach-v3"):
        policy.predict(obs)
    with pytest.raises(ValueError, match=r"tasks must be one name or 2 names .* got 3"):
        policy.predict_batch(obs_batch(2), tasks=[TASKS[0]] * 3)
    single = random_policy(tasks=("metaworld/reach-v3",))
    assert single.task == "metaworld/reach-v3"  # the one task is the default
    single.predict(obs)
    untasked = random_policy(tasks=())
    with pytest.raises(ValueError, match="single-task: it takes no task"):
        untasked.predict(obs, task="metaworld/reach-v3")


def test_bad_arguments_name_the_argument_and_shape(policy):
    with pytest.raises(ValueError, match=r"obs must have shape \(7,\), got \(6,\)"):
        policy.predict(np.zeros(6))
    with pytest.raises(ValueError, match=r"obs must have shape \(B, 7\), got \(7,\)"):
        policy.predict_batch(np.zeros(7))
    with pytest.raises(ValueError, match=r"obs must be finite"):
        policy.predict(np.full(OBS, np.nan))
    with pytest.raises(ValueError, match="num_samples must be an integer >= 1, got 0"):
        policy.predict(np.zeros(OBS), num_samples=0)
    with pytest.raises(ValueError, match="attention_step must be an integer >= 1"):
        policy.predict(np.zeros(OBS), record_attention=True, attention_step=0)
    with pytest.raises(ValueError, match="rngs must be a sequence of 2 generators"):
        policy.predict_batch(np.zeros((2, OBS)), rngs=[1])
    with pytest.raises(ValueError, match="rng must be a numpy.random.Generator or a seed"):
        policy.predict(np.zeros(OBS), rng="seven")


def test_pad_obs_zero_pads_shorter_observations_exactly_as_training_does():
    padded = random_policy(pad_obs=True)
    short = obs_batch(3)[:, :4]  # e.g. FetchReach's 13 entries in a policy of FetchPush's 28
    full = pad_observations(short, OBS)
    assert full.shape == (3, OBS) and not full[:, 4:].any()
    np.testing.assert_array_equal(full[:, :4], short)
    a = padded.predict_batch(short, rngs=[0, 1, 2])
    b = padded.predict_batch(full, rngs=[0, 1, 2])
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.velocities, b.velocities)
    np.testing.assert_array_equal(
        padded.predict(short[0], rng=0).actions, padded.predict(full[0], rng=0).actions
    )
    assert pad_observations(full, OBS) is full  # the full size is left as is
    # Longer observations are never cut: the error names both sizes.
    with pytest.raises(ValueError, match=r"observation of 8 entries does not fit .* obs_dim 7"):
        padded.predict(np.zeros(OBS + 1))
    with pytest.raises(ValueError, match=r"observation of 9 entries does not fit .* obs_dim 7"):
        padded.predict_batch(np.zeros((2, OBS + 2)))
    with pytest.raises(ValueError, match=r"obs must have shape \(B, 7\), got \(4,\)"):
        padded.predict_batch(np.zeros(4))  # padding does not make a row a batch
    # Without pad_obs (the default) the size must match exactly.
    with pytest.raises(ValueError, match=r"obs must have shape \(7,\), got \(4,\)"):
        random_policy().predict(np.zeros(4))


def test_attention_step_is_clipped_to_T_and_selects_the_step(policy):
    obs = obs_batch(1)[0]
    last = policy.predict(obs, record_attention=True, attention_step=T, rng=0).attention
    clipped = policy.predict(obs, record_attention=True, attention_step=100, rng=0).attention
    first = policy.predict(obs, record_attention=True, attention_step=1, rng=0).attention
    np.testing.assert_array_equal(last, clipped)
    assert not np.allclose(first, last)


def test_torch_observations_are_accepted(policy):
    obs = obs_batch(2)
    a = policy.predict_batch(torch.tensor(obs, dtype=torch.float64), rngs=[0, 1]).actions
    np.testing.assert_array_equal(a, policy.predict_batch(obs, rngs=[0, 1]).actions)


def test_config_validation_and_round_trip():
    cfg = FlowPolicyConfig(obs_dim=39, action_dim=4, tasks=list(TASKS))
    assert cfg.tasks == TASKS and FlowPolicyConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="chunk_size must be an integer >= 1, got 0"):
        FlowPolicyConfig(obs_dim=3, action_dim=2, chunk_size=0)
    with pytest.raises(ValueError, match=r"unknown FlowPolicyConfig field\(s\) \['width'\]"):
        FlowPolicyConfig.from_dict({"obs_dim": 3, "action_dim": 2, "width": 5})
    with pytest.raises(ValueError, match="time_sampling must be one of"):
        FlowPolicyConfig(obs_dim=3, action_dim=2, time_sampling="logit")
    with pytest.raises(ValueError, match="repeated names"):
        FlowPolicyConfig(obs_dim=3, action_dim=2, tasks=("a", "a"))
    assert not cfg.pad_obs  # configs saved before pad_obs existed load as unpadded
    assert FlowPolicyConfig.from_dict({"obs_dim": 3, "action_dim": 2}).pad_obs is False
    padded = FlowPolicyConfig(obs_dim=28, action_dim=4, pad_obs=True)
    assert FlowPolicyConfig.from_dict(padded.to_dict()) == padded
    with pytest.raises(ValueError, match="pad_obs must be a bool, got 1"):
        FlowPolicyConfig(obs_dim=3, action_dim=2, pad_obs=1)


def test_normalisation_statistics_live_in_the_state_dict():
    obs = np.random.default_rng(0).normal(3.0, 2.0, size=(500, OBS))
    obs[:, 2] = 7.0  # a constant dimension keeps std 1
    chunks = np.random.default_rng(1).normal(-1.0, 0.5, size=(500, H, D))
    valid = np.ones((500, H), dtype=bool)
    valid[:, 8:] = False
    chunks[:, 8:] = 1e6  # padded entries must not enter the statistics
    stats = fit_normalization(obs, chunks, valid)
    assert stats["obs_std"][2] == 1.0 and abs(stats["obs_mean"][2] - 7.0) < 1e-6
    np.testing.assert_allclose(stats["action_mean"], -1.0, atol=0.05)
    model = FlowActionHead(FlowPolicyConfig(obs_dim=OBS, action_dim=D, d_model=16, num_heads=2))
    model.set_normalization(stats)
    state = model.state_dict()
    np.testing.assert_array_equal(state["action_std"].numpy(), stats["action_std"])
    with pytest.raises(
        ValueError, match=r"normalisation obs_mean must have shape \(7,\), got \(3,\)"
    ):
        model.set_normalization({**stats, "obs_mean": np.zeros(3)})


def test_time_sampling_schedules():
    gen = torch.Generator().manual_seed(0)
    beta = FlowActionHead(FlowPolicyConfig(obs_dim=2, action_dim=2, d_model=8, num_heads=2))
    tau = beta.sample_times(20000, gen)
    assert 0.0 <= tau.min() and tau.max() <= 1.0
    # GR00T's τ = (0.999 − u)/0.999, u ~ Beta(1.5, 1): E[u] = 0.6, so E[τ] ≈ 0.3994.
    assert abs(float(tau.mean()) - (0.999 - 0.6) / 0.999) < 0.01
    uniform = FlowActionHead(
        FlowPolicyConfig(obs_dim=2, action_dim=2, d_model=8, num_heads=2, time_sampling="uniform")
    )
    assert abs(float(uniform.sample_times(20000, gen).mean()) - 0.5) < 0.01
