"""How the harness starts worker processes: the one choice of a start method
(:func:`start_method`), for the process pool and SB3's ``SubprocVecEnv``.
"""

from __future__ import annotations

import multiprocessing

__all__ = ["start_method"]


def start_method() -> str:
    """How worker processes start: ``"forkserver"`` where the platform has it, else
    ``"spawn"``; never a fork of this process.

    >>> start_method() in ("forkserver", "spawn")
    True
    """
    # This process may hold torch's threads and MuJoCo's EGL context, and a fork of them can
    # hang; the forkserver forks each worker from a clean server process.
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
