"""The files of a horizon rule's training run (:mod:`geoaac_gym.harness.train_horizon`): the
NumPy export of the PPO actor (:func:`export_policy`, checked against SB3), and SB3's
resumable checkpoints (:func:`save_checkpoint`, :func:`latest_checkpoint`; pickles: never
commit them).
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from geoaac_gym.selectors.learned import ACTIVATIONS, feature_size, load_export, save_export
from geoaac_gym.utils.io_utils import atomic_write_bytes, write_json

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from torch import nn

__all__ = [
    "CHECKPOINT_DIR",
    "KEEP_CHECKPOINTS",
    "export_policy",
    "latest_checkpoint",
    "policy_layers",
    "save_checkpoint",
]

#: Where SB3's checkpoints (pickles) go, inside the run directory.
CHECKPOINT_DIR = "checkpoints"
#: Checkpoints kept in ``OUT/checkpoints`` (the newest; older ones are deleted).
KEEP_CHECKPOINTS = 2
_CHECKPOINT = re.compile(r"ppo_(\d+)\.zip")


# --- the export -----------------------------------------------------------------------------


def policy_layers(model: PPO) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """The actor of an SB3 PPO ``MlpPolicy`` as float32 (W, b) layers and its activation:
    ``mlp_extractor.policy_net`` (Linear + activation) then ``action_net`` (the logits)."""
    import torch.nn as nn

    policy = model.policy
    if type(policy.features_extractor).__name__ != "FlattenExtractor":
        raise TypeError("only the MlpPolicy with a FlattenExtractor (Box observations) is exported")
    activation = policy.activation_fn.__name__.lower()
    if activation not in ACTIVATIONS:
        raise TypeError(
            f"activation {policy.activation_fn.__name__} is not one of {sorted(ACTIVATIONS)}"
        )
    linears = []
    for module in policy.mlp_extractor.policy_net:
        if isinstance(module, nn.Linear):
            linears.append(module)
        elif type(module) is not policy.activation_fn:
            raise TypeError(
                f"unexpected layer {module!r} (only Linear + {activation} are exported)"
            )
    linears.append(cast("nn.Linear", policy.action_net))  # the logits: Linear for Discrete(H)

    def arrays(linear: nn.Linear) -> tuple[np.ndarray, np.ndarray]:
        weight = linear.weight.detach().cpu().numpy().astype(np.float32)
        return weight, linear.bias.detach().cpu().numpy().astype(np.float32)

    return [arrays(linear) for linear in linears], activation


def export_policy(
    model: PPO,
    out: Path,
    *,
    chunk_size: int,
    geometry_features: bool,
    max_episode_steps: int | None,
    training: dict[str, Any],
    check_obs: np.ndarray | None = None,
) -> dict[str, Any]:
    """Write the export of ``model`` to ``out`` after checking, on ``check_obs`` (and 256
    uniform feature vectors), that its NumPy decisions are SB3's deterministic ``predict``
    wherever the top two logits are not within 1e-5; returns the check's numbers."""
    layers, activation = policy_layers(model)
    rng = np.random.default_rng(0)
    size = feature_size(chunk_size)
    obs = rng.random((256, size), dtype=np.float32)
    if check_obs is not None and len(check_obs):
        obs = np.concatenate([np.asarray(check_obs, dtype=np.float32).reshape(-1, size), obs])
    from geoaac_gym.selectors.learned import mlp_logits

    logits = mlp_logits(layers, activation, obs)
    ours = np.argmax(logits, axis=1)
    sb3, _ = model.predict(obs, deterministic=True)
    ranked = np.sort(logits, axis=1)
    clear = ranked[:, -1] - ranked[:, -2] > 1e-5
    disagree = int(np.sum((ours != np.asarray(sb3)) & clear))
    if disagree:
        raise RuntimeError(f"the NumPy export disagrees with SB3's predict on {disagree} inputs")
    check = {"observations": int(len(obs)), "agree": int(np.sum(ours == np.asarray(sb3)))}
    save_export(
        out,
        layers,
        chunk_size=chunk_size,
        geometry_features=geometry_features,
        activation=activation,
        max_episode_steps=max_episode_steps,
        training={**training, "numpy_vs_sb3": check},
    )
    load_export(out)  # what the selector will read
    return check


# --- checkpoints ------------------------------------------------------------------------------


def latest_checkpoint(out: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """The newest checkpoint of run directory ``out`` that has both its files: (the SB3 zip,
    its state), or ``None``."""
    folder = Path(out) / CHECKPOINT_DIR
    found = []
    for path in folder.glob("ppo_*.zip") if folder.is_dir() else ():
        match = _CHECKPOINT.fullmatch(path.name)
        if match and path.with_suffix(".json").is_file():
            found.append((int(match.group(1)), path))
    if not found:
        return None
    path = max(found)[1]
    return path, json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))


def save_checkpoint(model: PPO, out: Path, state: dict[str, Any]) -> Path:
    """``ppo_<timesteps>.zip`` then its ``.json``; then the older ones beyond the newest
    :data:`KEEP_CHECKPOINTS` are deleted."""
    folder = out / CHECKPOINT_DIR
    folder.mkdir(parents=True, exist_ok=True)
    zip_path = folder / f"ppo_{model.num_timesteps}.zip"
    buffer = io.BytesIO()
    model.save(buffer)
    atomic_write_bytes(zip_path, buffer.getvalue())
    write_json(zip_path.with_suffix(".json"), state)  # last: a zip without it is not a checkpoint
    steps = sorted(
        int(m.group(1)) for p in folder.glob("ppo_*.zip") if (m := _CHECKPOINT.fullmatch(p.name))
    )
    for old in steps[:-KEEP_CHECKPOINTS]:  # the json first: a zip alone is no checkpoint
        (folder / f"ppo_{old}.json").unlink(missing_ok=True)
        (folder / f"ppo_{old}.zip").unlink(missing_ok=True)
    return zip_path
