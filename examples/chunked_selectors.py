"""Run a chunked MuJoCo env (Reacher-v5) with every horizon selector.

The whole data path in one file: observation -> a flow-matching generation (chunk + velocity
trace + samples + attention) -> ChunkedExecutionWrapper -> selector -> env.

The "policy" here is an analytic flow, not a trained network (those come with
``geoaac_gym.policies``): the data distribution of action k is a Gaussian
N(mu_k, sigma_k^2) around the next H actions of a reaching controller (rolled out on a copy
of the simulator), with sigma_k growing along the chunk (far-future actions are less
certain). For Gaussian data and
Gaussian noise the flow-matching velocity is known in closed form,

    v(x, tau) = mu + (tau sigma^2 - (1 - tau)) / ((1 - tau)^2 + tau^2 sigma^2) * (x - tau mu),

so Euler integration with T steps (GR00T convention, tau from 0 to 1) yields a real velocity
trace whose geometry depends on sigma_k. SA needs attention maps: we compute a single
self-attention layer with identity projections over the H action tokens at the 3rd step.

    .venv/bin/python examples/chunked_selectors.py --episodes 5 --seed 0
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import geoaac_gym
from geoaac_gym import ChunkPrediction

SELECTORS = (
    "fixed-2",
    "fixed-4",
    "fixed-8",
    "fixed-16",
    "geoaac",
    "geoaac-uncorrected",
    "ms",
    "sa",
)
H, T, N = 16, 8, 20  # chunk size, denoising steps, MS samples


def reaching_torque(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """A joint-space PD controller to the inverse-kinematics solution for Reacher's target."""
    (x, y), l1, l2 = qpos[2:4], 0.1, 0.11
    elbow = np.arccos(np.clip((x * x + y * y - l1 * l1 - l2 * l2) / (2 * l1 * l2), -1.0, 1.0))
    shoulder = np.arctan2(y, x) - np.arctan2(l2 * np.sin(elbow), l1 + l2 * np.cos(elbow))
    error = (np.array([shoulder, elbow]) - qpos[:2] + np.pi) % (2 * np.pi) - np.pi
    return np.clip(0.5 * error - 0.1 * qvel[:2], -1.0, 1.0)


def expert_chunk(env: gym.Env) -> np.ndarray:
    """The controller's next H actions, by rolling it out on a copy of the simulator state."""
    import mujoco

    sim = env.unwrapped
    data = mujoco.MjData(sim.model)
    data.qpos[:], data.qvel[:] = sim.data.qpos, sim.data.qvel
    chunk = np.empty((H, 2))
    for k in range(H):
        chunk[k] = data.ctrl[:] = reaching_torque(data.qpos, data.qvel)
        mujoco.mj_step(sim.model, data, nstep=sim.frame_skip)
    return chunk


def gaussian_flow(
    mu: np.ndarray, rng: np.random.Generator, num_samples: int, record_attention: bool
) -> dict:
    """One generation of the analytic flow around the chunk ``mu`` (H, D)."""
    sigma = (0.02 + 0.3 * (np.arange(H) / (H - 1)) ** 2)[:, None]  # grows along the chunk
    x = rng.standard_normal((num_samples, *mu.shape))  # noise at tau = 0
    velocities, attention = [], None
    for t in range(T):
        tau = t / T
        gain = (tau * sigma**2 - (1.0 - tau)) / ((1.0 - tau) ** 2 + tau**2 * sigma**2)
        v = mu + gain * (x - tau * mu)
        velocities.append(v[0])
        if record_attention and t == 2:  # the 3rd evaluation, SA's default step
            tokens = x[0]
            logits = -((tokens[:, None, :] - tokens[None, :, :]) ** 2).sum(-1) / 0.5
            attention = np.exp(logits - logits.max(axis=1, keepdims=True))
            attention /= attention.sum(axis=1, keepdims=True)
        x = x + v / T
    pred = {"actions": x[0], "velocities": np.stack(velocities)}
    if num_samples > 1:
        pred["samples"] = x
    if attention is not None:
        pred["attention"] = attention
    return pred


def run(selector: str, episodes: int, seed: int) -> dict:
    env = geoaac_gym.make("Reacher-v5", selector=selector, chunk_size=H, denoising_steps=T)
    needs = env.action_space.keys()
    returns, decisions, horizons, final_dist = [], [], [], []
    start = time.perf_counter()
    steps = 0
    for episode in range(episodes):
        rng = np.random.default_rng([seed, episode])
        obs, _ = env.reset(seed=seed + episode)
        done, total, count = False, 0.0, 0
        while not done:
            pred = gaussian_flow(
                expert_chunk(env), rng, N if "samples" in needs else 1, "attention" in needs
            )
            obs, reward, terminated, truncated, info = env.step(ChunkPrediction.from_dict(pred))
            total += reward
            count += 1
            steps += info["executed"]
            horizons.append(info["horizon"])
            done = terminated or truncated
        returns.append(total)
        decisions.append(count)
        final_dist.append(float(np.linalg.norm(obs[8:10])))
    env.close()
    return {
        "selector": selector,
        "return": float(np.mean(returns)),
        "return_std": float(np.std(returns)),
        "final_dist": float(np.mean(final_dist)),
        "decisions": float(np.mean(decisions)),
        "horizon": float(np.mean(horizons)),
        "steps_per_s": steps / (time.perf_counter() - start),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--selectors", nargs="+", default=list(SELECTORS))
    args = parser.parse_args()
    gym.logger.min_level = 40  # silence MuJoCo's float32/64 obs warnings in this demo
    print(f"Reacher-v5, H={H}, T={T}, N={N} (MS), {args.episodes} episodes from seed {args.seed}")
    print(
        f"{'selector':<20}{'return':>16}{'final dist':>12}{'inferences':>12}{'mean h':>8}{'steps/s':>10}"
    )
    for name in args.selectors:
        r = run(name, args.episodes, args.seed)
        print(
            f"{r['selector']:<20}{r['return']:>9.2f} ± {r['return_std']:<4.2f}{r['final_dist']:>12.3f}"
            f"{r['decisions']:>12.1f}{r['horizon']:>8.1f}{r['steps_per_s']:>10.0f}"
        )


if __name__ == "__main__":
    main()
