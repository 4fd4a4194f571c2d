"""Resumable evaluation sweeps: one policy × tasks × selectors × seeded episodes.

``geoaac-gym sweep --policy NAME --task metaworld/reach-v3 --selector fixed-8 --selector geoaac
--episodes 50 --out RUN_DIR`` (or :func:`run_sweep` with a :class:`SweepSpec`) runs every
``(task, selector, episode)`` of the grid with :func:`geoaac_gym.harness.evaluation.evaluate`, in this
process or in a pool of worker processes (``--backend process``) or Ray workers
(``--backend ray``, needs ``pip install geoaac-gym[ray]``).

Layout of ``RUN_DIR``::

    RUN_DIR/
      run.json        the spec, the command of the latest run, package versions, git commit,
                      the checkpoint's fingerprint, started/updated times, episodes done
      episodes.jsonl  one JSON object per finished episode, in the order they finished:
                      {"task", "method" (the selector's label), "episode", "seed", "success",
                       "episode_return", "length", "inferences", "horizons", "seconds", ...}
                      (the fields of :meth:`EpisodeRecord.to_dict`)
      .lock           held (``flock``) while a sweep runs, so two runs cannot share the dir

**Pairing.** Episode ``i`` of a task is reset with ``episode_seed(spec.seed, i)`` and its
policy noise is seeded by that reset seed alone (see :mod:`geoaac_gym.harness.evaluation`), so every
selector sees the same initial states and the same noise draws for episode ``i``: the
per-episode results of two methods are paired samples. Neither the worker that ran an
episode, nor the block it ran in, nor ``num_envs`` change its record.

**Work units.** The grid is cut into units ``(task, selector, block of episode indices)`` of
``max(num_envs, block_size)`` episodes, one :func:`evaluate` call each. They are issued block
by block (block 0 of every task and selector, then block 1, ...), so that an interrupted
sweep holds about as many episodes of every method.

**Writes and resume.** Each line is appended, flushed and ``fsync``-ed: in-process as each
episode ends, with the pool backends by the parent when a unit finishes. A rerun with the same
spec reads ``episodes.jsonl``, drops a torn last line (a write cut by a kill; it is also cut
out of the file, which stays valid JSONL), and runs only the missing ``(task, method,
episode)`` keys, via ``evaluate(..., episode_ids=missing)``; no key is ever written twice. A
rerun that only adds selectors extends the run in place (the episodes of the earlier
selectors are kept; ``run.json`` lists every command that wrote to the directory). A rerun
with another spec (or another checkpoint) is refused with a ``ValueError``: use the same
options, or ``overwrite=True`` (``--overwrite``), which deletes ``episodes.jsonl``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

from geoaac_gym.envs.collect import _git_commit, _versions, _write_json

__all__ = [
    "BACKENDS",
    "EPISODES_FILE",
    "RUN_FILE",
    "SweepSpec",
    "WorkUnit",
    "read_episodes",
    "run_sweep",
    "run_sweep_with_bar",
    "success_table",
    "work_units",
]

#: Version of the ``RUN_DIR`` layout (``run.json["format"]``).
FORMAT_VERSION = 1
RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
LOCK_FILE = ".lock"
#: Where the units run: this process, a ``ProcessPoolExecutor``, or Ray.
BACKENDS = ("inprocess", "process", "ray")
#: The default number of episodes per work unit (at least ``num_envs``).
DEFAULT_BLOCK_SIZE = 10

Key = tuple[str, str, int]  # (task, method, episode)


# --- the spec --------------------------------------------------------------------------------


def _integer(value: Any, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def _check_task(task: Any) -> str:
    """``task`` if it names a known task with valid ``@perturbation`` / latency suffixes."""
    from geoaac_gym.envs.perturbations import parse_perturbation
    from geoaac_gym.envs.registry import split_name, task_spec
    from geoaac_gym.tasks import split_latency

    if not isinstance(task, str):
        raise ValueError(f"tasks must hold task names, got {task!r}")
    try:
        task_spec(task)
        for perturbation in split_latency(split_name(task)[1])[0]:
            parse_perturbation(perturbation)
    except ValueError as exc:
        raise ValueError(f"tasks: {exc}") from None
    return task


def _selector_label(name: Any) -> str:
    from geoaac_gym.selectors import make_selector

    if not isinstance(name, str):
        raise ValueError(f"selectors must hold selector names, got {name!r}")
    try:
        return make_selector(name).label
    except (TypeError, ValueError) as exc:
        raise ValueError(f"selectors: {exc}") from None


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    """What a sweep evaluates; everything an episode's record depends on, besides the code.

    Attributes:
        policy: a bundled policy name or a checkpoint directory
            (:func:`geoaac_gym.policies.load`).
        tasks: task names (``"metaworld/push-v3"``, ``"metaworld/push-v3@shift-0.2"``).
        selectors: selector names for :func:`~geoaac_gym.selectors.make_selector`
            (``"fixed-8"``, ``"geoaac"``, ``"ms"``, ``"sa"``); their labels must differ.
        episodes: episodes per (task, selector); episode ``i`` is reset with
            ``episode_seed(seed, i)`` for every selector (paired episodes).
        seed: the run seed.
        num_envs: envs stepped side by side in one :func:`evaluate` call (batched
            inference); does not change the records.
        stop_on_success: end an episode at its first successful step.
        max_episode_steps: the episode limit; ``None``: the task's.

    ``tasks`` and ``selectors`` may be given as lists; they are stored as tuples.

    >>> spec = SweepSpec("ckpt", ["metaworld/reach-v3"], ["fixed-8", "geoaac"], episodes=4)
    >>> SweepSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    True
    >>> spec.methods
    ('fixed-8', 'geoaac')
    """

    policy: str
    tasks: tuple[str, ...]
    selectors: tuple[str, ...]
    episodes: int
    seed: int = 1000
    num_envs: int = 1
    stop_on_success: bool = True
    max_episode_steps: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.policy, os.PathLike):
            object.__setattr__(self, "policy", os.fspath(self.policy))
        if not isinstance(self.policy, str) or not self.policy:
            raise ValueError(
                f"policy must be a bundled name or a checkpoint directory, got {self.policy!r}"
            )
        for name in ("tasks", "selectors"):
            value = getattr(self, name)
            if isinstance(value, str) or not isinstance(value, Sequence):
                raise ValueError(f"{name} must be a list of names, got {value!r}")
            if not value:
                raise ValueError(f"{name} must name at least one {name[:-1]}, got none")
            if len(set(value)) != len(value):
                raise ValueError(f"{name} must not repeat a name, got {list(value)!r}")
            object.__setattr__(self, name, tuple(value))
        for task in self.tasks:
            _check_task(task)
        labels = [_selector_label(s) for s in self.selectors]
        if len(set(labels)) != len(labels):
            raise ValueError(
                f"selectors {list(self.selectors)!r} name the same selector twice (labels {labels})"
            )
        _integer(self.episodes, "episodes", 1)
        _integer(self.seed, "seed", 0)
        _integer(self.num_envs, "num_envs", 1)
        if not isinstance(self.stop_on_success, bool):
            raise ValueError(f"stop_on_success must be a bool, got {self.stop_on_success!r}")
        if self.max_episode_steps is not None:
            _integer(self.max_episode_steps, "max_episode_steps", 1)

    @functools.cached_property
    def methods(self) -> tuple[str, ...]:
        """The selectors' labels (``EvaluationResult.selector``), the ``method`` of a record."""
        return tuple(_selector_label(s) for s in self.selectors)

    @property
    def total_episodes(self) -> int:
        return len(self.tasks) * len(self.selectors) * self.episodes

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (lists for the tuples)."""
        data = dataclasses.asdict(self)
        data["tasks"], data["selectors"] = list(self.tasks), list(self.selectors)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepSpec:
        """The spec of :meth:`to_dict`'s dict; unknown keys are an error."""
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - fields)
        if unknown:
            raise ValueError(f"unknown SweepSpec fields {unknown}; fields are {sorted(fields)}")
        return cls(**data)


# --- work units ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class WorkUnit:
    """One :func:`evaluate` call: ``episode_ids`` of ``task`` with ``selector``."""

    task: str
    selector: str
    method: str
    episode_ids: tuple[int, ...]


def work_units(
    spec: SweepSpec,
    done: set[Key] | frozenset[Key] = frozenset(),
    block_size: int = DEFAULT_BLOCK_SIZE,
) -> list[WorkUnit]:
    """The units that run the episodes of ``spec`` not in ``done``, block by block.

    Each (task, selector)'s missing episode indices are cut into blocks of
    ``max(spec.num_envs, block_size)``; the units are ordered block index first, then task,
    then selector, so that every method advances at the same pace.

    >>> spec = SweepSpec("ckpt", ["metaworld/reach-v3"], ["fixed-4", "geoaac"], episodes=3)
    >>> [(u.method, u.episode_ids) for u in work_units(spec, {("metaworld/reach-v3", "geoaac", 0)}, 2)]
    [('fixed-4', (0, 1)), ('geoaac', (1, 2)), ('fixed-4', (2,))]
    """
    size = max(spec.num_envs, _integer(block_size, "block_size", 1))
    per_pair: list[list[WorkUnit]] = []
    for task in spec.tasks:
        for selector, method in zip(spec.selectors, spec.methods, strict=True):
            missing = [i for i in range(spec.episodes) if (task, method, i) not in done]
            per_pair.append(
                [
                    WorkUnit(task, selector, method, tuple(missing[j : j + size]))
                    for j in range(0, len(missing), size)
                ]
            )
    longest = max((len(u) for u in per_pair), default=0)
    return [units[b] for b in range(longest) for units in per_pair if b < len(units)]


def _episode_dict(unit: WorkUnit, record: Any) -> dict[str, Any]:
    return {"task": unit.task, "method": unit.method, **record.to_dict()}


def _run_unit(
    policy: Any,
    spec: SweepSpec,
    unit: WorkUnit,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run ``unit``; ``on_episode`` gets each episode's dict as the episode ends."""
    from geoaac_gym.harness.evaluation import evaluate

    episodes: list[dict[str, Any]] = []

    def finished(record: Any) -> None:
        episodes.append(_episode_dict(unit, record))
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


# --- workers (process pool and Ray) ----------------------------------------------------------


class _UnitRunner:
    """Loads the policy once, then runs units: the state of one pool or Ray worker."""

    def __init__(self, policy: str, threads: int) -> None:
        import torch

        # Without this every worker would start one torch thread per core: oversubscription.
        torch.set_num_threads(max(1, threads))
        from geoaac_gym.policies.pretrained import load

        self.policy = load(policy)

    def run(self, spec: SweepSpec, unit: WorkUnit) -> list[dict[str, Any]]:
        return _run_unit(self.policy, spec, unit)


_WORKER: _UnitRunner | None = None  # the process-pool worker's runner (set by the initializer)


def _init_pool_worker(policy: str, threads: int) -> None:
    global _WORKER
    _WORKER = _UnitRunner(policy, threads)


def _run_pool_unit(spec: SweepSpec, unit: WorkUnit) -> list[dict[str, Any]]:
    assert _WORKER is not None, "the pool's initializer did not run"
    return _WORKER.run(spec, unit)


def _worker_policy(spec: SweepSpec) -> str:
    # An absolute checkpoint path: a worker's working directory may not be ours.
    from geoaac_gym.policies.pretrained import resolve_checkpoint

    return str(resolve_checkpoint(spec.policy).resolve())


def _threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // workers)


def _run_process_pool(
    spec: SweepSpec, units: list[WorkUnit], workers: int, emit: Callable[[list[dict]], None]
) -> None:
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
    finally:
        executor.shutdown(wait=True, cancel_futures=True)


def _run_ray(
    spec: SweepSpec, units: list[WorkUnit], workers: int, emit: Callable[[list[dict]], None]
) -> None:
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
        runner = ray.remote(num_cpus=1)(_UnitRunner)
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


# --- the run directory -----------------------------------------------------------------------


def check_policy_tasks(policy: Any, tasks: Sequence[str]) -> None:
    known = tuple(getattr(policy, "tasks", ()) or ())
    if not known:
        return  # a single-task policy is told no task: any env with its spaces will do
    missing = [t for t in tasks if t.split("@", 1)[0] not in known]
    if missing:
        raise ValueError(
            f"tasks: the policy was not trained on {', '.join(missing)}; its tasks are "
            f"{', '.join(known)}"
        )


def read_episodes(path: str | os.PathLike, *, repair: bool = False) -> list[dict[str, Any]]:
    """The episode dicts of an ``episodes.jsonl``; ``[]`` if there is none.

    A last line that does not parse (a write cut by a kill) is dropped, and with
    ``repair=True`` also cut out of the file. Any other bad line raises ``ValueError``.
    """
    path = Path(path)
    if not path.exists():
        return []
    data = path.read_bytes()
    # Lines are written whole, newline last: bytes after the last newline are a torn write.
    lines = data[: data.rfind(b"\n") + 1].split(b"\n")[:-1]
    episodes: list[dict[str, Any]] = []
    good_end = 0  # the end of the last line that parsed
    for number, line in enumerate(lines, 1):
        if line.strip():
            try:
                episode = json.loads(line)
                if not isinstance(episode, dict):
                    raise ValueError("not a JSON object")
            except ValueError as exc:
                if number == len(lines) and not data[good_end + len(line) + 1 :].strip():
                    break  # the last line, garbled by a crash: dropped like a torn one
                raise ValueError(
                    f"{path}:{number}: not an episode record ({exc}); the file is damaged: "
                    "rerun with --overwrite (or repair it by hand)"
                ) from None
            episodes.append(episode)
        good_end += len(line) + 1
    if repair and good_end < len(data):
        with open(path, "r+b") as f:
            f.truncate(good_end)
            f.flush()
            os.fsync(f.fileno())
    return episodes


class _EpisodeLog:
    """Appends episode lines to ``episodes.jsonl``; every write is flushed and fsync-ed."""

    def __init__(self, path: Path) -> None:
        self.file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed by close()

    def write(self, episodes: Sequence[dict[str, Any]]) -> None:
        if not episodes:
            return
        self.file.write("".join(json.dumps(e) + "\n" for e in episodes))
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


@contextlib.contextmanager
def _locked(run_dir: Path) -> Iterator[None]:
    """Hold ``RUN_DIR/.lock``: a second sweep on the same dir would write duplicates."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(run_dir / LOCK_FILE, "a") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ValueError(
                f"another sweep is running in {run_dir} (it holds {LOCK_FILE})"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _read_run(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / RUN_FILE
    if not path.exists():
        return None
    try:
        run = json.loads(path.read_text())
    except ValueError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); rerun with --overwrite") from None
    return run if isinstance(run, dict) else {}


def _extends(saved: Any, wanted: dict[str, Any]) -> bool:
    """Whether ``wanted`` is ``saved`` with more selectors: the run can be extended in place."""
    if not isinstance(saved, dict) or not isinstance(saved.get("selectors"), list):
        return False
    same_rest = {k: v for k, v in saved.items() if k != "selectors"} == {
        k: v for k, v in wanted.items() if k != "selectors"
    }
    return same_rest and set(saved["selectors"]) <= set(wanted["selectors"])


def _check_resume(run_dir: Path, run: dict[str, Any] | None, spec: SweepSpec, sha: str) -> None:
    """Refuse to add episodes of ``spec`` to a run dir that holds another spec's."""
    hint = "rerun with the same options to resume, or pass --overwrite, or choose another --out"
    if run is None:
        if (run_dir / EPISODES_FILE).exists():
            raise ValueError(f"{run_dir} has {EPISODES_FILE} but no {RUN_FILE}; {hint}")
        return
    saved = run.get("spec")
    wanted = spec.to_dict()
    if _extends(saved, wanted):
        saved = wanted
    if saved != wanted:
        saved = saved if isinstance(saved, dict) else {}
        diff = {k: (saved.get(k), v) for k, v in wanted.items() if saved.get(k) != v}
        raise ValueError(
            f"{run_dir} holds a sweep with other settings (setting: (saved, requested)) "
            f"{diff}; {hint}"
        )
    if run.get("policy_sha256") not in (None, sha):
        raise ValueError(
            f"the checkpoint {spec.policy!r} changed since {run_dir} was started (its "
            f"config.json sha256 differs); {hint}"
        )


def _key(episode: dict[str, Any]) -> Key:
    return (episode["task"], episode["method"], int(episode["episode"]))


def _ordered(spec: SweepSpec, episodes: dict[Key, dict[str, Any]]) -> list[dict[str, Any]]:
    """The canonical order: task, then method (both in the spec's order), then episode."""
    task_rank = {t: i for i, t in enumerate(spec.tasks)}
    method_rank = {m: i for i, m in enumerate(spec.methods)}
    keys = sorted(episodes, key=lambda k: (task_rank[k[0]], method_rank[k[1]], k[2]))
    return [episodes[k] for k in keys]


def run_sweep(
    spec: SweepSpec,
    run_dir: str | os.PathLike,
    *,
    backend: str = "inprocess",
    workers: int = 1,
    overwrite: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
    block_size: int = DEFAULT_BLOCK_SIZE,
    command: Sequence[str] | None = None,
    on_start: Callable[[list[dict[str, Any]]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume) the sweep ``spec`` in ``run_dir``; returns every episode's dict.

    Args:
        spec: what to evaluate.
        run_dir: the run directory (created; see the module docstring for its layout).
        backend: ``"inprocess"``, ``"process"`` (a spawn ``ProcessPoolExecutor``) or
            ``"ray"`` (``ray.init(num_cpus=workers)`` unless Ray is running already).
        workers: worker processes of the pool backends (each loads the policy once); must
            be 1 in-process.
        overwrite: delete the episodes of an earlier run in ``run_dir`` first.
        progress: called with each new episode's dict, after it is written.
        block_size: episodes per work unit (at least ``spec.num_envs``).
        command: the command recorded in ``run.json`` (default ``sys.argv``).
        on_start: called once, before any episode runs, with the episodes already done.

    The episodes come in the canonical order (task, method, episode), those of earlier runs
    included. Raises ``ValueError`` for a bad option, a missing checkpoint, a policy that does
    not know a task, or a ``run_dir`` that holds another spec's sweep (unless
    ``overwrite``).
    """
    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    _integer(workers, "workers", 1)
    _integer(block_size, "block_size", 1)
    if backend == "inprocess" and workers != 1:
        raise ValueError(f"workers={workers} needs backend 'process' or 'ray'")
    from geoaac_gym.policies.pretrained import fingerprint, load

    policy = load(spec.policy)  # also for the pool backends: fail here, not in a worker
    sha = fingerprint(spec.policy)
    check_policy_tasks(policy, spec.tasks)

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with _locked(run_dir):
        episodes_path = run_dir / EPISODES_FILE
        if overwrite:
            run = None
            with contextlib.suppress(FileNotFoundError):
                episodes_path.unlink()
        else:
            run = _read_run(run_dir)
            _check_resume(run_dir, run, spec, sha)
        done: dict[Key, dict[str, Any]] = {}
        for episode in read_episodes(episodes_path, repair=True):
            key = _key(episode)
            if key[0] not in spec.tasks or key[1] not in spec.methods:
                raise ValueError(f"{episodes_path}: an episode of another sweep: {key}")
            done.setdefault(key, episode)
        versions = _versions()
        for dist in ("torch", "ray"):
            with contextlib.suppress(metadata.PackageNotFoundError):
                versions[dist] = metadata.version(dist)
        command = list(sys.argv if command is None else command)
        earlier = (run or {}).get("commands") or [(run or {}).get("command")]
        commands = [c for c in earlier if c and c != command] + [command]
        run = {
            "format": FORMAT_VERSION,
            "spec": spec.to_dict(),
            "command": command,
            "commands": commands,
            "backend": backend,
            "workers": workers,
            "policy_sha256": sha,
            "versions": versions,
            "git": _git_commit(),
            "started": (run or {}).get("started", _now()),
            "updated": _now(),
            "episodes_done": len(done),
            "episodes_total": spec.total_episodes,
        }
        _write_json(run_dir / RUN_FILE, run)
        if on_start is not None:
            on_start(_ordered(spec, done))

        log = _EpisodeLog(episodes_path)

        def emit(new: Sequence[dict[str, Any]]) -> None:
            fresh = [e for e in new if _key(e) not in done]  # never write a key twice
            log.write(fresh)
            for episode in fresh:
                done[_key(episode)] = episode
                if progress is not None:
                    progress(episode)

        units = work_units(spec, set(done), block_size)
        try:
            if backend == "inprocess" or not units:
                for unit in units:
                    _run_unit(policy, spec, unit, on_episode=lambda e: emit([e]))
            elif backend == "process":
                _run_process_pool(spec, units, workers, emit)
            else:
                _run_ray(spec, units, workers, emit)
        finally:
            log.close()
            run["updated"], run["episodes_done"] = _now(), len(done)
            _write_json(run_dir / RUN_FILE, run)
    return _ordered(spec, done)


# --- summary ---------------------------------------------------------------------------------


def success_table(spec: SweepSpec, episodes: Sequence[dict[str, Any]]) -> str:
    """A task × method table of successes: ``k/n (rate)`` per cell.

    >>> spec = SweepSpec("ckpt", ["metaworld/reach-v3"], ["fixed-4", "geoaac"], episodes=2)
    >>> eps = [{"task": "metaworld/reach-v3", "method": "geoaac", "success": s} for s in (1, 0)]
    >>> print(success_table(spec, eps))
    task                fixed-4  geoaac
    metaworld/reach-v3  -        1/2 (50%)
    """
    counts: dict[tuple[str, str], list[int]] = {}
    for e in episodes:
        cell = counts.setdefault((e["task"], e["method"]), [0, 0])
        cell[0] += bool(e["success"])
        cell[1] += 1
    rows = [["task", *spec.methods]]
    for task in spec.tasks:
        row = [task]
        for method in spec.methods:
            k, n = counts.get((task, method), (0, 0))
            row.append(f"{k}/{n} ({k / n:.0%})" if n else "-")
        rows.append(row)
    widths = [max(len(r[c]) for r in rows) for c in range(len(rows[0]))]
    return "\n".join(
        "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows
    )


class _ProgressBar:
    """A tqdm bar over all episodes; postfix: the running success rate of each method."""

    def __init__(self, spec: SweepSpec) -> None:
        from tqdm.auto import tqdm

        self.spec = spec
        self.counts = {m: [0, 0] for m in spec.methods}
        self.bar = tqdm(total=spec.total_episodes, unit="ep", desc="sweep", file=sys.stderr)

    def start(self, done: list[dict[str, Any]]) -> None:
        for episode in done:
            self._count(episode)
        self.bar.update(len(done))
        self._postfix()

    def _count(self, episode: dict[str, Any]) -> None:
        cell = self.counts[episode["method"]]
        cell[0] += bool(episode["success"])
        cell[1] += 1

    def _postfix(self) -> None:
        self.bar.set_postfix_str(
            " ".join(f"{m}={k / n:.0%}" for m, (k, n) in self.counts.items() if n), refresh=False
        )

    def __call__(self, episode: dict[str, Any]) -> None:
        self._count(episode)
        self._postfix()
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


# --- command line ----------------------------------------------------------------------------


def run_sweep_with_bar(
    spec: SweepSpec, run_dir: str | os.PathLike, *, quiet: bool, **kwargs: Any
) -> list[dict[str, Any]]:
    """:func:`run_sweep` behind the CLIs' tqdm bar (running success per method) unless ``quiet``."""
    bar = None if quiet else _ProgressBar(spec)
    try:
        return run_sweep(
            spec, run_dir, progress=bar, on_start=None if bar is None else bar.start, **kwargs
        )
    finally:
        if bar is not None:
            bar.close()
