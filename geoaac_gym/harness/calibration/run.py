"""Running the calibration: the configuration, the rollouts (through the one rollout loop,
:func:`geoaac_gym.harness.evaluation.rollout`), the generations, the per-task trace cache,
the fidelity gate and :func:`run_calibration`, which writes ``calibration.json``.

>>> observations_per_task(7, 3)
[3, 2, 2]
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from geoaac_gym.harness.calibration.analysis import analyze_traces, trace_errors
from geoaac_gym.harness.calibration.figures import write_figures
from geoaac_gym.harness.stats import scipy_rankdata
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.policies.pretrained import policy_name
from geoaac_gym.utils.io_utils import atomic_write, write_json
from geoaac_gym.utils.progress import Progress
from geoaac_gym.utils.provenance import git_commit, versions
from geoaac_gym.utils.validation import check_int, check_number

if TYPE_CHECKING:
    from geoaac_gym.harness.episode_records import EpisodeRecord

__all__ = [
    "CACHE_DIR",
    "DEFAULT_OUT",
    "FORMAT_VERSION",
    "GENERATION_TAG",
    "RESULT_FILE",
    "CalibrationConfig",
    "cache_key",
    "generate",
    "generation_rngs",
    "jsonable",
    "load_task",
    "observations_per_task",
    "rollout_observations",
    "run_calibration",
    "save_task",
    "select_decisions",
    "task_file",
]

#: Version of ``calibration.json`` and of the trace cache.
FORMAT_VERSION = 1
DEFAULT_OUT = "results/calibration"
RESULT_FILE = "calibration.json"
CACHE_DIR = "cache"
#: SeedSequence tag of the generation noise: a stream of its own.
GENERATION_TAG = 0xCA1B


# --- the configuration -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """What :func:`run_calibration` measures.

    Attributes:
        policy: a bundled policy name or a checkpoint directory.
        tasks: the tasks the observations come from (e.g. ``suite_tasks("metaworld-mt10")``).
        observations: O, spread evenly over ``tasks`` (the first tasks take the remainder).
        samples: N, generations per observation (>= 3: the leave-one-out variance needs two
            others).
        episodes: rollouts per task at least (more run if they hold too few decisions).
        rollout_horizon: the rollouts execute this many actions of each chunk (fixed-h).
        max_episode_steps: the rollouts' episode limit; ``None``: the task's.
        seed: seeds the rollouts (as ``evaluate(seed=...)``), the generations and the bootstrap.
        bootstrap: resamples for the 95 % intervals.
        fidelity_tol: the gate: max abs error of a re-integrated chunk.

    >>> CalibrationConfig("metaworld-mt10", ["metaworld/reach-v3"], observations=2)
    Traceback (most recent call last):
    ...
    ValueError: observations must be an integer >= 3, got 2
    """

    policy: str
    tasks: tuple[str, ...]
    observations: int = 200
    samples: int = 32
    episodes: int = 4
    rollout_horizon: int = 8
    max_episode_steps: int | None = None
    seed: int = 3000
    bootstrap: int = 1000
    fidelity_tol: float = 1e-9

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy", policy_name(self.policy))
        if isinstance(self.tasks, str) or not isinstance(self.tasks, Sequence) or not self.tasks:
            raise ValueError(f"tasks must be a non-empty list of task names, got {self.tasks!r}")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks must not repeat a name, got {list(self.tasks)!r}")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        check_int(self.observations, "observations", 3)
        if self.observations < len(self.tasks):
            raise ValueError(
                f"observations must be at least the number of tasks ({len(self.tasks)}), one "
                f"per task, got {self.observations!r}"
            )
        check_int(self.samples, "samples", 3)
        check_int(self.episodes, "episodes", 1)
        check_int(self.rollout_horizon, "rollout_horizon", 1)
        if self.max_episode_steps is not None:
            check_int(self.max_episode_steps, "max_episode_steps", 1)
        check_int(self.seed, "seed", 0)
        check_int(self.bootstrap, "bootstrap", 1)
        check_number(self.fidelity_tol, "fidelity_tol", 0.0)

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["tasks"] = list(self.tasks)
        return data

    def generation_settings(self) -> dict[str, Any]:
        """The settings the traces depend on (the cache key), besides the checkpoint."""
        data = self.to_dict()
        for analysis_only in ("bootstrap", "fidelity_tol"):
            del data[analysis_only]
        return data


def observations_per_task(total: int, tasks: int) -> list[int]:
    """``total`` observations shared by ``tasks`` tasks as evenly as possible.

    >>> observations_per_task(200, 10)[:2], observations_per_task(7, 3)
    ([20, 20], [3, 2, 2])
    """
    base, extra = divmod(check_int(total, "total", 1), check_int(tasks, "tasks", 1))
    return [base + (i < extra) for i in range(tasks)]


def select_decisions(lengths: Sequence[int], count: int) -> list[tuple[int, int]]:
    """``count`` (episode, decision) pairs spread over episodes of ``lengths`` decisions.

    The quota goes round robin to the episodes that still have decisions left; an episode
    with L decisions and quota q gives decisions ``⌊(j + ½)·L / q⌋``, j = 0..q−1 (distinct,
    since L / q >= 1): early, middle and late phases alike.

    >>> select_decisions([9, 2, 20], 7)
    [(0, 1), (0, 4), (0, 7), (1, 0), (1, 1), (2, 5), (2, 15)]
    """
    lengths = [check_int(n, "lengths[]", 1) for n in lengths]
    count = check_int(count, "count", 0)
    if count > sum(lengths):
        raise ValueError(f"count {count} exceeds the {sum(lengths)} decisions of the episodes")
    quota = [0] * len(lengths)
    left = count
    while left:
        for e, length in enumerate(lengths):
            if left and quota[e] < length:
                quota[e] += 1
                left -= 1
    return [
        (e, math.floor((j + 0.5) * length / q))
        for e, (length, q) in enumerate(zip(lengths, quota, strict=True))
        for j in range(q)
    ]


def generation_rngs(seed: int, observation: int, samples: int) -> list[np.random.Generator]:
    """The N noise generators of observation ``observation``: ``SeedSequence([seed, 0xCA1B, o, i])``."""
    return [
        np.random.default_rng(np.random.SeedSequence([seed, GENERATION_TAG, observation, i]))
        for i in range(samples)
    ]


# --- collecting the traces -------------------------------------------------------------------


def rollout_observations(
    policy: ChunkPolicy,
    task: str,
    count: int,
    config: CalibrationConfig,
    *,
    failed_only: bool = False,
    failed_episodes: int = 2,
    max_episodes: int = 12,
) -> tuple[np.ndarray, list[dict[str, Any]], list[dict[str, Any]]]:
    """Seeded fixed-horizon rollouts of ``task`` and ``count`` of their decisions' observations.

    The episodes are those of ``evaluate(policy, task, f"fixed-{h}", seed=config.seed)``, run
    by :func:`~geoaac_gym.harness.evaluation.rollout`: at least ``config.episodes``, more while
    they hold fewer than ``count`` decisions.

    Args:
        failed_only: keep only the decisions of episodes that did not succeed; episodes run
            on while fewer than ``failed_episodes`` failed or the failed ones hold fewer than
            ``count`` decisions, ``max_episodes`` at most (fewer observations, or none, come
            back when they run out).

    Returns:
        (obs (count, obs_dim), one dict per chosen decision, one dict per episode).
    """
    from geoaac_gym.harness.evaluation import rollout

    check_int(failed_episodes, "failed_episodes", 1)
    check_int(max_episodes, "max_episodes", 1)
    seen: dict[int, list[np.ndarray]] = {}
    failed: dict[int, int] = {}  # failed episode -> its decisions

    def observe(episode: int, obs: np.ndarray, info: dict[str, Any]) -> None:
        seen.setdefault(episode, []).append(obs)

    def finished(record: EpisodeRecord) -> None:  # as each episode ends, before the next is drawn
        if not record.success:
            failed[record.episode] = record.inferences

    def episodes() -> Iterator[int]:  # drawn after the previous episode ended
        index = 0
        while index < config.episodes or sum(map(len, seen.values())) < count:
            yield index
            index += 1

    def failed_first() -> Iterator[int]:
        index = 0
        while index < max_episodes and (
            index < config.episodes or len(failed) < failed_episodes or sum(failed.values()) < count
        ):
            yield index
            index += 1

    result = rollout(
        policy,
        task,
        f"fixed-{config.rollout_horizon}",
        failed_first() if failed_only else episodes(),
        seed=config.seed,
        max_episode_steps=config.max_episode_steps,
        observer=observe,
        progress=finished,
    )
    rows = [
        {
            "episode": r.episode,
            "seed": r.seed,
            "decisions": r.inferences,
            "length": r.length,
            "success": r.success,
        }
        for r in result.records
    ]
    obs, records = _chosen_decisions(rows, seen, count, failed_only)
    return obs, records, rows


def _chosen_decisions(
    rows: list[dict[str, Any]], seen: dict[int, list[np.ndarray]], count: int, failed_only: bool
) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """The observations of :func:`select_decisions` over the episodes ``rows`` (those that
    failed, with ``failed_only``) and one dict per chosen decision."""
    used = [row for row in rows if not (failed_only and row["success"])]
    observations = [seen[row["episode"]] for row in used]
    lengths = [len(o) for o in observations]
    chosen = select_decisions(lengths, min(count, sum(lengths)) if failed_only else count)
    records = [
        {
            "episode": used[e]["episode"],
            "episode_seed": used[e]["seed"],
            "decision": d,
            "decisions_in_episode": used[e]["decisions"],
            "phase": d / max(1, used[e]["decisions"] - 1),
        }
        for e, d in chosen
    ]
    obs = [observations[e][d] for e, d in chosen]
    if not obs:  # failed_only and no episode failed
        return np.empty((0, *np.shape(seen[rows[0]["episode"]][0]))), records
    return np.stack(obs), records


def generate(
    policy: ChunkPolicy,
    task: str,
    obs: np.ndarray,
    first_index: int,
    samples: int,
    seed: int,
    on_observation: Callable[[], None] | None = None,
) -> dict[str, np.ndarray]:
    """N generations of each observation: actions, velocities, noise (O, N, ...), times (T,)."""
    task_arg = task if policy.tasks else None
    parts: dict[str, list[np.ndarray]] = {"actions": [], "velocities": [], "noise": []}
    times = None
    for j, row in enumerate(obs):
        batch = policy.predict_batch(
            np.repeat(row[None], samples, axis=0),
            tasks=task_arg,
            rngs=generation_rngs(seed, first_index + j, samples),
        )
        for name, values in parts.items():
            values.append(getattr(batch, name))
        row_times = batch.flow_times()
        if not (row_times == row_times[0]).all():
            raise ValueError(f"{task}: the generations of one observation have different times")
        if times is not None and not np.array_equal(times, row_times[0]):
            raise ValueError(f"{task}: the flow times differ between observations")
        times = np.array(row_times[0])
        if on_observation is not None:
            on_observation()
    if times is None:
        raise ValueError(f"{task}: generate needs at least one observation, got none")
    arrays = {name: np.stack(values) for name, values in parts.items()}
    arrays["times"] = times
    return arrays


def cache_key(config: CalibrationConfig, fingerprint: str) -> str:
    """The cache folder's name: a hash of the generation settings and the checkpoint's
    fingerprint (not of where the checkpoint was read from)."""
    settings = {"format": FORMAT_VERSION, "policy_sha256": fingerprint}
    settings.update(config.generation_settings())
    settings["policy"] = None
    text = json.dumps(settings, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def task_file(directory: Path, index: int, task: str) -> Path:
    """The cache file of the ``index``-th task: ``NN-<task>.npz``."""
    return directory / f"{index:02d}-{re.sub(r'[^A-Za-z0-9._-]+', '_', task)}.npz"


def save_task(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    """Write a task's traces and their ``meta`` (JSON) to the cache file ``path`` atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(
        path, lambda f: np.savez(f, allow_pickle=False, meta=np.array(json.dumps(meta)), **arrays)
    )


def load_task(path: Path, expected: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict] | None:
    """The cached traces of a task if the file is whole and was made for ``expected``."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: data[k] for k in ("obs", "actions", "velocities", "noise", "times")}
    except (OSError, KeyError, ValueError, EOFError):
        return None
    if any(meta.get(k) != v for k, v in expected.items()):
        return None
    return arrays, meta


def jsonable(value: Any) -> Any:
    """Arrays to lists, NumPy scalars to Python, NaN/inf to ``None`` (valid JSON)."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


# --- the run ---------------------------------------------------------------------------------


def run_calibration(
    config: CalibrationConfig,
    out: str | os.PathLike = DEFAULT_OUT,
    *,
    quiet: bool = True,
    command: Sequence[str] | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Collect (or load from the cache) the traces of ``config``, analyse them, write ``out``.

    Returns:
        The content of ``out/calibration.json`` (JSON types).

    Raises:
        ValueError: a missing checkpoint, a task the policy does not know, a rollout horizon
            outside [1, H], or fewer than 3 observations passing the fidelity gate.
    """
    if not isinstance(config, CalibrationConfig):
        raise ValueError(f"config must be a CalibrationConfig, got {type(config).__name__}")
    started = time.perf_counter()
    policy, about = _load_policy(config)
    out = Path(out)
    key = cache_key(config, about["config_sha256"])
    cache = out / CACHE_DIR / key
    timings = {"rollouts_s": 0.0, "generation_s": 0.0}
    per_task, cached = _collect(policy, config, cache, key, timings, quiet)

    tick = time.perf_counter()
    traces = _gated_traces(per_task, config)
    timings["fidelity_s"] = time.perf_counter() - tick
    tick = time.perf_counter()
    kept = traces["kept"]
    analysis = analyze_traces(
        traces["actions"][kept],
        traces["velocities"][kept],
        traces["times"],
        bootstrap=config.bootstrap,
        seed=config.seed,
        groups=[e["task"] for e, ok in zip(traces["listed"], kept, strict=True) if ok],
    )
    timings["analysis_s"] = time.perf_counter() - tick
    cache_info = {"key": key, "directory": str(cache), "tasks_loaded": cached}
    result = _result(config, about, command, cache_info, per_task, traces, analysis)
    result["timings"] = timings
    result = jsonable(result)
    out.mkdir(parents=True, exist_ok=True)
    if plots:
        tick = time.perf_counter()
        result["figures"] = {k: str(p) for k, p in write_figures(result, out).items()}
        timings["plots_s"] = time.perf_counter() - tick
    timings["total_s"] = time.perf_counter() - started
    result["timings"] = jsonable(timings)
    write_json(out / RESULT_FILE, result)
    return result


def _load_policy(config: CalibrationConfig) -> tuple[ChunkPolicy, dict[str, Any]]:
    """The policy of ``config``, checked against its tasks and horizon, and what the result
    says about it."""
    from geoaac_gym.harness.sweep import check_policy_tasks
    from geoaac_gym.policies.pretrained import fingerprint, load, resolve_checkpoint

    checkpoint = resolve_checkpoint(config.policy)
    policy_sha = fingerprint(config.policy)
    policy = load(config.policy)
    check_policy_tasks(policy, config.tasks)
    horizon = int(policy.chunk_size)
    if config.rollout_horizon > horizon:
        raise ValueError(
            f"rollout_horizon must be in [1, H={horizon}] (the policy's chunk), got "
            f"{config.rollout_horizon!r}"
        )
    about = {
        "name": config.policy,
        "checkpoint": str(checkpoint),
        "config_sha256": policy_sha,
        "chunk_size": horizon,
    }
    return policy, about


def _collect(
    policy: ChunkPolicy,
    config: CalibrationConfig,
    cache: Path,
    key: str,
    timings: dict[str, float],
    quiet: bool,
) -> tuple[list[tuple[dict[str, np.ndarray], dict[str, Any]]], list[str]]:
    """Every task's traces, from the cache or rolled out, generated and cached now:
    ([(arrays, meta)] in task order, the tasks loaded from the cache)."""
    quotas = observations_per_task(config.observations, len(config.tasks))
    offsets = np.concatenate([[0], np.cumsum(quotas)[:-1]]).astype(int).tolist()
    cached: list[str] = []
    per_task: list[tuple[dict[str, np.ndarray], dict[str, Any]]] = []
    with Progress(config.observations, "calibration", unit="obs", enabled=not quiet) as bar:
        for index, task in enumerate(config.tasks):
            path = task_file(cache, index, task)
            expected = {"key": key, "task": task, "first_index": offsets[index]}
            bar.set_postfix(task)
            loaded = load_task(path, expected)
            if loaded is not None:
                cached.append(task)
                per_task.append(loaded)
                bar.update(quotas[index])
                continue
            tick = time.perf_counter()
            obs, records, episodes = rollout_observations(policy, task, quotas[index], config)
            timings["rollouts_s"] += time.perf_counter() - tick
            tick = time.perf_counter()
            arrays = generate(
                policy, task, obs, offsets[index], config.samples, config.seed, bar.update
            )
            timings["generation_s"] += time.perf_counter() - tick
            arrays["obs"] = obs
            meta = {**expected, "records": records, "episodes": episodes}
            save_task(path, arrays, meta)
            per_task.append((arrays, meta))
    return per_task, cached


def _gated_traces(
    per_task: list[tuple[dict[str, np.ndarray], dict[str, Any]]], config: CalibrationConfig
) -> dict[str, Any]:
    """All tasks' traces, each observation's fidelity error and whether it passed the gate:
    ``actions``, ``velocities``, ``times``, ``errors``, ``kept``, ``listed`` (one entry per
    observation), ``refused``."""
    actions = np.concatenate([a["actions"] for a, _ in per_task])
    velocities = np.concatenate([a["velocities"] for a, _ in per_task])
    noise = np.concatenate([a["noise"] for a, _ in per_task])
    times = per_task[0][0]["times"]
    if any(not np.array_equal(a["times"], times) for a, _ in per_task):
        raise ValueError("the flow times of the tasks' traces differ")
    errors = trace_errors(actions, velocities, times, noise)
    listed: list[dict[str, Any]] = []
    for (_, meta), task in zip(per_task, config.tasks, strict=True):
        for j, record in enumerate(meta["records"]):
            listed.append({"index": meta["first_index"] + j, "task": task, **record})
    kept = errors <= config.fidelity_tol
    for entry, error, ok in zip(listed, errors, kept, strict=True):
        entry["fidelity_error"] = float(error)
        entry["refused"] = not bool(ok)
    refused = [
        {"index": e["index"], "task": e["task"], "fidelity_error": e["fidelity_error"]}
        for e in listed
        if e["refused"]
    ]
    if kept.sum() < 3:
        raise ValueError(
            f"only {int(kept.sum())} of {len(kept)} observations passed the fidelity gate "
            f"(fidelity_tol={config.fidelity_tol}, max error {errors.max():.3g}); need 3"
        )
    return {
        "actions": actions,
        "velocities": velocities,
        "times": times,
        "errors": errors,
        "kept": kept,
        "listed": listed,
        "refused": refused,
    }


def _result(
    config: CalibrationConfig,
    about: dict[str, Any],
    command: Sequence[str] | None,
    cache: dict[str, Any],
    per_task: list[tuple[dict[str, np.ndarray], dict[str, Any]]],
    traces: dict[str, Any],
    analysis: dict[str, Any],
) -> dict[str, Any]:
    """The content of ``calibration.json`` (before the timings and the figures)."""
    actions, velocities, errors, kept = (
        traces["actions"],
        traces["velocities"],
        traces["errors"],
        traces["kept"],
    )
    steps = int(velocities.shape[2])
    quotas = observations_per_task(config.observations, len(config.tasks))
    return {
        "format": FORMAT_VERSION,
        "command": list(sys.argv if command is None else command),
        "config": config.to_dict(),
        "policy": {**about, "denoising_steps": steps, "action_dim": int(actions.shape[-1])},
        "git": git_commit(),
        "versions": versions("torch", "scipy", "matplotlib"),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "rank_method": "scipy.stats.rankdata" if scipy_rankdata() else "numpy average_ranks",
        "cache": cache,
        "k": list(range(1, about["chunk_size"] + 1)),
        "t": list(range(steps - 1)),
        "flow_times": traces["times"],
        "counts": {
            "observations_requested": config.observations,
            "observations_used": int(kept.sum()),
            "observations_refused": len(traces["refused"]),
            "generations_used": int(kept.sum()) * config.samples,
            "per_task": dict(zip(config.tasks, quotas, strict=True)),
        },
        "fidelity": {
            "tol": config.fidelity_tol,
            "max_error": float(errors.max()),
            "max_error_kept": float(errors[kept].max()),
            "refused": traces["refused"],
        },
        **{k: v for k, v in analysis.items() if k not in ("observations", "samples")},
        "rollouts": {
            task: meta["episodes"] for (_, meta), task in zip(per_task, config.tasks, strict=True)
        },
        "observations": traces["listed"],
    }
