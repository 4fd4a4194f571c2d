"""What a LeRobot policy's config, processors and saved directory say, for
:class:`~geoaac_gym.policies.lerobot_adapter.LeRobotPolicy`: its observation features and
cameras, its action dims, T, the action un-normalisation and the tokenizer overrides of a
self-contained directory. LeRobot is imported only by :func:`action_affine`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.policies.normalization import normalization_affine

__all__ = [
    "EMPTY_CAMERA",
    "IMAGE_PREFIX",
    "STEP_FIELDS",
    "action_affine",
    "camera_mapping",
    "config_action_dim",
    "config_denoising_steps",
    "input_features",
    "local_tokenizers",
    "preprocessor_has_step",
]

#: The prefix of LeRobot's image features; the rest of the key is the camera's name.
IMAGE_PREFIX = "observation.images."
#: pi0/pi05's placeholder cameras (``empty_cameras``): never in an observation.
EMPTY_CAMERA = "empty_camera_"
#: The config fields that hold T, by policy (pi0/pi05, SmolVLA, EO1).
STEP_FIELDS = ("num_inference_steps", "num_steps", "num_denoise_steps")


def input_features(config: Any) -> dict[str, tuple[int, ...]]:
    """The observation features an observation must give: name -> shape (without pi0's
    placeholder cameras)."""
    features = {
        key: tuple(feature.shape)
        for key, feature in (getattr(config, "input_features", None) or {}).items()
        if not key.startswith(IMAGE_PREFIX + EMPTY_CAMERA)
    }
    if not features:
        raise ValueError(
            f"the {getattr(config, 'type', 'LeRobot')} config has no input_features: it does not "
            "say which observations the policy needs"
        )
    return features


def camera_mapping(
    features: Mapping[str, tuple[int, ...]], camera_map: Mapping[str, str] | None
) -> dict[str, str]:
    """policy camera -> env camera, for every image feature."""
    cameras = [k[len(IMAGE_PREFIX) :] for k in features if k.startswith(IMAGE_PREFIX)]
    camera_map = dict(camera_map or {})
    unknown = sorted(set(camera_map) - set(cameras))
    if unknown:
        raise ValueError(
            f"camera_map names {unknown}, which are not among the policy's cameras {cameras}"
        )
    return {camera: camera_map.get(camera, camera) for camera in cameras}


def config_action_dim(config: Any) -> int:
    """D: the size of the config's 1-d ``action`` output feature."""
    action = (getattr(config, "output_features", None) or {}).get("action")
    if action is None or len(action.shape) != 1:
        raise ValueError(
            f"the {getattr(config, 'type', 'LeRobot')} config has no 1-d 'action' output feature"
        )
    return int(action.shape[0])


def config_denoising_steps(config: Any) -> int:
    """T: the first of :data:`STEP_FIELDS` the config sets to an integer >= 1."""
    for name in STEP_FIELDS:
        value = getattr(config, name, None)
        if isinstance(value, int) and not isinstance(value, bool) and value >= 1:
            return value
    raise ValueError(
        f"the {getattr(config, 'type', 'LeRobot')} config sets none of {', '.join(STEP_FIELDS)}: "
        "the number of Euler steps is unknown"
    )


def action_affine(postprocessor: Any, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset) of the postprocessor's action un-normalisation, in float64 from the
    float32 statistics LeRobot computes with."""
    from lerobot.configs import FeatureType
    from lerobot.processor import UnnormalizerProcessorStep

    steps = [
        s for s in getattr(postprocessor, "steps", ()) if isinstance(s, UnnormalizerProcessorStep)
    ]
    if not steps:  # nothing un-normalises: the model's space is the env's
        return np.ones(dim), np.zeros(dim)
    step = steps[0]
    mode = step.norm_map.get(FeatureType.ACTION, "IDENTITY")
    stats = {
        k: np.asarray(_array(v), dtype=np.float32)
        for k, v in (step.stats or {}).get("action", {}).items()
    }
    if not stats:  # LeRobot leaves a feature without statistics unchanged
        return np.ones(dim), np.zeros(dim)
    scale, offset = normalization_affine(mode, stats, eps=float(np.float32(step.eps)))
    return np.broadcast_to(scale, (dim,)).copy(), np.broadcast_to(offset, (dim,)).copy()


def _array(value: Any) -> Any:
    return value.detach().cpu().numpy() if hasattr(value, "detach") else value


def local_tokenizers(directory: Path) -> dict[str, dict[str, str]]:
    """Overrides that point a relative ``tokenizer_name`` at its folder inside ``directory``."""
    try:
        saved = json.loads((directory / "policy_preprocessor.json").read_text())
    except (OSError, ValueError):
        return {}
    overrides = {}
    for step in saved.get("steps", []):
        name = (step.get("config") or {}).get("tokenizer_name")
        key = step.get("registry_name") or step.get("class")
        if (
            isinstance(name, str)
            and key
            and not os.path.isabs(name)
            and (directory / name).is_dir()
        ):
            overrides[key] = {"tokenizer_name": str((directory / name).resolve())}
    return overrides


def preprocessor_has_step(directory: Path, key: str) -> bool:
    """Whether the saved preprocessor has a step ``key`` (LeRobot refuses unused overrides)."""
    try:
        saved = json.loads((directory / "policy_preprocessor.json").read_text())
    except (OSError, ValueError):
        return False
    return any(key in (s.get("registry_name"), s.get("class")) for s in saved.get("steps", []))
