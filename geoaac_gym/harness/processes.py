"""How the harness starts worker processes: the one choice of a start method.

The process pool of :mod:`geoaac_gym.harness.backends` and SB3's ``SubprocVecEnv`` of
:mod:`geoaac_gym.harness.train_horizon` start their workers with :func:`start_method`.
"""

from __future__ import annotations

import multiprocessing

__all__ = ["start_method"]


def start_method() -> str:
    """How worker processes start (a process pool, a vector env's workers):
    ``"forkserver"`` where the platform has it, else ``"spawn"``; never a fork of this
    process, which may hold torch's threads and MuJoCo's EGL context (a fork of them can
    hang); the forkserver forks each worker from a clean server process.

    >>> start_method() in ("forkserver", "spawn")
    True
    """
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
