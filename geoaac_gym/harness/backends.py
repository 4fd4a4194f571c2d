"""Where a sweep's work units run: this process, a pool of worker processes, or Ray actors.

:func:`run_units` runs a list of :class:`WorkUnit` (each one
:func:`~geoaac_gym.harness.evaluation.evaluate` call) with one of :data:`BACKENDS` and hands
each finished episode's dict to ``emit``: in-process as each episode ends, on the pool
backends when its unit finishes. ``"process"`` is a ``ProcessPoolExecutor`` of ``workers``
processes, ``"ray"`` ``workers`` Ray actors of one CPU each (``pip install geoaac-gym[ray]``;
where they run: :func:`ray_address`); each worker loads the policy once. No backend, worker or
block changes an episode's record. An error or Ctrl-C stops every worker at once; what they
had not handed back reruns on resume (docs/architecture.md, "Sweeps").
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import re
import signal
import sys
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Protocol

from geoaac_gym.harness.cores import usable_cores
from geoaac_gym.harness.processes import start_method
from geoaac_gym.harness.ray_cluster import (
    RAY_CONNECT_TIMEOUT,
    check_cluster_cpus,
    check_ray_address,
    ray_address,
    ray_connection,
)
from geoaac_gym.policies.base import ChunkPolicy

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

    from geoaac_gym.harness.episode_records import EpisodeRecord

__all__ = [
    "BACKENDS",
    "RAY_CONNECT_TIMEOUT",
    "PolicySource",
    "SweepSettings",
    "UnitRunner",
    "WorkUnit",
    "check_ray_address",
    "policy_source",
    "ray_address",
    "run_unit",
    "run_units",
]

#: Where the units run: this process, a ``ProcessPoolExecutor``, or Ray.
BACKENDS = ("inprocess", "process", "ray")

Emit = Callable[[Sequence[dict[str, Any]]], None]


@dataclasses.dataclass(frozen=True)
class WorkUnit:
    """One :func:`~geoaac_gym.harness.evaluation.evaluate` call: ``episode_ids`` of ``task``
    with the selector named ``selector``, recorded as ``method`` (its label)."""

    task: str
    selector: str
    method: str
    episode_ids: tuple[int, ...]


class SweepSettings(Protocol):
    """What running a unit reads of its sweep's spec
    (a :class:`~geoaac_gym.harness.sweep.SweepSpec`)."""

    @property
    def policy(self) -> str: ...

    @property
    def seed(self) -> int: ...

    @property
    def num_envs(self) -> int: ...

    @property
    def stop_on_success(self) -> bool: ...

    @property
    def max_episode_steps(self) -> int | None: ...


def run_unit(
    policy: ChunkPolicy,
    spec: SweepSettings,
    unit: WorkUnit,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run ``unit`` of the sweep ``spec`` with ``policy``.

    Returns:
        The episodes' dicts: ``{"task", "method", **MethodSpec.record_fields(),
        **EpisodeRecord.to_dict()}``. ``on_episode`` gets each as its episode ends.
    """
    from geoaac_gym.harness.evaluation import evaluate
    from geoaac_gym.selectors import method_spec

    episodes: list[dict[str, Any]] = []
    described = method_spec(unit.selector)  # a control's counts do not change its spec

    def finished(record: EpisodeRecord) -> None:
        fields = described.record_fields()
        episodes.append({"task": unit.task, "method": unit.method, **fields, **record.to_dict()})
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
    backend: str,
    policy: ChunkPolicy,
    spec: SweepSettings,
    units: Sequence[WorkUnit],
    workers: int,
    emit: Emit,
    *,
    ray_address: str | None = None,
) -> None:
    """Run ``units`` of ``spec`` with ``backend``; the first error of a unit stops the run.

    Args:
        backend: one of :data:`BACKENDS`.
        policy: the loaded policy of the in-process backend (workers load ``spec.policy``'s
            :func:`policy_source`).
        spec: the sweep's settings.
        units: the units to run.
        workers: worker processes or actors of the pool backends.
        emit: called with finished episodes' dicts.
        ray_address: the Ray cluster to join (:func:`ray_address`).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "inprocess" or not units:
        for unit in units:
            run_unit(policy, spec, unit, on_episode=lambda e: emit([e]))
    elif backend == "process":
        _run_process_pool(spec, units, workers, emit)
    else:
        _run_ray(spec, units, workers, emit, ray_address)


# --- the policy the workers load -------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PolicySource:
    """What a worker loads the sweep's policy from, wherever it runs.

    Attributes:
        name: the bundled name, the checkpoint directory, or ``lerobot:DIR``.
        sha256: the driver's :func:`~geoaac_gym.policies.pretrained.fingerprint`, checked
            by :meth:`load`.
        files: ``None`` for a bundled policy (every node has the package); else the files
            read on the driver, ``{relative path: bytes}`` (a reference checkpoint's
            ``config.json`` and ``model.safetensors``, every file of a ``lerobot:DIR``).
    """

    name: str
    sha256: str
    files: Mapping[str, bytes] | None = None

    def load(self) -> ChunkPolicy:
        """The policy: the bundled one by name, or the files loaded from a temporary copy.

        Raises:
            ValueError: its fingerprint is not ``sha256``.
        """
        from geoaac_gym.policies.checkpoint import CONFIG_FILE
        from geoaac_gym.policies.pretrained import (
            LEROBOT_PREFIX,
            files_sha256,
            fingerprint,
            lerobot_directory,
            load,
            load_policy,
        )

        if self.files is None:
            found = fingerprint(self.name)
            if found != self.sha256:
                raise ValueError(
                    f"policy {self.name}: this worker's bundled checkpoint (sha256 "
                    f"{found[:12]}...) is not the driver's ({self.sha256[:12]}...): install the "
                    "same geoaac-gym version on every node"
                )
            return load(self.name)
        lerobot = lerobot_directory(self.name) is not None
        if lerobot:
            found, what = files_sha256(self.files), "files have"
        else:
            found = hashlib.sha256(self.files.get(CONFIG_FILE, b"")).hexdigest()
            what = f"{CONFIG_FILE} has"
        if found != self.sha256:  # a corrupt transfer, or files of another checkpoint
            raise ValueError(
                f"policy {self.name}: the shipped {what} sha256 {found[:12]}..., "
                f"not {self.sha256[:12]}..."
            )
        with tempfile.TemporaryDirectory(prefix="geoaac-policy-") as directory:
            for name, data in self.files.items():
                target = Path(directory, *name.split("/"))
                target.parent.mkdir(parents=True, exist_ok=True)
                target.write_bytes(data)
            if lerobot:
                return load(LEROBOT_PREFIX + directory)  # read into memory: the copy can go
            return load_policy(directory)  # all in memory: the directory can go


def policy_source(policy: str | os.PathLike) -> PolicySource:
    """The :class:`PolicySource` of a bundled name, a checkpoint directory or ``lerobot:DIR``
    (resolved as :func:`~geoaac_gym.policies.pretrained.load` does)."""
    from geoaac_gym.policies.checkpoint import CONFIG_FILE, WEIGHTS_FILE
    from geoaac_gym.policies.pretrained import (
        LEROBOT_PREFIX,
        available,
        directory_files,
        files_sha256,
        fingerprint,
        lerobot_directory,
        resolve_checkpoint,
    )

    directory = resolve_checkpoint(policy)
    name = os.fspath(policy)
    if lerobot_directory(name) is not None:
        files = {}
        for path in directory_files(directory):
            relative = path.relative_to(directory).as_posix()
            try:
                files[relative] = path.read_bytes()
            except OSError as exc:
                raise ValueError(f"policy {name}: cannot read {path}: {exc}") from None
        return PolicySource(LEROBOT_PREFIX + str(directory.resolve()), files_sha256(files), files)
    if name in available():  # a name wins over a directory: as resolve_checkpoint has it
        return PolicySource(name, fingerprint(name))
    files = {}
    for file in (CONFIG_FILE, WEIGHTS_FILE):
        try:
            files[file] = (directory / file).read_bytes()
        except OSError as exc:
            raise ValueError(f"policy {name}: cannot read {directory / file}: {exc}") from None
    sha = hashlib.sha256(files[CONFIG_FILE]).hexdigest()
    return PolicySource(str(directory.resolve()), sha, files)


# --- workers ---------------------------------------------------------------------------------


class UnitRunner:
    """The state of one pool or Ray worker: loads the policy once, then runs units.

    Args:
        policy: a :class:`PolicySource`, a bundled name or a checkpoint directory.
        threads: torch threads of the worker.
    """

    def __init__(self, policy: PolicySource | str, threads: int) -> None:
        import torch

        # Without this every worker would start one torch thread per core: oversubscription.
        torch.set_num_threads(max(1, threads))
        source = policy if isinstance(policy, PolicySource) else policy_source(policy)
        self.policy = source.load()

    def run(self, spec: SweepSettings, unit: WorkUnit) -> list[dict[str, Any]]:
        """:func:`run_unit` with the worker's policy."""
        return run_unit(self.policy, spec, unit)


_WORKER: UnitRunner | None = None  # the process-pool worker's runner (set by the initializer)


def _init_pool_worker(policy: PolicySource, threads: int) -> None:
    global _WORKER
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C: it stops us
    _WORKER = UnitRunner(policy, threads)


def _run_pool_unit(spec: SweepSettings, unit: WorkUnit) -> list[dict[str, Any]]:
    assert _WORKER is not None, "the pool's initializer did not run"
    return _WORKER.run(spec, unit)


def _threads_per_worker(workers: int) -> int:
    return max(1, usable_cores() // workers)


def _run_process_pool(
    spec: SweepSettings, units: Sequence[WorkUnit], workers: int, emit: Emit
) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    executor = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context(start_method()),
        initializer=_init_pool_worker,
        # The files, not the path: the workers load what the driver fingerprinted.
        initargs=(policy_source(spec.policy), _threads_per_worker(workers)),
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


def _terminate_pool(executor: ProcessPoolExecutor, timeout: float = 5.0) -> None:
    """Stop the workers at once: pending units cancelled, the processes terminated (killed
    after ``timeout`` seconds)."""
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


# --- Ray ---------------------------------------------------------------------------------------


class _RayUnitRunner:
    """A Ray actor's :class:`UnitRunner`. An error loading the policy does not kill the
    actor (the driver would get Ray's ``ActorDiedError`` with the error in its text): each
    :meth:`run` raises it, and the driver gets it as it was raised.

    Args:
        policy: a :class:`PolicySource`, a bundled name or a checkpoint directory.
        threads: torch threads of the worker.
    """

    def __init__(self, policy: PolicySource | str, threads: int) -> None:
        self.runner: UnitRunner | None = None
        self.error: Exception | None = None
        try:
            self.runner = UnitRunner(policy, threads)
        except Exception as exc:
            self.error = exc

    def run(self, spec: SweepSettings, unit: WorkUnit) -> list[dict[str, Any]]:
        """:meth:`UnitRunner.run`; the policy's load error, if it failed to load."""
        if self.runner is None:
            assert self.error is not None
            raise self.error
        return self.runner.run(spec, unit)


def _run_ray(
    spec: SweepSettings,
    units: Sequence[WorkUnit],
    workers: int,
    emit: Emit,
    address: str | None = None,
) -> None:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "the ray backend needs Ray: pip install 'geoaac-gym[ray]' (or pip install ray)"
        ) from None
    source = policy_source(spec.policy)  # read before Ray starts: a bad path fails fast
    with ray_connection(ray, workers, ray_address(address)) as local:
        check_cluster_cpus(ray, workers)
        # A local Ray shares this machine's cores; on a cluster each actor has its one CPU.
        threads = _threads_per_worker(workers) if local else 1
        _run_actors(ray, ray.put(source), threads, spec, units, workers, emit)


def _run_actors(
    ray: ModuleType,
    source: Any,
    threads: int,
    spec: SweepSettings,
    units: Sequence[WorkUnit],
    workers: int,
    emit: Emit,
) -> None:
    """Run ``units`` on ``workers`` actors that load the policy from the object ``source``
    (an ``ObjectRef``: put once, fetched once per node); our actors are killed at the end,
    also on an error or Ctrl-C. A unit's error (the policy's load error included) is raised
    as the worker raised it (:func:`_worker_error`)."""
    actors: list[Any] = []
    try:
        runner = ray.remote(num_cpus=1)(_RayUnitRunner)
        actors = [runner.remote(source, threads) for _ in range(min(workers, len(units)))]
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
            try:
                episodes = ray.get(ready[0])
            except ray.exceptions.RayTaskError as exc:
                raise _worker_error(exc) from None
            emit(episodes)
            feed(actor)
    finally:
        for actor in actors:
            with contextlib.suppress(Exception):
                ray.kill(actor)


def _worker_error(error: Any) -> BaseException:
    """The exception a Ray worker raised, out of Ray's ``RayTaskError`` ``error``: its type
    and message, with a note (Python 3.11 on) of Ray's text (the worker, its traceback)."""
    cause = getattr(error, "cause", None)
    if not isinstance(cause, BaseException):
        return error if isinstance(error, BaseException) else RuntimeError(str(error))
    if sys.version_info >= (3, 11):
        text = re.sub(r"\x1b\[[0-9;]*m", "", str(error))  # without Ray's terminal colours
        cause.add_note(f"raised by a Ray worker: {text}")
    return cause
