"""How many cores a sweep uses when its command does not say: the backend and workers of a
``--backend`` / ``--workers`` left out (:func:`resolve_backend`).

By default a command's sweep runs on a process pool of one worker per core this process may
run on, and in this process where that is one core; every backend gives the same records
(:mod:`geoaac_gym.harness.backends`). ``GEOAAC_GYM_WORKERS=N`` sets the default count
(``1``: in this process, the cheap start the test suite uses).
"""

from __future__ import annotations

import os

__all__ = ["WORKERS_VARIABLE", "default_workers", "resolve_backend", "usable_cores"]

#: The environment variable that sets :func:`default_workers`.
WORKERS_VARIABLE = "GEOAAC_GYM_WORKERS"


def usable_cores() -> int:
    """The CPU cores this process may run on: its affinity where the platform has one (the
    limit of a container or of ``taskset``), else ``os.cpu_count()``.

    >>> usable_cores() >= 1
    True
    """
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def default_workers() -> int:
    """The workers of a sweep whose command does not say: ``GEOAAC_GYM_WORKERS`` if set, else
    :func:`usable_cores`.

    Raises:
        ValueError: ``GEOAAC_GYM_WORKERS`` is set to something other than an integer >= 1.
    """
    value = os.environ.get(WORKERS_VARIABLE, "").strip()
    if not value:
        return usable_cores()
    if not value.isdigit() or int(value) < 1:
        raise ValueError(f"{WORKERS_VARIABLE} must be an integer >= 1, got {value!r}")
    return int(value)


def resolve_backend(backend: str | None, workers: int | None) -> tuple[str, int]:
    """The backend and workers a sweep runs with, ``None`` standing for an option left out.

    Without a backend: ``"process"`` with ``workers`` (else :func:`default_workers`) when that
    is more than one, else ``"inprocess"``. Without ``workers``: :func:`default_workers` for
    ``"process"``, 1 for ``"inprocess"`` and ``"ray"``.

    >>> resolve_backend(None, 3), resolve_backend(None, 1)
    (('process', 3), ('inprocess', 1))
    >>> resolve_backend("inprocess", None), resolve_backend("ray", None)
    (('inprocess', 1), ('ray', 1))
    """
    if backend is None:
        count = default_workers() if workers is None else workers
        return ("process", count) if count > 1 else ("inprocess", 1)
    if workers is None:
        workers = default_workers() if backend == "process" else 1
    return backend, workers
