"""The policy protocol every evaluation uses: :class:`ChunkPolicy` and :func:`check_policy`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from geoaac_gym.types import ChunkBatch, ChunkPrediction

__all__ = ["POLICY_MEMBERS", "ChunkPolicy", "check_policy"]

#: What the harness reads of a policy besides its predictions.
POLICY_MEMBERS = ("chunk_size", "action_dim", "tasks", "denoising_steps", "predict_batch")


@runtime_checkable
class ChunkPolicy(Protocol):
    """What :func:`geoaac_gym.harness.evaluation.evaluate` needs of a policy.

    A chunk policy maps an observation to a :class:`~geoaac_gym.ChunkPrediction` (the chunk
    and, as the selectors need them, the velocity trace, samples and attention) and a batch
    of observations to a :class:`~geoaac_gym.ChunkBatch` in one pass.
    :class:`~geoaac_gym.policies.FlowMatchingPolicy` implements it; so can a user's policy,
    e.g. with :mod:`geoaac_gym.policies.adapters`. ``isinstance(obj, ChunkPolicy)`` checks
    that the members exist, not their signatures.

    * ``predict(obs, ...)``: with ``num_samples=N > 1`` the N chunks are ``samples``
      (N, H, D) and ``actions`` is sample 0; ``record_attention`` asks for the (H, H) action
      self-attention at ``attention_step`` (1-indexed); ``rng`` is a generator (or seed)
      for the noise.
    * ``predict_batch(obs (B, ...), ..., rngs=None)``: row b as
      ``predict(obs[b], rng=rngs[b])`` would give it.
    * ``reset(seed=None)``: start an episode; a seed reseeds the policy's own generator.
    * ``chunk_size`` (H) and ``action_dim`` (D) of its chunks; ``tasks``, the task names a
      multi-task policy takes (``()`` for a single-task one); ``denoising_steps``, T of
      ``pred.velocities`` (what the wrapper's ``denoising_steps`` must match), or ``None``
      for a policy that records no velocity trace.

    Optional: ``make_kwargs``, extra :func:`geoaac_gym.make` arguments its observations
    need (``{"cameras": ("corner2",), "image_size": (224, 224)}``; not those the evaluation
    decides, such as ``chunk_size``); and ``prefixes`` of ``predict_batch`` (``prefix`` of
    ``predict``), one :class:`~geoaac_gym.types.ActionPrefix` or ``None`` per row, towards
    which the generation is guided (real-time chunking, :mod:`geoaac_gym.guidance`), which
    the ``@rtc-<d>`` regime needs.
    """

    @property
    def chunk_size(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def tasks(self) -> tuple[str, ...]: ...

    @property
    def denoising_steps(self) -> int | None: ...

    def predict(
        self,
        obs: Any,
        *,
        task: str | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = 3,
        rng: np.random.Generator | int | None = None,
    ) -> ChunkPrediction: ...

    def predict_batch(
        self,
        obs: Any,
        *,
        tasks: str | Sequence[str | None] | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = 3,
        rngs: Sequence[np.random.Generator | int] | None = None,
    ) -> ChunkBatch: ...

    def reset(self, seed: int | None = None) -> None: ...


def check_policy(policy: Any) -> None:
    """Raise a ``ValueError`` naming what ``policy`` lacks of the protocol the harness reads.

    >>> class Minimal:
    ...     chunk_size, action_dim = 16, 4
    ...     def predict_batch(self, obs, **kwargs): ...
    >>> check_policy(Minimal())
    Traceback (most recent call last):
    ...
    ValueError: policy Minimal lacks tasks, denoising_steps of the ChunkPolicy protocol (geoaac_gym.policies.ChunkPolicy): declare tasks = () for a single-task policy and denoising_steps = T of its velocity trace (None if it records none)
    """
    missing = [name for name in POLICY_MEMBERS if not hasattr(policy, name)]
    if missing:
        raise ValueError(
            f"policy {type(policy).__name__} lacks {', '.join(missing)} of the ChunkPolicy "
            "protocol (geoaac_gym.policies.ChunkPolicy): declare tasks = () for a single-task "
            "policy and denoising_steps = T of its velocity trace (None if it records none)"
        )
    steps = policy.denoising_steps
    if steps is not None and (
        isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1
    ):
        raise ValueError(f"policy.denoising_steps must be an integer >= 1 or None, got {steps!r}")
    if isinstance(policy.tasks, str) or not all(isinstance(t, str) for t in policy.tasks):
        raise ValueError(f"policy.tasks must be a tuple of task names, got {policy.tasks!r}")
