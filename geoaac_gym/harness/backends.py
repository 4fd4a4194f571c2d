"""Where a sweep's work units run: this process, a pool of worker processes, or Ray workers.

A work unit (:class:`geoaac_gym.harness.sweep.WorkUnit`) is one
:func:`~geoaac_gym.harness.evaluation.evaluate` call; :func:`run_units` runs a list of them
with one of :data:`BACKENDS` and hands each finished episode's dict to ``emit``:

* ``"inprocess"``: one unit after the other with the caller's policy; ``emit`` gets each
  episode as it ends.
* ``"process"``: a spawn ``ProcessPoolExecutor`` of ``workers`` processes, each loading the
  policy once; ``emit`` gets a unit's episodes when the unit finishes.
* ``"ray"``: ``workers`` Ray actors (``ray.init(num_cpus=workers)`` unless Ray is running
  already; needs ``pip install geoaac-gym[ray]``); as ``"process"``.

Neither the backend, nor the worker, nor the block a unit ran in changes an episode's record.

**Stopping.** An error or Ctrl-C (``KeyboardInterrupt``) in the parent stops the pool at
once: the worker processes are terminated (Ray: the actors killed), running units are
abandoned, not waited for; what they had not handed back reruns on resume. Pool workers
ignore SIGINT (a terminal's Ctrl-C reaches the whole process group): the parent alone
decides, and no worker prints a traceback.
"""

from __future__ import annotations

import contextlib
import os
import signal
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["BACKENDS", "UnitRunner", "run_unit", "run_units"]

#: Where the units run: this process, a ``ProcessPoolExecutor``, or Ray.
BACKENDS = ("inprocess", "process", "ray")

Emit = Callable[[Sequence[dict[str, Any]]], None]


def run_unit(
    policy: Any,
    spec: Any,
    unit: Any,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run ``unit`` of the sweep ``spec`` with ``policy``; the episodes' dicts
    (``{"task", "method", **EpisodeRecord.to_dict()}``). ``on_episode`` gets each as the
    episode ends."""
    from geoaac_gym.harness.evaluation import evaluate

    episodes: list[dict[str, Any]] = []

    def finished(record: Any) -> None:
        episodes.append({"task": unit.task, "method": unit.method, **record.to_dict()})
        if on_episode is not None:
            on_episode(episodes[-1])

    result = evaluate(
        policy,
        unit.task,
        unit.selector,
        seed=spec.seed,
        num_envs=spec.num_envs,
        stop_on_success=spec.stop_on_success,
        max_episode_steps=spec.max_episode_steps,
        progress=finished,
        episode_ids=list(unit.episode_ids),
    )
    if result.selector != unit.method:  # the label is the key of resume: it must be stable
        raise RuntimeError(
            f"selector {unit.selector!r} ran as {result.selector!r}, not {unit.method!r}"
        )
    return episodes


def run_units(
    backend: str, policy: Any, spec: Any, units: Sequence[Any], workers: int, emit: Emit
) -> None:
    """Run ``units`` of ``spec`` with ``backend`` (see the module); ``policy`` is the loaded
    policy of the in-process backend (workers load ``spec.policy`` themselves). The first
    error of a unit stops the run."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "inprocess" or not units:
        for unit in units:
            run_unit(policy, spec, unit, on_episode=lambda e: emit([e]))
    elif backend == "process":
        _run_process_pool(spec, units, workers, emit)
    else:
        _run_ray(spec, units, workers, emit)


# --- workers ---------------------------------------------------------------------------------


class UnitRunner:
    """Loads the policy once, then runs units: the state of one pool or Ray worker."""

    def __init__(self, policy: str, threads: int) -> None:
        import torch

        # Without this every worker would start one torch thread per core: oversubscription.
        torch.set_num_threads(max(1, threads))
        from geoaac_gym.policies.pretrained import load

        self.policy = load(policy)

    def run(self, spec: Any, unit: Any) -> list[dict[str, Any]]:
        return run_unit(self.policy, spec, unit)


_WORKER: UnitRunner | None = None  # the process-pool worker's runner (set by the initializer)


def _init_pool_worker(policy: str, threads: int) -> None:
    global _WORKER
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C: it stops us
    _WORKER = UnitRunner(policy, threads)


def _run_pool_unit(spec: Any, unit: Any) -> list[dict[str, Any]]:
    assert _WORKER is not None, "the pool's initializer did not run"
    return _WORKER.run(spec, unit)


def _worker_policy(spec: Any) -> str:
    # An absolute checkpoint path: a worker's working directory may not be ours.
    from geoaac_gym.policies.pretrained import resolve_checkpoint

    return str(resolve_checkpoint(spec.policy).resolve())


def _threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // workers)


def _run_process_pool(spec: Any, units: Sequence[Any], workers: int, emit: Emit) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # "spawn": forking a parent that has imported torch/MuJoCo (threads, GL state) can hang.
    executor = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init_pool_worker,
        initargs=(_worker_policy(spec), _threads_per_worker(workers)),
    )
    try:
        pending = {executor.submit(_run_pool_unit, spec, unit) for unit in units}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                emit(future.result())  # a unit's error surfaces here and stops the sweep
    except BaseException:  # an error, Ctrl-C: stop now, do not wait for the running units
        _terminate_pool(executor)
        raise
    executor.shutdown(wait=True)


def _terminate_pool(executor: Any, timeout: float = 5.0) -> None:
    """Stop the workers of ``executor`` (a ``ProcessPoolExecutor``) at once: pending units
    cancelled, the worker processes terminated (killed after ``timeout`` seconds)."""
    processes = list((getattr(executor, "_processes", None) or {}).values())
    executor.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        with contextlib.suppress(Exception):
            process.terminate()
    for process in processes:
        with contextlib.suppress(Exception):
            process.join(timeout)
            if process.is_alive():
                process.kill()
                process.join(timeout)


def _run_ray(spec: Any, units: Sequence[Any], workers: int, emit: Emit) -> None:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "the ray backend needs Ray: pip install 'geoaac-gym[ray]' (or pip install ray)"
        ) from None
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    actors: list[Any] = []
    try:
        runner = ray.remote(num_cpus=1)(UnitRunner)
        threads = _threads_per_worker(workers)
        actors = [
            runner.remote(_worker_policy(spec), threads) for _ in range(min(workers, len(units)))
        ]
        queue = iter(units)
        running: dict[Any, Any] = {}  # object ref -> actor

        def feed(actor: Any) -> None:
            unit = next(queue, None)
            if unit is not None:
                running[actor.run.remote(spec, unit)] = actor

        for actor in actors:
            feed(actor)
        while running:
            ready, _ = ray.wait(list(running), num_returns=1)
            actor = running.pop(ready[0])
            emit(ray.get(ready[0]))
            feed(actor)
    finally:
        for actor in actors:
            with contextlib.suppress(Exception):
                ray.kill(actor)
        if started:  # shut down only a Ray this sweep started
            ray.shutdown()
