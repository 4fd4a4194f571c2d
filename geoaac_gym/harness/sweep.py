"""Resumable, paired evaluation sweeps: one policy × tasks × selectors × seeded episodes.

:func:`run_sweep` runs a :class:`SweepSpec` into a run directory
(:mod:`geoaac_gym.harness.rundir`), one :class:`WorkUnit` (a block of episodes of one task and
selector) per :func:`~geoaac_gym.harness.evaluation.evaluate` call, on a backend of
:mod:`geoaac_gym.harness.backends`. Episode ``i`` of a task is reset with
``episode_seed(spec.seed, i)`` for every selector: the methods' episodes are paired. A rerun of
the same spec resumes (only missing episodes run; no key is written twice), one that only
adds selectors extends the run, and one with another spec or checkpoint is refused unless
``overwrite=True``. Work units, controls and resume: docs/architecture.md ("Sweeps").
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.backends import BACKENDS, WorkUnit, run_units
from geoaac_gym.harness.backends import ray_address as joined_address
from geoaac_gym.harness.rundir import (
    EPISODES_FILE,
    FORMAT_VERSION,
    RUN_FILE,
    EpisodeLog,
    Key,
    canonical_order,
    check_resume,
    episode_key,
    locked,
    read_episodes,
    read_run,
)
from geoaac_gym.harness.sweep_spec import SweepSpec, control_source, sweep_notes
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.tasks import TaskName, split_name
from geoaac_gym.utils.io_utils import write_json
from geoaac_gym.utils.progress import Progress
from geoaac_gym.utils.provenance import git_commit, versions
from geoaac_gym.utils.validation import check_int

__all__ = [
    "BACKENDS",
    "DEFAULT_BLOCK_SIZE",
    "EPISODES_FILE",
    "RUN_FILE",
    "SweepProgress",
    "SweepSpec",
    "WorkUnit",
    "check_policy_tasks",
    "format_success_counts",
    "run_sweep",
    "run_sweep_with_bar",
    "sweep_notes",
    "work_units",
]

#: The default number of episodes per work unit (at least ``num_envs``).
DEFAULT_BLOCK_SIZE = 10

# --- work units ------------------------------------------------------------------------------


def work_units(
    spec: SweepSpec,
    done: set[Key] | frozenset[Key] = frozenset(),
    block_size: int = DEFAULT_BLOCK_SIZE,
    resolved: dict[tuple[str, str], str | None] | None = None,
) -> list[WorkUnit]:
    """The units that run the episodes of ``spec`` not in ``done``, block by block.

    Each (task, selector)'s missing episode indices are cut into blocks of
    ``max(spec.num_envs, block_size)``; the units are ordered block index first, then task,
    then selector, so that every method advances at the same pace. ``resolved`` maps a
    (task, selector) to the selector name its units run (a control's, from
    :func:`control_selectors`); ``None`` there leaves that pair out for now. The pairs of
    ``spec.same_rules`` never run.

    >>> spec = SweepSpec("ckpt", ["metaworld/reach-v3"], ["fixed-4", "geoaac"], episodes=3)
    >>> [(u.method, u.episode_ids) for u in work_units(spec, {("metaworld/reach-v3", "geoaac", 0)}, 2)]
    [('fixed-4', (0, 1)), ('geoaac', (1, 2)), ('fixed-4', (2,))]
    """
    size = max(spec.num_envs, check_int(block_size, "block_size", 1))
    per_pair: list[list[WorkUnit]] = []
    resolved = resolved or {}
    for task in spec.tasks:
        for selector, method in zip(spec.selectors, spec.methods, strict=True):
            runs = resolved.get((task, selector), selector)
            if runs is None or (task, method) in spec.same_rules:
                continue
            missing = [i for i in range(spec.episodes) if (task, method, i) not in done]
            per_pair.append(
                [
                    WorkUnit(task, runs, method, tuple(missing[j : j + size]))
                    for j in range(0, len(missing), size)
                ]
            )
    longest = max((len(u) for u in per_pair), default=0)
    return [units[b] for b in range(longest) for units in per_pair if b < len(units)]


def control_selectors(
    spec: SweepSpec, done: dict[Key, dict[str, Any]]
) -> dict[tuple[str, str], str | None]:
    """For each task and ``shuffled[of=<method>]`` selector of ``spec`` (without its own
    ``horizons=``): the name it runs with, ``<method>``'s horizon counts on that task in
    ``done`` (the run's episodes), or ``None`` while ``<method>`` is not complete on the task.

    >>> spec = SweepSpec("ckpt", ["metaworld/reach-v3"], ["fixed-4", "shuffled[of=fixed-4]"], 1)
    >>> done = {("metaworld/reach-v3", "fixed-4", 0): {"horizons": [4, 4, 4]}}
    >>> control_selectors(spec, done)
    {('metaworld/reach-v3', 'shuffled[of=fixed-4]'): 'shuffled[of=fixed-4,horizons=4:3]'}
    """
    from geoaac_gym.selectors.controls import format_horizon_counts

    out: dict[tuple[str, str], str | None] = {}
    for selector, method in zip(spec.selectors, spec.methods, strict=True):
        of = control_source(selector)
        if of is None:
            continue
        for task in spec.tasks:
            if (task, method) in spec.same_rules:
                continue
            keys = [(task, of, i) for i in range(spec.episodes)]
            if any(key not in done for key in keys):
                out[task, selector] = None
                continue
            counts = format_horizon_counts(h for key in keys for h in done[key]["horizons"])
            out[task, selector] = f"shuffled[of={of},horizons={counts}]"
    return out


# --- running ---------------------------------------------------------------------------------


def check_policy_tasks(
    policy: ChunkPolicy | str | os.PathLike[str], tasks: Sequence[str], name: str | None = None
) -> None:
    """Refuse tasks a multi-task policy was not trained on.

    Args:
        policy: a loaded policy, a bundled name or a checkpoint directory (only its
            ``config.json`` is read). A single-task policy (empty ``tasks``) takes any task.
        tasks: the task names.
        name: the policy's name in the message.

    Raises:
        ValueError: a task the policy does not know, naming a bundled policy that knows it.
    """
    import json

    from geoaac_gym.policies.pretrained import available, resolve_checkpoint

    def trained_on(checkpoint: str | os.PathLike[str]) -> tuple[str, ...]:
        try:
            config = json.loads((resolve_checkpoint(checkpoint) / "config.json").read_text())
            return tuple(config["config"].get("tasks") or ())
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return ()

    if isinstance(policy, str | os.PathLike):
        name, known = name or os.fspath(policy), trained_on(policy)
    else:
        known = tuple(policy.tasks or ())
    if not known:
        return
    missing = [t for t in tasks if split_name(t)[0] not in known]
    if not missing:
        return
    message = (
        f"tasks: {name or 'the policy'} was not trained on {', '.join(missing)} "
        f"(its tasks: {', '.join(known)})"
    )
    bases = list(dict.fromkeys(split_name(t)[0] for t in missing))
    covered = {n: [b for b in bases if b in trained_on(n)] for n in available() if n != name}
    best = max(covered, key=lambda n: len(covered[n]), default=None)  # the first of the most
    if best is not None and covered[best]:
        them = "it" if len(bases) == 1 else "them"
        what = them if len(covered[best]) == len(bases) else ", ".join(covered[best])
        message += f"; the bundled policy `{best}` knows {what}: --policy {best}"
    raise ValueError(message)


def run_sweep(
    spec: SweepSpec,
    run_dir: str | os.PathLike,
    *,
    backend: str = "inprocess",
    workers: int = 1,
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: Callable[[dict[str, Any]], None] | None = None,
    block_size: int = DEFAULT_BLOCK_SIZE,
    command: Sequence[str] | None = None,
    on_start: Callable[[list[dict[str, Any]]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume) the sweep ``spec`` in ``run_dir``; returns every episode's dict.

    Args:
        spec: what to evaluate.
        run_dir: the run directory (created; :mod:`geoaac_gym.harness.rundir`).
        backend: ``"inprocess"``, ``"process"`` (a spawn ``ProcessPoolExecutor``) or
            ``"ray"`` (actors on the Ray this process joined, on the cluster at
            ``ray_address`` or ``RAY_ADDRESS``, else on a local Ray of ``workers`` CPUs).
        workers: worker processes of the pool backends (each loads the policy once); must
            be 1 in-process.
        ray_address: the Ray cluster of ``backend="ray"``: see
            :func:`geoaac_gym.harness.backends.ray_address`.
        overwrite: delete the episodes of an earlier run in ``run_dir`` first.
        progress: called with each new episode's dict, after it is written.
        block_size: episodes per work unit (at least ``spec.num_envs``).
        command: the command recorded in ``run.json`` (default ``sys.argv``).
        on_start: called once, before any episode runs, with the episodes already done;
            without it the sweep prints its :func:`sweep_notes` to stderr (a
            :class:`SweepProgress` writes them above its bar).

    Returns:
        Every episode's dict in the canonical order (task, method, episode), those of earlier
        runs included.

    Raises:
        ValueError: a bad option, a missing checkpoint, a policy that does not know a task,
            or a ``run_dir`` that holds another spec's sweep (unless ``overwrite``).
    """
    _check_options(spec, backend, workers, block_size)
    policy, sha = _checked_policy(spec)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with locked(run_dir):
        earlier, done = _open_run(run_dir, spec, sha, overwrite)
        run = _run_record(spec, earlier, command, backend, workers, sha, len(done), ray_address)
        write_json(run_dir / RUN_FILE, run)
        if on_start is not None:
            on_start(_ordered(spec, done))
        else:
            for line in sweep_notes(spec):
                print(line, file=sys.stderr, flush=True)
        log = EpisodeLog(run_dir / EPISODES_FILE)

        def emit(new: Sequence[dict[str, Any]]) -> None:
            fresh: dict[Key, dict[str, Any]] = {}
            for e in new:  # never write a key twice: the first record of a key is kept
                if episode_key(e) not in done:
                    fresh.setdefault(episode_key(e), e)
            log.write(list(fresh.values()))
            for key, episode in fresh.items():
                done[key] = episode
                if progress is not None:
                    progress(episode)

        try:
            # Controls wait for the method whose horizons they draw: a second pass runs them.
            for _ in range(2):
                resolved = control_selectors(spec, done)
                units = work_units(spec, set(done), block_size, resolved)
                run_units(backend, policy, spec, units, workers, emit, ray_address=ray_address)
                if None not in resolved.values():
                    break
        finally:
            log.close()
            run["updated"], run["episodes_done"] = _now(), len(done)
            write_json(run_dir / RUN_FILE, run)
    return _ordered(spec, done)


def _checked_policy(spec: SweepSpec) -> tuple[ChunkPolicy, str]:
    """The policy of ``spec``, loaded (also for the pool backends: fail here, not in a
    worker), and its fingerprint; its tasks and the selectors' binding checked."""
    from geoaac_gym.policies.pretrained import fingerprint, load

    policy = load(spec.policy)
    sha = fingerprint(spec.policy)
    check_policy_tasks(policy, spec.tasks)
    _check_binding(spec, policy)
    return policy, sha


def _check_binding(spec: SweepSpec, policy: ChunkPolicy) -> None:
    """Bind every selector to the execution context of each latency of the tasks, as the
    wrappers will: a selector the policy's chunks cannot run (``fixed-20`` on chunks of 16
    actions, a learned rule of another chunk size) fails before any episode runs."""
    from geoaac_gym.execution import ExecutionContext
    from geoaac_gym.selectors import make_selector

    for latency in dict.fromkeys(TaskName.parse(t).latency for t in spec.tasks):
        timeline = {} if latency is None else latency.wrapper_kwargs()
        context = ExecutionContext(chunk_size=policy.chunk_size, **timeline)
        for name in spec.selectors:
            try:
                make_selector(name).bind(context)
            except ValueError as exc:
                raise ValueError(f"selectors: {exc}") from None


def _check_options(spec: object, backend: str, workers: int, block_size: int) -> None:
    if not isinstance(spec, SweepSpec):
        raise ValueError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    check_int(workers, "workers", 1)
    check_int(block_size, "block_size", 1)
    if backend == "inprocess" and workers != 1:
        raise ValueError(f"workers={workers} needs backend 'process' or 'ray'")


def _open_run(
    run_dir: Path, spec: SweepSpec, sha: str | None, overwrite: bool
) -> tuple[dict[str, Any] | None, dict[Key, dict[str, Any]]]:
    """The earlier ``run.json`` (``None`` when starting afresh) and the episodes done, by key:
    the first record of a key (the sweep never writes one twice), a torn last line cut."""
    episodes_path = run_dir / EPISODES_FILE
    if overwrite:
        run = None
        with contextlib.suppress(FileNotFoundError):
            episodes_path.unlink()
    else:
        run = read_run(run_dir)
        check_resume(run_dir, run, spec.to_dict(), sha)
    done: dict[Key, dict[str, Any]] = {}
    for episode in read_episodes(episodes_path, duplicates="first", repair=True):
        key = episode_key(episode)
        if key[0] not in spec.tasks or key[1] not in spec.methods:
            raise ValueError(f"{episodes_path}: an episode of another sweep: {key}")
        done[key] = episode
    return run, done


def _run_record(
    spec: SweepSpec,
    earlier: dict[str, Any] | None,
    command: Sequence[str] | None,
    backend: str,
    workers: int,
    sha: str | None,
    done: int,
    ray_address: str | None = None,
) -> dict[str, Any]:
    """The ``run.json`` of this run (``earlier``: the one it resumes, if any); that of a ray
    run names the cluster it joins as ``ray_address`` (``"local"``: a private local Ray)."""
    earlier = earlier or {}
    command = list(sys.argv if command is None else command)
    commands = [
        c for c in earlier.get("commands") or [earlier.get("command")] if c and c != command
    ]
    return {
        "format": FORMAT_VERSION,
        "spec": spec.to_dict(),
        "command": command,
        "commands": [*commands, command],
        "backend": backend,
        "workers": workers,
        **({"ray_address": joined_address(ray_address) or "local"} if backend == "ray" else {}),
        "policy_sha256": sha,
        "versions": versions("torch", "ray"),
        "git": git_commit(),
        "started": earlier.get("started", _now()),
        "updated": _now(),
        "episodes_done": done,
        "episodes_total": spec.total_episodes,
    }


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


def _ordered(spec: SweepSpec, episodes: dict[Key, dict[str, Any]]) -> list[dict[str, Any]]:
    return canonical_order(list(episodes.values()), spec.tasks, spec.methods)


# --- summary ---------------------------------------------------------------------------------


def format_success_counts(spec: SweepSpec, episodes: Sequence[dict[str, Any]]) -> str:
    """The terminal summary of a sweep: :func:`~geoaac_gym.harness.report.format_summary` of
    the spec's tasks and methods (``-``: not run yet, or the same rule as another method on
    that task), less a method that is another's rule on every task (:attr:`SweepSpec.same_rules`).

    >>> spec = SweepSpec("ckpt", ["metaworld/reach-v3"], ["geoaac", "fixed-4"], episodes=2)
    >>> eps = [{"task": "metaworld/reach-v3", "method": "geoaac", "episode": i, "success": s,
    ...         "inferences": 2, "horizons": [8, 4]} for i, s in enumerate((1, 0))]
    >>> print(format_success_counts(spec, eps))
    task                  fixed-4  geoaac
    metaworld/reach-v3    -        50.0 (1/2)
    overall               -        50.0 (1/2)
    inferences / episode  -        2.00
    mean horizon          -        6.00
    """
    from geoaac_gym.harness.report.tables import format_summary

    methods = [m for m in spec.methods if any((t, m) not in spec.same_rules for t in spec.tasks)]
    return format_summary(episodes, spec.tasks, methods)


class SweepProgress:
    """A bar over all episodes of a sweep; postfix: the running success rate of each method.

    Pass :meth:`start` as ``on_start`` and the object itself as ``progress`` of
    :func:`run_sweep`.
    """

    def __init__(self, spec: SweepSpec, *, enabled: bool = True) -> None:
        self.spec = spec
        self.counts = {m: [0, 0] for m in spec.methods}
        self.bar = Progress(spec.total_episodes, "sweep", unit="ep", enabled=enabled)

    def start(self, done: list[dict[str, Any]]) -> None:
        """Count the episodes ``done`` before this run, and write the sweep's
        :func:`sweep_notes` above the bar."""
        for line in sweep_notes(self.spec):
            self.bar.write(line)
        for episode in done:
            self._count(episode)
        self.bar.resume(len(done))  # done before this run: not counted as run now
        self._postfix()

    def _count(self, episode: dict[str, Any]) -> None:
        cell = self.counts[episode["method"]]
        cell[0] += bool(episode["success"])
        cell[1] += 1

    def _postfix(self) -> None:
        self.bar.set_postfix(" ".join(f"{m}={k / n:.0%}" for m, (k, n) in self.counts.items() if n))

    def __call__(self, episode: dict[str, Any]) -> None:
        self._count(episode)
        self._postfix()
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()


def run_sweep_with_bar(
    spec: SweepSpec, run_dir: str | os.PathLike, *, quiet: bool, **kwargs: Any
) -> list[dict[str, Any]]:
    """:func:`run_sweep` behind the CLIs' tqdm bar (running success per method) unless ``quiet``."""
    if quiet:
        return run_sweep(spec, run_dir, **kwargs)
    with contextlib.closing(SweepProgress(spec)) as bar:
        return run_sweep(spec, run_dir, progress=bar, on_start=bar.start, **kwargs)
