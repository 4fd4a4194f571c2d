"""Normalisation of observations and actions (LeRobot's processing split).

The statistics are fitted on the training demonstrations and live with the model, as
buffers of :class:`~geoaac_gym.policies.modeling_flow.FlowActionHead`, so that a checkpoint
carries them. Both sides use mean/standard deviation: ``x_norm = (x - mean) / std``.
Dimensions that never vary in the data (MetaWorld pads its observation with zeros for the
second object in one-object tasks) get ``std = 1`` rather than a division by ~0.

>>> import numpy as np
>>> stats = fit_normalization(np.array([[0.0, 5.0], [2.0, 5.0]]), np.array([[[1.0]], [[3.0]]]))
>>> stats["obs_mean"].tolist(), stats["obs_std"].tolist()
([1.0, 5.0], [1.0, 1.0])
>>> stats["action_mean"].tolist(), stats["action_std"].tolist()
([2.0], [1.0])
"""

from __future__ import annotations

import numpy as np

__all__ = ["MIN_STD", "fit_normalization"]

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
