"""``temporal-ensemble`` against LeRobot's own ``ACTTemporalEnsembler`` (needs ``lerobot``).

Random chunk streams over several coefficients (0 and negative ones included), chunk sizes,
action dims and episodes with resets: the strategy's executed action at every step equals the
ensembler's ``update`` on the same chunk. LeRobot's weights are float32 (``torch.exp`` of the
default dtype): with them the two agree to float32 precision; with its weights in float64,
to float64 precision, which shows the recursion itself is the same.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("lerobot")
torch = pytest.importorskip("torch")
modeling_act = pytest.importorskip("lerobot.policies.act.modeling_act")

import geoaac_gym  # noqa: E402
from geoaac_gym import ActionLayout, ChunkPrediction  # noqa: E402
from geoaac_gym.selectors import make_selector  # noqa: E402

COEFFS = [0.01, 0.0, -0.01, -0.3, 0.5, math.log(2)]
SHAPES = [(1, 1), (3, 2), (8, 4), (16, 7), (100, 3)]  # (chunk size, action dim)


def ensembler(coeff: float, size: int, float64: bool):
    """LeRobot's ensembler; with ``float64`` its weights cast to double."""
    reference = modeling_act.ACTTemporalEnsembler(coeff, size)
    if float64:
        weights = torch.exp(-coeff * torch.arange(size, dtype=torch.float64))
        reference.ensemble_weights = weights
        reference.ensemble_weights_cumsum = torch.cumsum(weights, dim=0)
    return reference


def compare(coeff: float, size: int, dim: int, float64: bool, seed: int) -> None:
    """Three episodes of random lengths (shorter and longer than the chunk), reset between."""
    rng = np.random.default_rng(seed)
    ours = make_selector("temporal-ensemble", coeff=coeff)
    reference = ensembler(coeff, size, float64)
    layout = ActionLayout(translation=tuple(range(min(dim, 3))))
    tolerance = {"rtol": 1e-12, "atol": 1e-12} if float64 else {"rtol": 1e-5, "atol": 1e-5}
    for length in (rng.integers(1, size + 1), 2 * size + 5, rng.integers(1, 3 * size + 2)):
        ours.reset(seed=int(length))
        reference.reset()
        for _ in range(int(length)):
            chunk = rng.normal(0.0, 2.0, (size, dim))
            decision = ours.select(ChunkPrediction(chunk), layout)
            expected = reference.update(torch.from_numpy(chunk[None].copy()))[0].numpy()
            assert decision.horizon == 1 and decision.actions.shape == (1, dim)
            np.testing.assert_allclose(decision.actions[0], expected, **tolerance)


@pytest.mark.parametrize("coeff", COEFFS)
@pytest.mark.parametrize(("size", "dim"), SHAPES)
def test_matches_lerobot_as_shipped(coeff, size, dim):
    compare(coeff, size, dim, float64=False, seed=size * 10 + dim)


@pytest.mark.parametrize("coeff", COEFFS)
@pytest.mark.parametrize(("size", "dim"), SHAPES)
def test_matches_lerobot_in_float64(coeff, size, dim):
    compare(coeff, size, dim, float64=True, seed=size * 10 + dim + 1)


def test_matches_lerobot_on_an_env():
    """Through the wrapper on Reacher: the executed action of every decision is LeRobot's."""
    env = geoaac_gym.make("mujoco/Reacher-v5", selector="temporal-ensemble", chunk_size=8)
    reference = ensembler(0.01, 8, float64=True)
    rng = np.random.default_rng(3)
    for episode in range(2):
        env.reset(seed=episode)
        reference.reset()
        for _ in range(30 if episode == 0 else 12):
            chunk = rng.uniform(-1.0, 1.0, (8, 2))
            *_, info = env.step({"actions": chunk})
            expected = reference.update(torch.from_numpy(chunk[None].copy()))[0].numpy()
            assert info["executed"] == 1
            np.testing.assert_allclose(info["executed_chunk"][0], expected, rtol=1e-12, atol=1e-12)
