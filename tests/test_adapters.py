"""geoaac_gym.policies.adapters on analytic flows whose velocities are known in closed form.

Flows: constant velocity, a linear flow v = -lam x + tau b, and the rectified flow to a
Gaussian chunk, whose ODE map is exactly x0 -> mu + sigma x0 (so Euler with many steps must
land there, in either time convention). The recorder is checked against trace_euler inside
hand-written LeRobot/openpi-style loops.
"""

from __future__ import annotations

import re
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from geoaac_gym import ActionLayout, ChunkBatch, ChunkPrediction
from geoaac_gym.policies.adapters import (
    CONVENTIONS,
    VelocityRecorder,
    euler_steps,
    record_velocities,
    reintegrate,
    trace_euler,
    unnormalize,
)
from geoaac_gym.selectors import GeoAAC

H, D, T = 6, 3, 8
ROOT = Path(__file__).resolve().parents[1]


def raises(message: str):
    """pytest.raises(ValueError) matching ``message`` literally."""
    return pytest.raises(ValueError, match=re.escape(message))


# --- analytic flows ---------------------------------------------------------------------------

C = np.arange(H * D, dtype=np.float64).reshape(H, D) / 10.0 - 0.5
LAM, B_LIN = 0.7, np.linspace(-1.0, 1.0, H * D).reshape(H, D)
MU = np.linspace(-0.5, 0.5, H * D).reshape(H, D)
SIGMA = np.linspace(0.1, 1.5, H)[:, None]


def constant(x, tau):
    return np.broadcast_to(C, np.shape(x)).copy()


def linear(x, tau):
    return -LAM * x + tau * B_LIN


def gaussian_gr00t(x, s):
    """E[a - x0 | x_s] for a ~ N(MU, SIGMA^2), x_s = (1 - s) x0 + s a: s from 0 (noise) to 1."""
    var = SIGMA**2
    return MU + (s * var - (1 - s)) / ((1 - s) ** 2 + s**2 * var) * (x - s * MU)


def gaussian_lerobot(x, tau):
    """The same flow in LeRobot's time (tau = 1 - s, noise at 1) and sign (v = E[x0 - a])."""
    return -gaussian_gr00t(x, 1.0 - tau)


def nonlinear(x, tau):
    return np.sin(3.0 * x) * (1.0 + tau) + np.cos(np.arange(x.shape[-1]))


def noise(seed: int = 0, shape=(H, D)) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal(shape)


def hand_euler(fn, x0, steps, ascending):
    """A reference Euler loop written out: visited points, times, velocities, final x."""
    dt = 1.0 / steps if ascending else -1.0 / steps
    x, xs, taus, vs = x0.copy(), [], [], []
    for t in range(steps):
        tau = t / steps if ascending else 1.0 + t * dt
        v = fn(x, tau)
        xs.append(x)
        taus.append(tau)
        vs.append(v)
        x = x + dt * v
    return np.array(xs), np.array(taus), np.array(vs), x


# --- trace_euler ------------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [1, 2, 5, 10])
def test_times_per_convention(steps):
    x0 = noise()
    up = trace_euler(constant, x0, steps, convention="gr00t")
    np.testing.assert_array_equal(up.times, np.arange(steps) / steps)
    for name in ("openpi", "lerobot", "LeRobot"):
        down = trace_euler(constant, x0, steps, convention=name)
        np.testing.assert_allclose(down.times, 1.0 - np.arange(steps) / steps, rtol=0, atol=1e-15)
        assert down.times[0] == 1.0 and (steps == 1 or np.all(np.diff(down.times) < 0))


def test_constant_flow_records_the_constant_and_moves_by_it():
    x0 = noise()
    for convention, sign in (("gr00t", 1.0), ("openpi", -1.0)):
        pred = trace_euler(constant, x0, T, convention=convention)
        assert isinstance(pred, ChunkPrediction) and pred.velocities.shape == (T, H, D)
        np.testing.assert_array_equal(pred.velocities, np.broadcast_to(C, (T, H, D)))
        np.testing.assert_array_equal(pred.noise, x0)
        # Σ dt·c over T steps of |dt| = 1/T: the chunk moves by +c (0 -> 1) or -c (1 -> 0).
        np.testing.assert_allclose(pred.actions, x0 + sign * C, rtol=0, atol=1e-12)


@pytest.mark.parametrize("convention", ["gr00t", "openpi"])
def test_linear_flow_velocities_are_the_closed_form_at_the_visited_points(convention):
    x0 = noise(1)
    xs, taus, vs, final = hand_euler(linear, x0, T, ascending=convention == "gr00t")
    pred = trace_euler(linear, x0, T, convention=convention)
    np.testing.assert_array_equal(pred.times, taus)
    for t in range(T):  # the closed form, evaluated afresh at the independently visited points
        np.testing.assert_allclose(pred.velocities[t], -LAM * xs[t] + taus[t] * B_LIN, atol=1e-14)
    np.testing.assert_allclose(pred.actions, final, rtol=0, atol=1e-14)


@pytest.mark.parametrize(
    ("convention", "fn"), [("gr00t", gaussian_gr00t), ("openpi", gaussian_lerobot)]
)
def test_gaussian_rectified_flow_reaches_the_exact_map(convention, fn):
    # For Gaussian data the flow's time-1 map is x0 -> MU + SIGMA x0; Euler converges to it.
    x0 = noise(2)
    pred = trace_euler(fn, x0, 2000, convention=convention)
    np.testing.assert_allclose(pred.actions, MU + SIGMA * x0, atol=2e-3)
    coarse = trace_euler(fn, x0, 3, convention=convention)
    assert np.abs(coarse.actions - (MU + SIGMA * x0)).max() > 1e-2  # the check has teeth


def test_both_conventions_give_one_chunk_and_one_horizon():
    x0 = noise(3)
    up = trace_euler(gaussian_gr00t, x0, T, convention="gr00t")
    down = trace_euler(gaussian_lerobot, x0, T, convention="lerobot")
    np.testing.assert_allclose(up.actions, down.actions, atol=1e-12)
    np.testing.assert_allclose(up.velocities, -down.velocities, atol=1e-12)
    layout = ActionLayout(translation=(0, 1, 2))
    d_up, d_down = GeoAAC().select(up, layout), GeoAAC().select(down, layout)
    assert d_up.horizon == d_down.horizon
    np.testing.assert_allclose(d_up.diagnostics["profile"], d_down.diagnostics["profile"])


def test_kwargs_reach_the_velocity_fn():
    seen = []

    def fn(x, tau, *, goal, gain=1.0):
        seen.append((goal, gain))
        return gain * (goal - x)

    pred = trace_euler(fn, np.zeros((2, 1)), 4, goal=1.0, gain=2.0)
    assert seen == [(1.0, 2.0)] * 4
    np.testing.assert_allclose(pred.actions, 1.0 - (1 - 2.0 / 4) ** 4)


# --- reintegrate ------------------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    steps=st.integers(1, 24),
    horizon=st.integers(1, 7),
    dim=st.integers(1, 4),
    convention=st.sampled_from(sorted(CONVENTIONS)),
    seed=st.integers(0, 2**16),
)
def test_reintegrate_reproduces_the_chunk(steps, horizon, dim, convention, seed):
    pred = trace_euler(nonlinear, noise(seed, (horizon, dim)), steps, convention=convention)
    np.testing.assert_allclose(reintegrate(pred), pred.actions, rtol=0, atol=1e-12)


@pytest.mark.parametrize("convention", ["gr00t", "openpi"])
def test_reintegrate_catches_a_trace_that_did_not_make_the_chunk(convention):
    pred = trace_euler(nonlinear, noise(4), T, convention=convention)
    other = trace_euler(nonlinear, noise(5), T, convention=convention)  # another generation
    for velocities in (other.velocities, 2.0 * pred.velocities, pred.velocities[:-1]):
        wrong = ChunkPrediction(
            pred.actions,
            velocities=velocities,
            times=pred.times[: len(velocities)],
            noise=pred.noise,
        )
        assert np.abs(reintegrate(wrong) - pred.actions).max() > 1e-3
    if convention == "openpi":  # the same trace read in the other direction ends at 1, past it
        flipped = ChunkPrediction(
            pred.actions, velocities=pred.velocities, times=pred.times[::-1], noise=pred.noise
        )
        with raises("times must lie strictly before the data end 1.0"):
            reintegrate(flipped)


def test_reintegrate_default_times_are_ascending_t_over_T():
    pred = trace_euler(nonlinear, noise(5), T, convention="gr00t")
    bare = ChunkPrediction(pred.actions, velocities=pred.velocities, noise=pred.noise)
    np.testing.assert_allclose(reintegrate(bare), pred.actions, rtol=0, atol=1e-12)


def test_reintegrate_batches_with_their_own_directions():
    x0 = noise(6, (2, H, D))
    up = trace_euler(nonlinear, x0[0], T, convention="gr00t")
    down = trace_euler(nonlinear, x0[1], T, convention="openpi")
    batch = ChunkBatch.from_predictions([up, down])
    np.testing.assert_allclose(reintegrate(batch), batch.actions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(euler_steps(batch.times), [[1 / T] * T, [-1 / T] * T], atol=1e-15)


def test_euler_steps():
    np.testing.assert_allclose(euler_steps([0.0, 0.5]), [0.5, 0.5])
    np.testing.assert_allclose(euler_steps([0.0, 0.1, 0.5]), [0.1, 0.4, 0.5])
    np.testing.assert_allclose(euler_steps([1.0, 0.4]), [-0.6, -0.4])
    assert euler_steps([0.0]).tolist() == [1.0] and euler_steps([1.0]).tolist() == [-1.0]
    with raises("times must be strictly increasing (GR00T) or strictly decreasing"):
        euler_steps([0.0, 0.5, 0.2])
    with raises("a single time of 0.5 leaves the direction of the Euler step undefined"):
        euler_steps([0.5])
    with raises("must lie strictly before the data end 0.0 (ascending times end at 1, descending"):
        euler_steps([1.0, 0.5, 0.0])
    with raises("times must have shape (T,) or (B, T) with T >= 1, got (1, 1, 1)"):
        euler_steps(np.zeros((1, 1, 1)))
    with raises("times must be finite"):
        euler_steps([0.0, np.nan])


# --- torch and batches ------------------------------------------------------------------------


def torch_nonlinear(seen):
    def fn(x, tau):
        seen.append((type(x), type(tau), x.dtype))
        return torch.sin(3.0 * x) * (1.0 + tau) + torch.cos(
            torch.arange(x.shape[-1], dtype=x.dtype)
        )

    return fn


@pytest.mark.parametrize("convention", ["gr00t", "openpi"])
def test_torch_velocity_fn_gives_the_numpy_trace(convention):
    x0 = noise(7)
    seen = []
    ref = trace_euler(nonlinear, x0, T, convention=convention)
    got = trace_euler(torch_nonlinear(seen), torch.from_numpy(x0), T, convention=convention)
    assert seen == [(torch.Tensor, float, torch.float64)] * T  # tensors in, a float time
    for name in ("actions", "velocities", "times", "noise"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=0, atol=1e-12)
    np.testing.assert_allclose(reintegrate(got), got.actions, rtol=0, atol=1e-12)
    # float32: the sampler rounds in float32, the check holds to float32 precision.
    low = trace_euler(torch_nonlinear(seen), torch.from_numpy(x0).float(), T, convention=convention)
    assert seen[-1][2] == torch.float32
    np.testing.assert_allclose(reintegrate(low), low.actions, atol=1e-5)
    assert np.abs(reintegrate(low) - low.actions).max() > 0  # float32 really was used


@pytest.mark.parametrize("convention", ["gr00t", "openpi"])
@pytest.mark.parametrize("use_torch", [False, True])
def test_batched_equals_one_by_one(convention, use_torch):
    x0 = noise(8, (4, H, D))
    fn = torch_nonlinear([]) if use_torch else nonlinear
    wrap = torch.from_numpy if use_torch else np.asarray
    batch = trace_euler(fn, wrap(x0), T, convention=convention)
    assert isinstance(batch, ChunkBatch) and len(batch) == 4
    assert batch.velocities.shape == (4, T, H, D) and batch.noise.shape == (4, H, D)
    for i in range(4):
        one = trace_euler(fn, wrap(x0[i]), T, convention=convention)
        for name in ("actions", "velocities", "times", "noise"):
            np.testing.assert_allclose(getattr(batch[i], name), getattr(one, name), atol=1e-13)
    np.testing.assert_allclose(reintegrate(batch), batch.actions, rtol=0, atol=1e-12)


# --- the recorder in hand-written loops --------------------------------------------------------


class LeRobotStyleFlow(torch.nn.Module):
    """LeRobot's pi0 shape: sample_actions -> euler_integrate(lambda: self.denoise_step(...))."""

    def __init__(self):
        super().__init__()
        self.calls = 0
        self.num_steps = T

    def denoise_step(self, state, prefix_pad_masks, past_key_values, x_t, timestep):
        self.calls += 1
        tau = timestep[:, None, None].double().numpy()  # a (B,) float32 time, as LeRobot passes
        return torch.from_numpy(gaussian_lerobot(x_t.numpy(), tau)).to(x_t.dtype)

    def sample_actions(self, state, noise, num_steps=T, keyword=True):
        bsize, dt = noise.shape[0], -1.0 / num_steps
        x_t = noise
        for step in range(num_steps):  # lerobot.policies.common.flow_matching.euler_integrate
            time = 1.0 + step * dt
            time_tensor = torch.tensor(time, dtype=torch.float32).expand(bsize)
            if keyword:
                v_t = self.denoise_step(
                    state=state,
                    prefix_pad_masks=None,
                    past_key_values=None,
                    x_t=x_t,
                    timestep=time_tensor,
                )
            else:  # openpi's PyTorch port calls it positionally
                v_t = self.denoise_step(state, None, None, x_t, time_tensor)
            x_t = x_t + dt * v_t
        return x_t


def float32_time_velocity(x, tau):
    """What LeRobotStyleFlow computes, for trace_euler: the time rounded to float32 as there."""
    return gaussian_lerobot(x, float(np.float32(tau)))


@pytest.mark.parametrize("keyword", [True, False])
def test_recorder_in_a_lerobot_loop_equals_trace_euler(keyword):
    model, x0 = LeRobotStyleFlow(), noise(9, (2, H, D))
    with record_velocities(model, "denoise_step") as rec:
        chunk = model.sample_actions(None, torch.from_numpy(x0), keyword=keyword)
    assert model.calls == T and len(rec) == T
    pred = rec.prediction(actions=chunk)
    ref = trace_euler(float32_time_velocity, x0, T, convention="lerobot")
    assert isinstance(pred, ChunkBatch)
    np.testing.assert_allclose(pred.actions, ref.actions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pred.velocities, ref.velocities, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pred.noise, ref.noise, rtol=0, atol=0)
    # Recorded times are the float32 time tensor's values: equal to 1 - t/T to float32.
    np.testing.assert_allclose(pred.times, ref.times, rtol=0, atol=1e-7)
    np.testing.assert_allclose(reintegrate(pred), chunk.numpy(), rtol=0, atol=1e-6)
    # Without actions, the last update is taken from the recorded points.
    np.testing.assert_allclose(rec.prediction().actions, chunk.numpy(), rtol=0, atol=1e-6)


def test_recorder_velocities_are_the_closed_form_at_the_recorded_points():
    rec = VelocityRecorder(gaussian_lerobot, x_arg=0, time_arg="tau")
    _, _, _, final = hand_euler(rec, noise(10), T, ascending=False)
    for r in rec.records:
        np.testing.assert_allclose(r.v, gaussian_lerobot(r.x, r.tau), rtol=0, atol=0)
    for a, b in zip(rec.records, rec.records[1:], strict=False):  # the points really were visited
        np.testing.assert_allclose(b.x, a.x - a.v / T, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rec.prediction().actions, final, rtol=0, atol=1e-15)


def test_recorder_gives_trace_euler_for_gr00t_and_squeezes_a_batch_of_one():
    x0 = noise(11, (1, H, D))
    rec = VelocityRecorder(gaussian_gr00t, x_arg="x", time_arg="s")
    *_, final = hand_euler(lambda x, s: rec(x=x, s=s), x0, T, ascending=True)
    pred = rec.prediction(actions=final, squeeze_batch=True)
    ref = trace_euler(gaussian_gr00t, x0[0], T)
    assert isinstance(pred, ChunkPrediction)
    for name in ("actions", "velocities", "times", "noise"):
        np.testing.assert_allclose(getattr(pred, name), getattr(ref, name), rtol=0, atol=1e-15)
    assert isinstance(rec.prediction(actions=final[0], squeeze_batch=True), ChunkPrediction)
    assert isinstance(rec.prediction(), ChunkBatch)


def test_recorder_selects_the_velocity_from_a_tuple_or_dict():
    rec = VelocityRecorder(lambda x_t, timestep: ("hidden", constant(x_t, timestep)), output=1)
    assert rec(x_t=np.zeros((H, D)), timestep=0.0)[0] == "hidden"  # the full return passes on
    rec = VelocityRecorder(lambda x_t, timestep: {"v_t": -x_t, "h": 1}, output="v_t")
    assert rec(x_t=np.ones((H, D)), timestep=0.0)["h"] == 1
    np.testing.assert_array_equal(rec.records[0].v, -np.ones((H, D)))


def test_recorder_cuts_padded_action_dims():
    rec = VelocityRecorder(lambda x_t, timestep: np.concatenate([C, 5 + x_t[:, D:]], axis=1))
    x = np.concatenate([np.zeros((H, D)), np.ones((H, 2))], axis=1)  # D real + 2 padded dims
    for step in range(2):
        x = x - 0.5 * rec(x_t=x, timestep=1.0 - step / 2)
    with raises(
        "actions have D=3 but the recorded x has D=5: if the policy pads its actions, pass action_dim=3"
    ):
        rec.prediction(actions=x[:, :D])
    pred = rec.prediction(actions=x[:, :D], action_dim=D)
    assert pred.velocities.shape == (2, H, D)
    np.testing.assert_allclose(reintegrate(pred), pred.actions, atol=1e-15)


def test_recorder_takes_one_time_from_a_batched_tensor_and_records_copies():
    rec = VelocityRecorder(lambda x_t, timestep: x_t * 0 + 1)
    x = torch.zeros(3, H, D, dtype=torch.bfloat16, requires_grad=True)  # a VLA's dtype, with grad
    rec(x_t=x, timestep=torch.full((3,), 0.5))
    assert rec.records[0].tau == 0.5 and rec.records[0].x.dtype == np.float64
    with raises("the time at call 1 differs across the batch ([1.0, 0.0, 0.0]); only one flow"):
        rec(x_t=x, timestep=torch.tensor([1.0, 0.0, 0.0]))
    # float64 tensors share memory with .numpy(): the record must still be a copy.
    rec, x = VelocityRecorder(lambda x_t, timestep: x_t * 0 + 1), torch.zeros(H, D).double()
    rec(x_t=x, timestep=torch.tensor(0.5))
    v = rec.velocity_fn(x, 0.5)
    x.add_(1.0)
    v.add_(1.0)
    assert rec.records[-1].x.max() == 0.0 and rec.records[-1].v.max() == 1.0


def test_recorder_records_x_before_the_call():
    def edits_its_input(x_t, timestep):
        v = -x_t.copy()
        x_t += 1.0  # a model that edits its input in place
        return v

    rec = VelocityRecorder(edits_its_input)
    rec(x_t=np.ones((H, D)), timestep=0.0)
    np.testing.assert_array_equal(rec.records[0].x, np.ones((H, D)))


def test_record_velocities_restores_the_method():
    model, x0 = LeRobotStyleFlow(), torch.from_numpy(noise(12, (1, H, D)))
    bound = model.denoise_step
    with record_velocities(model, "denoise_step") as rec:
        # the instance's method is the recorder (behind torch.compiler.disable)
        assert "denoise_step" in vars(model) and len(rec) == 0
        model.sample_actions(None, x0)
        assert len(rec) == T
    assert "denoise_step" not in vars(model) and model.denoise_step == bound
    with pytest.raises(RuntimeError, match="policy failed"):  # restored when the loop raises
        with record_velocities(model, "denoise_step"):
            raise RuntimeError("policy failed")
    assert "denoise_step" not in vars(model)
    # Nested patches unwind to the previous one, then to the class's method.
    with record_velocities(model, "denoise_step") as outer:
        with record_velocities(model, "denoise_step") as inner:
            model.sample_actions(None, x0, num_steps=2)
        assert len(inner) == 2 and len(outer) == 2  # the inner one passed calls on
        model.sample_actions(None, x0, num_steps=1)  # the outer one is back
        assert len(inner) == 2 and len(outer) == 3
    assert "denoise_step" not in vars(model)
    # Only this instance is patched.
    other = LeRobotStyleFlow()
    with record_velocities(model, "denoise_step") as rec:
        other.sample_actions(None, x0, num_steps=3)
    assert len(rec) == 0 and other.calls == 3


def test_recorder_reset_between_generations():
    model, x0 = LeRobotStyleFlow(), torch.from_numpy(noise(13, (1, H, D)))
    with record_velocities(model, "denoise_step") as rec:
        model.sample_actions(None, x0, num_steps=3)
        model.sample_actions(None, x0, num_steps=3)
        with raises("the recorded times [1.0, 0.6666666865348816, 0.3333333432674408, 1.0,"):
            rec.prediction()
        rec.reset()
        chunk = model.sample_actions(None, x0, num_steps=3)
    pred = rec.prediction(actions=chunk, squeeze_batch=True)
    assert pred.denoising_steps == 3


# --- unnormalize ------------------------------------------------------------------------------


def test_unnormalize_keeps_the_trace_faithful_and_the_geometry_only_under_a_global_scale():
    pred = trace_euler(gaussian_lerobot, noise(14), T, convention="lerobot")
    std, mean = np.array([2.0, 0.5, 3.0]), np.array([0.1, -0.2, 0.3])
    env = unnormalize(pred, std, mean)
    np.testing.assert_allclose(env.actions, pred.actions * std + mean)
    np.testing.assert_allclose(env.velocities, pred.velocities * std)
    np.testing.assert_allclose(reintegrate(env), env.actions, rtol=0, atol=1e-12)
    geo = GeoAAC(motion_bound=False)
    profile = geo.select(pred).diagnostics["profile"]
    same = geo.select(unnormalize(pred, 4.0, 1.0)).diagnostics["profile"]
    np.testing.assert_allclose(same, profile, rtol=1e-6)
    assert np.abs(geo.select(env).diagnostics["profile"] - profile).max() > 1e-3
    batch = unnormalize(trace_euler(nonlinear, noise(15, (2, H, D)), T), std, mean)
    np.testing.assert_allclose(reintegrate(batch), batch.actions, rtol=0, atol=1e-12)
    with raises("scale must be a finite scalar or have shape (3,) (D=3), got shape (2,)"):
        unnormalize(pred, [1.0, 2.0])
    with raises("pred must be a ChunkPrediction or a ChunkBatch, got dict"):
        unnormalize({}, 1.0)


# --- every error ------------------------------------------------------------------------------


@pytest.mark.parametrize("steps", [0, -3, 2.5, True, "4", None])
def test_trace_euler_rejects_bad_steps(steps):
    with raises(f"steps must be an integer >= 1, got {steps!r}"):
        trace_euler(constant, noise(), steps)


def test_trace_euler_errors():
    x0 = noise()
    with raises("unknown convention 'diffusers'; expected one of ['gr00t', 'openpi', 'lerobot']"):
        trace_euler(constant, x0, T, convention="diffusers")
    with raises("velocity_fn must be callable, got int"):
        trace_euler(3, x0, T)
    with raises("x0 must have shape (H, D) or (B, H, D) with no empty axis, got (6,)"):
        trace_euler(constant, np.zeros(H), T)
    with raises("x0 must have shape (H, D) or (B, H, D) with no empty axis, got (0, 3)"):
        trace_euler(constant, np.zeros((0, D)), T)
    with raises("x0 must be finite"):
        trace_euler(constant, np.full((H, D), np.inf), T)
    with raises("x0 must be a numeric array, got str"):
        trace_euler(constant, "noise", T)
    with raises(
        "velocity_fn returned shape (6, 2) at step 0 (tau=0); expected the shape of x, "
        "(H, D) = (6, 3)"
    ):
        trace_euler(lambda x, tau: x[:, :2], x0, T)
    with raises("expected the shape of x, (B, H, D) = (2, 6, 3)"):
        trace_euler(lambda x, tau: x[0], noise(0, (2, H, D)), T)

    def blows_up(x, tau):
        return np.full_like(x, np.inf) if tau == 0.75 else x  # the 2nd openpi time is 0.75

    with raises("velocity_fn returned a non-finite velocity at step 1 (tau=0.75): v[0, 0] = inf"):
        trace_euler(blows_up, np.ones((H, D)), 4, convention="openpi")
    with raises("velocity_fn must return a torch tensor like x0, got ndarray at step 0"):
        trace_euler(lambda x, tau: np.zeros((H, D)), torch.zeros(H, D), T)
    with raises("velocity_fn must return a NumPy array like x0, got Tensor at step 0"):
        trace_euler(lambda x, tau: torch.zeros(H, D), x0, T)


def test_reintegrate_errors():
    with raises("reintegrate needs velocities and noise, which this prediction does not have"):
        reintegrate(ChunkPrediction(np.zeros((H, D))))
    with raises("reintegrate needs noise, which this prediction does not have"):
        reintegrate(ChunkPrediction(np.zeros((H, D)), velocities=np.ones((T, H, D))))
    with raises("pred must be a ChunkPrediction or a ChunkBatch, got ndarray"):
        reintegrate(np.zeros((H, D)))


def test_recorder_errors():
    with raises("velocity_fn must be callable or None, got str"):
        VelocityRecorder("denoise_step")
    with raises("x_arg must be a positional index >= 0 or a parameter name, got -1"):
        VelocityRecorder(constant, x_arg=-1)
    with raises("time_arg must be a positional index >= 0 or a parameter name, got ''"):
        VelocityRecorder(constant, time_arg="")
    with raises("output must be None, an index or a key, got 1.5"):
        VelocityRecorder(constant, output=1.5)
    rec = VelocityRecorder(constant)  # parameters x, tau: not LeRobot's names
    with raises("x_arg='x_t' is not among the arguments of this call (2 positional, keywords [])"):
        rec(np.zeros((H, D)), 0.0)
    rec = VelocityRecorder(constant, x_arg=0, time_arg=5)
    with raises("time_arg=5 is not among the arguments of this call"):
        rec(np.zeros((H, D)), 0.0)
    rec = VelocityRecorder(lambda x_t, timestep: (x_t,), output=2)
    with raises(
        "output=2 does not select the velocity from velocity_fn's return value of type tuple"
    ):
        rec(x_t=np.zeros((H, D)), timestep=0.0)
    rec = VelocityRecorder(lambda x_t, timestep: x_t[:1])
    with raises(
        "velocity_fn returned shape (1, 3) at call 0; expected the shape of x, (H, D) = (6, 3)"
    ):
        rec(x_t=np.zeros((H, D)), timestep=0.0)
    rec = VelocityRecorder(lambda x_t, timestep: np.full_like(x_t, np.nan))
    with raises("velocity_fn returned a non-finite velocity at call 0: v[0, 0] = nan"):
        rec(x_t=np.zeros((H, D)), timestep=0.0)
    rec = VelocityRecorder(lambda x_t, timestep: x_t)
    with raises("the time at call 0 must be a finite number, got nan"):
        rec(x_t=np.zeros((H, D)), timestep=float("nan"))
    with raises("x must have shape (H, D) or (B, H, D) with no empty axis, got (6,)"):
        rec(x_t=np.zeros(H), timestep=0.0)
    rec(x_t=np.zeros((H, D)), timestep=0.0)
    with raises("x has shape (2, 6, 3) at call 1 but (6, 3) at call 0; call reset() between"):
        rec(x_t=np.zeros((2, H, D)), timestep=0.1)
    with raises("squeeze_batch=True needs a recorded x of shape (1, H, D), got (6, 3)"):
        rec.prediction(squeeze_batch=True)
    with raises("action_dim must be an integer in [1, 3], got 4 (the recorded D is 3)"):
        rec.prediction(action_dim=4)
    with raises("actions must have the shape of the recorded x, (6, 3), got (5, 3)"):
        rec.prediction(actions=np.zeros((5, D)))
    with raises("no velocity was recorded: was the patched method called"):
        VelocityRecorder(constant).prediction()
    with raises("this recorder wraps no velocity_fn; feed it with record(x, tau, v)"):
        VelocityRecorder()(np.zeros((H, D)), 0.0)


def test_record_velocities_errors():
    model = LeRobotStyleFlow()
    with raises("LeRobotStyleFlow has no method 'denoise' to record"):
        with record_velocities(model, "denoise"):
            pass
    with raises("LeRobotStyleFlow has no method 'num_steps' to record"):
        with record_velocities(model, "num_steps"):
            pass
    with raises("method_name must be a method's name, got 3"):
        with record_velocities(model, 3):
            pass


def test_record_feeds_a_recorder_without_a_velocity_fn():
    rec, x = VelocityRecorder(), noise(16)
    for t in range(T):  # e.g. from a jax.debug.callback in a jitted loop
        v = gaussian_gr00t(x, t / T)
        rec.record(x, t / T, v)
        x = x + v / T
    pred = rec.prediction(actions=x)
    np.testing.assert_allclose(pred.actions, trace_euler(gaussian_gr00t, noise(16), T).actions)


# --- packaging and the example ----------------------------------------------------------------


def test_import_does_not_load_torch():
    code = "import sys, geoaac_gym.policies.adapters; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_example_runs(capsys):
    runpy.run_path(str(ROOT / "examples" / "adapt_flow_policy.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert (
        "fidelity |reintegrate - actions| = " in out and "same chunk as the policy's: True" in out
    )
    fidelity = float(re.search(r"actions\| = (\S+)", out).group(1))
    assert fidelity < 1e-12


def test_docstring_examples():
    # The examples of the adapters' modules, also when pytest is given only this file.
    import doctest

    from geoaac_gym.policies import (
        adapters,
        euler_trace,
        lerobot_hooks,
        normalization,
        velocity_recorder,
    )

    modules = (adapters, euler_trace, velocity_recorder, lerobot_hooks, normalization)
    results = [doctest.testmod(m, optionflags=doctest.ELLIPSIS) for m in modules]
    assert sum(r.attempted for r in results) >= 10 and all(r.failed == 0 for r in results)
