"""geoaac-gym: the action horizon of flow-matching chunk policies as Gymnasium execution semantics.

>>> import numpy as np, geoaac_gym
>>> pred = geoaac_gym.ChunkPrediction(np.zeros((16, 4)), velocities=np.ones((8, 16, 4)))
>>> geoaac_gym.make_selector("geoaac").select(pred).horizon
16

Importing the package registers ``geoaac_gym/Chunked-v0`` and the task ids of
:mod:`geoaac_gym.tasks` (``metaworld/push-v3``, ...) with Gymnasium, by string entry points.
It imports NumPy and Gymnasium only: MuJoCo, MetaWorld and torch are imported by the code
that needs them, when it runs.

Layers (imports flow one way): the core (this package's top-level modules, ``selectors``,
``utils``) <- :mod:`geoaac_gym.envs`, :mod:`geoaac_gym.policies` <- :mod:`geoaac_gym.harness`
<- :mod:`geoaac_gym.cli`.
"""

from __future__ import annotations

from geoaac_gym.make import CHUNKED_ENV_ID, make, register
from geoaac_gym.selectors import make_selector
from geoaac_gym.snapshot import restore, snapshot
from geoaac_gym.tasks import register_tasks
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.wrappers import ChunkedExecutionWrapper

__version__ = "0.6.0"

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
    "restore",
    "snapshot",
]

register()
register_tasks()
