"""geoaac-gym: the action horizon of flow-matching chunk policies as Gymnasium execution semantics.

>>> import numpy as np, geoaac_gym
>>> pred = geoaac_gym.ChunkPrediction(np.zeros((16, 4)), velocities=np.ones((8, 16, 4)))
>>> geoaac_gym.make_selector("geoaac").select(pred).horizon
16

Importing the package registers ``geoaac_gym/Chunked-v0`` and the task ids of
:mod:`geoaac_gym.envs` with Gymnasium. It imports NumPy
and Gymnasium only: torch and MuJoCo are imported by the code that needs them.
"""

from __future__ import annotations

from geoaac_gym.make import CHUNKED_ENV_ID, make, register
from geoaac_gym.selectors import make_selector
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.wrappers import ChunkedExecutionWrapper

__version__ = "0.1.0"

__all__ = [
    "CHUNKED_ENV_ID",
    "ActionLayout",
    "ChunkBatch",
    "ChunkPrediction",
    "ChunkedExecutionWrapper",
    "Decision",
    "__version__",
    "make",
    "make_selector",
]

register()

# Registers the task ids (metaworld/..., robotics/..., mujoco/...): cheap, imports neither
# MetaWorld nor MuJoCo, which load when a task is made.
import geoaac_gym.envs  # noqa: E402, F401
