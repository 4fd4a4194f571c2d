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

import numpy as np

from geoaac_gym.utils.validation import check_int

__all__ = ["episode_seed", "policy_rng"]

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
