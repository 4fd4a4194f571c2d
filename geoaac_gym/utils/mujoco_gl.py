"""The MuJoCo rendering backend default, set where MuJoCo is first imported.

MuJoCo reads ``MUJOCO_GL`` once, when it is imported; without a display only ``egl`` (or
``osmesa``) renders. The code that builds MuJoCo envs calls :func:`default_mujoco_gl` just
before, so headless rendering works and a value the user set is kept.
"""

from __future__ import annotations

import os

__all__ = ["default_mujoco_gl"]


def default_mujoco_gl(backend: str = "egl") -> str:
    """Set ``MUJOCO_GL`` to ``backend`` when it is unset; returns the value in effect."""
    return os.environ.setdefault("MUJOCO_GL", backend)
