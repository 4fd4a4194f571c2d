"""Turn a flow policy's own Euler loop into a ChunkPrediction, and let GeoAAC pick the horizon.

The policy is analytic, so nothing is downloaded: its data are Gaussian chunks of H delta
actions a_k ~ N(mu_k, sigma_k^2 I) heading towards a goal: the first half of the chunk is
certain, then sigma_k grows. With x_s = (1 - s) x0 + s a (s = 0 noise, s = 1 data) the optimal rectified-flow
velocity is E[a - x0 | x_s] = mu + (s sigma^2 - (1 - s)) / ((1 - s)^2 + s^2 sigma^2) (x - s mu).
ToyFlowPolicy is written like LeRobot's pi0/SmolVLA: time tau = 1 - s runs from 1 (noise) to 0,
x <- x + dt v with dt = -1/T, and the velocity E[x0 - a | x] comes from ``denoise_step``.

    .venv/bin/python examples/adapt_flow_policy.py
"""

from __future__ import annotations

import numpy as np

from geoaac_gym import ActionLayout
from geoaac_gym.policies.adapters import record_velocities, reintegrate, trace_euler
from geoaac_gym.selectors import GeoAAC

H, D, T = 16, 3, 10


def gaussian_velocity(x: np.ndarray, s: float, mu: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """E[a - x0 | x_s] for a ~ N(mu, sigma^2), x0 ~ N(0, 1), s from 0 (noise) to 1 (data)."""
    var = sigma**2
    return mu + (s * var - (1 - s)) / ((1 - s) ** 2 + s**2 * var) * (x - s * mu)


class ToyFlowPolicy:
    """A LeRobot-style flow-matching policy with a closed-form velocity."""

    def __init__(self, num_steps: int = T) -> None:
        self.num_steps = num_steps
        # Far-future actions are less certain: GeoAAC should cut where the geometry grows.
        self.sigma = np.r_[np.full(H // 2, 0.05), np.linspace(0.05, 1.0, H // 2)][:, None]

    def chunk_mean(self, state: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.tile(0.1 * (goal - state) / np.linalg.norm(goal - state), (H, 1))

    def denoise_step(self, state, x_t, timestep):  # LeRobot's name and argument names
        mu = self.chunk_mean(*state)
        return -gaussian_velocity(x_t, 1.0 - timestep, mu, self.sigma)  # tau = 1 - s: v flips

    def sample_actions(self, state, noise):
        dt = -1.0 / self.num_steps
        x_t = noise
        for step in range(self.num_steps):  # LeRobot's euler_integrate, line by line
            time = 1.0 + step * dt
            v_t = self.denoise_step(state=state, x_t=x_t, timestep=time)
            x_t = x_t + dt * v_t
        return x_t


def main() -> None:
    rng = np.random.default_rng(0)
    policy, state = ToyFlowPolicy(), (np.zeros(D), np.array([1.0, 0.5, 0.2]))
    noise = rng.standard_normal((H, D))
    layout, selector = ActionLayout(translation=(0, 1, 2), gripper=None), GeoAAC()

    # 1. The policy owns the loop: patch denoise_step for one generation.
    with record_velocities(policy, "denoise_step") as rec:
        chunk = policy.sample_actions(state, noise)
    pred = rec.prediction(actions=chunk)
    error = np.abs(reintegrate(pred) - pred.actions).max()
    d = selector.select(pred, layout)
    print(
        f"recorded: T={pred.denoising_steps}, times {pred.times[0]:g}..{pred.times[-1]:g}, "
        f"fidelity |reintegrate - actions| = {error:.1e}"
    )
    print(
        f"  GeoAAC horizon {d.horizon} (k50={d.diagnostics['k50']}, "
        f"k_motion={d.diagnostics['k_motion']}, motion={d.diagnostics['motion']:.2f})"
    )

    # 2. We own the velocity: trace_euler integrates it, here in GR00T's convention (0 -> 1).
    mu = policy.chunk_mean(*state)
    traced = trace_euler(lambda x, s: gaussian_velocity(x, s, mu, policy.sigma), noise, T)
    d2 = selector.select(traced, layout)
    print(
        f"trace_euler (gr00t): horizon {d2.horizon}, same chunk as the policy's: "
        f"{np.allclose(traced.actions, chunk)}"
    )


if __name__ == "__main__":
    main()
