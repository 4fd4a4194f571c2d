"""The pairing contract: which seeds an episode uses, whoever runs it and in whatever order.

Episode ``i`` of a run seeded ``s`` is reset with :func:`episode_seed` ``(s, i)`` and draws its
policy noise from :func:`policy_rng` of that reset seed. Every method evaluated with the same
run seed therefore meets the same initial states and the same noise — the episodes are
*paired*, which is what the paired tests of the reports rely on — and any worker (another
process, another machine) computes the same seeds for the same episode.

>>> episode_seed(0, 3) == episode_seed(0, 3) != episode_seed(1, 3)
True
>>> float(policy_rng(7).standard_normal()) == float(policy_rng(7).standard_normal())
True
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geoaac_gym.utils.validation import check_int

__all__ = ["as_generator", "decision_rng", "episode_seed", "policy_rng", "row_generators"]

# Mixed into the policy-noise stream so that it never coincides with the env's reset stream.
POLICY_NOISE_TAG = 0x5EED


def episode_seed(run_seed: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of a run seeded ``run_seed``.

    Derived with NumPy's ``SeedSequence`` so that seeds of different runs do not overlap.
    """
    run_seed = check_int(run_seed, "run_seed")
    episode = check_int(episode, "episode")
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(1)[0])


def policy_rng(reset_seed: int) -> np.random.Generator:
    """The policy-noise generator of the episode reset with ``reset_seed``."""
    return np.random.default_rng(np.random.SeedSequence([int(reset_seed), POLICY_NOISE_TAG]))


def decision_rng(reset_seed: int, decision: int) -> np.random.Generator:
    """The generator of a strategy's own draws at decision ``decision`` of the episode reset
    with ``reset_seed`` (a null control's horizon): paired across methods, apart from the
    policy noise.

    >>> float(decision_rng(0, 1).random()) == float(decision_rng(0, 1).random())
    True
    """
    sequence = np.random.SeedSequence([int(reset_seed), int(decision), POLICY_NOISE_TAG])
    return np.random.default_rng(sequence)


def as_generator(rng: Any, name: str) -> np.random.Generator:
    """``rng`` if it is a ``numpy.random.Generator``, a new one if it is a seed >= 0; a
    ``ValueError`` naming ``name`` otherwise (the ``rng=`` / ``seed=`` of the policies)."""
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise ValueError(f"{name} must be a numpy.random.Generator or a seed >= 0, got {rng!r}")


def row_generators(
    rngs: Any, batch: int, default: np.random.Generator
) -> list[np.random.Generator]:
    """The noise generator of each of ``batch`` rows of ``predict_batch(..., rngs=...)``: one
    per row (generators or seeds), or ``default`` for every row when ``rngs`` is None.

    >>> [int(g.integers(10)) for g in row_generators([1, 2], 2, np.random.default_rng(0))]
    [4, 8]
    """
    if rngs is None:
        return [default] * batch
    if isinstance(rngs, (np.random.Generator, int)) or len(rngs) != batch:
        raise ValueError(
            f"rngs must be a sequence of {batch} generators (one per observation), got {rngs!r}"
        )
    return [as_generator(g, f"rngs[{i}]") for i, g in enumerate(rngs)]
