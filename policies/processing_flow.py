"""Normalisation of observations and actions (LeRobot's processing split).

The statistics are fitted on the training demonstrations and live with the model, as
buffers of :class:`~geoaac_gym.policies.flow_network.FlowActionHead`, so that a checkpoint
carries them. Both sides use mean/standard deviation: ``x_norm = (x - mean) / std``.
Dimensions that never vary in the data (MetaWorld pads its observation with zeros for the
second object in one-object tasks) get ``std = 1`` rather than a division by ~0.

A multi-task policy over tasks of different observation sizes (FetchReach's 13 entries,
FetchPush's 28) zero-pads the shorter observations at the end to its ``obs_dim``, the
largest (:func:`pad_observations`; ``FlowPolicyConfig.pad_obs``), in training and in
inference alike.

>>> import numpy as np
>>> stats = fit_normalization(np.array([[0.0, 5.0], [2.0, 5.0]]), np.array([[[1.0]], [[3.0]]]))
>>> stats["obs_mean"].tolist(), stats["obs_std"].tolist()
([1.0, 5.0], [1.0, 1.0])
>>> stats["action_mean"].tolist(), stats["action_std"].tolist()
([2.0], [1.0])
>>> pad_observations(np.array([[1.0, 2.0]]), 4).tolist()
[[1.0, 2.0, 0.0, 0.0]]
"""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_STD", "fit_normalization", "pad_observations"]

#: Below this standard deviation a dimension counts as constant and is left unscaled.
MIN_STD = 1e-6


def _mean_std(values: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    flat = values.reshape(-1, values.shape[-1]).astype(np.float64)
    if mask is not None:
        flat = flat[mask.reshape(-1)]
    mean = flat.mean(axis=0)
    std = flat.std(axis=0)
    std = np.where(std < MIN_STD, 1.0, std)
    return mean.astype(np.float32), std.astype(np.float32)


def fit_normalization(
    observations: np.ndarray, action_chunks: np.ndarray, valid: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Mean/std statistics of observations (M, obs_dim) and action chunks (M, H, D).

    ``valid`` (M, H) marks the real (not padded) actions of each chunk; padded ones are left
    out of the action statistics.
    """
    obs = np.asarray(observations)
    chunks = np.asarray(action_chunks)
    if obs.ndim != 2 or chunks.ndim != 3 or len(obs) != len(chunks) or len(obs) == 0:
        raise ValueError(
            "fit_normalization needs observations (M, obs_dim) and action_chunks (M, H, D) "
            f"with the same M >= 1, got {obs.shape} and {chunks.shape}"
        )
    obs_mean, obs_std = _mean_std(obs)
    action_mean, action_std = _mean_std(chunks, valid)
    return {
        "obs_mean": obs_mean,
        "obs_std": obs_std,
        "action_mean": action_mean,
        "action_std": action_std,
    }


def pad_observations(observations: np.ndarray, obs_dim: int) -> np.ndarray:
    """``observations`` (..., n) zero-padded at the end to (..., obs_dim); n == obs_dim: as is.

    Raises ``ValueError`` naming both sizes when n > obs_dim: an observation is never cut.
    """
    obs = np.asarray(observations)
    width = obs.shape[-1] if obs.ndim else 0
    if obs.ndim == 0 or width > obs_dim:
        raise ValueError(
            f"an observation of {width} entries does not fit this policy's obs_dim {obs_dim}: "
            "shorter observations are zero-padded, longer ones are not cut"
        )
    if width == obs_dim:
        return obs
    pad = np.zeros((*obs.shape[:-1], obs_dim - width), dtype=obs.dtype)
    return np.concatenate([obs, pad], axis=-1)
