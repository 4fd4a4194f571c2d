"""``geoaac-gym analyze calibration-check``: does GeoAAC's boundary k50 have something to find?

Per setting of :data:`SETTINGS` (a policy, a task set, T, which episodes), N generations of
each observation of the calibration's rollouts give k50 of every generation, the
between-observation share of its variance and ρ with the boundary of the N-sample reference
profile, judged by the pre-registered :data:`CRITERION` (the statistics:
:mod:`~geoaac_gym.harness.calibration.check_statistics`, importable from here too; the
definitions and results: docs/calibration.md, "Calibration check").
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.harness.calibration.analysis import trace_errors
from geoaac_gym.harness.calibration.check_statistics import (
    CRITERION,
    bootstrap_share,
    boundary_correlation,
    check_traces,
    generation_boundaries,
    judge,
    reference_boundaries,
    reference_profile,
    variance_share,
)
from geoaac_gym.harness.calibration.run import (
    CalibrationConfig,
    generate,
    jsonable,
    rollout_observations,
)
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.utils.io_utils import atomic_write_bytes, write_json
from geoaac_gym.utils.progress import Progress
from geoaac_gym.utils.provenance import git_commit, versions
from geoaac_gym.utils.validation import check_int, check_number

__all__ = [
    "CRITERION",
    "DEFAULT_OUT",
    "FORMAT_VERSION",
    "RESULT_FILE",
    "SETTINGS",
    "TABLE_FILE",
    "CheckConfig",
    "CheckSetting",
    "boundary_correlation",
    "bootstrap_share",
    "check_table",
    "check_traces",
    "generation_boundaries",
    "judge",
    "reference_boundaries",
    "reference_profile",
    "run_check",
    "variance_share",
    "with_denoising_steps",
]

FORMAT_VERSION = 1
DEFAULT_OUT = "results/calibration/check"
RESULT_FILE = "check.json"
TABLE_FILE = "check.md"


# --- the settings ----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CheckSetting:
    """One setting of the check.

    Attributes:
        name: its label in the outputs.
        policy: a bundled policy name or a checkpoint directory.
        perturbation: appended to every task as ``@perturbation`` (``""``: none).
        denoising_steps: T of the sampler (the checkpoint's weights rebuilt with it,
            :func:`with_denoising_steps`); ``None``: the checkpoint's own.
        failed_only: keep only the decisions of episodes that did not succeed.
        description: one line for the table.
    """

    name: str
    policy: str
    perturbation: str = ""
    denoising_steps: int | None = None
    failed_only: bool = False
    description: str = ""

    def tasks(self, tasks: Sequence[str]) -> tuple[str, ...]:
        """``tasks`` with the setting's perturbation appended."""
        suffix = f"@{self.perturbation}" if self.perturbation else ""
        return tuple(t + suffix for t in tasks)


#: The settings of the check: the baseline and (a), (b), (c).
SETTINGS: dict[str, CheckSetting] = {
    s.name: s
    for s in (
        CheckSetting("baseline", "metaworld-mt10", description="metaworld-mt10, MT10 clean, T=8"),
        CheckSetting(
            "multimodal",
            "metaworld-mt10-multimodal",
            description="(a) metaworld-mt10-multimodal, MT10 clean, T=8",
        ),
        CheckSetting(
            "shift-0.3-failed",
            "metaworld-mt10",
            perturbation="shift-0.3",
            failed_only=True,
            description="(b) metaworld-mt10, MT10@shift-0.3, failed episodes only, T=8",
        ),
        CheckSetting(
            "steps-4",
            "metaworld-mt10",
            denoising_steps=4,
            description="(c) metaworld-mt10 with T=4 Euler steps, MT10 clean",
        ),
    )
}


@dataclasses.dataclass(frozen=True)
class CheckConfig:
    """What :func:`run_check` measures.

    Attributes:
        tasks: the unperturbed tasks (a setting may append its perturbation).
        settings: names of :data:`SETTINGS`, in the order they run.
        observations_per_task: observations of each task (fewer where a failed-only
            setting's task runs out of failed decisions).
        samples: N, generations per observation (>= 3).
        episodes: rollouts per task at least.
        failed_episodes: failed-only: run on until this many episodes failed ...
        max_episodes: ... or this many ran.
        rollout_horizon: the rollouts run fixed-h.
        max_episode_steps: the rollouts' episode limit; ``None``: the task's.
        seed: seeds rollouts, generations and bootstrap.
        bootstrap: resamples for the 95 % intervals.
        fidelity_tol: the calibration's gate.

    >>> CheckConfig(("metaworld/reach-v3",), settings=("nonsense",))
    Traceback (most recent call last):
    ...
    ValueError: settings must be names of baseline, multimodal, shift-0.3-failed, steps-4, got ['nonsense']
    """

    tasks: tuple[str, ...]
    settings: tuple[str, ...] = tuple(SETTINGS)
    observations_per_task: int = 10
    samples: int = 32
    episodes: int = 4
    failed_episodes: int = 2
    max_episodes: int = 12
    rollout_horizon: int = 8
    max_episode_steps: int | None = None
    seed: int = 3000
    bootstrap: int = 1000
    fidelity_tol: float = 1e-9

    def __post_init__(self) -> None:
        tasks = self.tasks
        if isinstance(tasks, str) or not isinstance(tasks, Sequence) or not tasks:
            raise ValueError(f"tasks must be a non-empty list of task names, got {tasks!r}")
        if any("@" in t for t in tasks) or len(set(tasks)) != len(tasks):
            raise ValueError(
                f"tasks must be distinct tasks without '@' perturbations (a setting adds its "
                f"own), got {list(tasks)!r}"
            )
        object.__setattr__(self, "tasks", tuple(tasks))
        names = self.settings
        if isinstance(names, str) or not names or any(n not in SETTINGS for n in names):
            raise ValueError(
                f"settings must be names of {', '.join(SETTINGS)}, got {list(names)!r}"
            )
        if len(set(names)) != len(names):
            raise ValueError(f"settings must not repeat a name, got {list(names)!r}")
        object.__setattr__(self, "settings", tuple(names))
        check_int(self.observations_per_task, "observations_per_task", 1)
        check_int(self.samples, "samples", 3)
        check_int(self.episodes, "episodes", 1)
        check_int(self.failed_episodes, "failed_episodes", 1)
        check_int(self.max_episodes, "max_episodes", self.episodes)
        check_int(self.rollout_horizon, "rollout_horizon", 1)
        if self.max_episode_steps is not None:
            check_int(self.max_episode_steps, "max_episode_steps", 1)
        check_int(self.seed, "seed", 0)
        check_int(self.bootstrap, "bootstrap", 1)
        check_number(self.fidelity_tol, "fidelity_tol", 0.0)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable dict (lists for the tuples)."""
        data = dataclasses.asdict(self)
        data["tasks"], data["settings"] = list(self.tasks), list(self.settings)
        return data

    def calibration_config(self, setting: CheckSetting) -> CalibrationConfig:
        """The calibration's configuration of ``setting``'s rollouts and generations."""
        tasks = setting.tasks(self.tasks)
        return CalibrationConfig(
            setting.policy,
            tasks,
            observations=self.observations_per_task * len(tasks),
            samples=self.samples,
            episodes=self.episodes,
            rollout_horizon=self.rollout_horizon,
            max_episode_steps=self.max_episode_steps,
            seed=self.seed,
            bootstrap=self.bootstrap,
            fidelity_tol=self.fidelity_tol,
        )


# --- the run ---------------------------------------------------------------------------------


def with_denoising_steps(policy: ChunkPolicy, steps: int) -> ChunkPolicy:
    """The reference flow policy ``policy`` with its weights in a sampler of T = ``steps``
    (the network rebuilt from its config with ``denoising_steps = steps`` and the same state
    dict; nothing is retrained).

    Raises:
        ValueError: ``policy`` is not a :class:`~geoaac_gym.policies.FlowMatchingPolicy`.
    """
    # T is read when the network samples; no parameter depends on it.
    from geoaac_gym.policies.modeling_flow import FlowActionHead, FlowMatchingPolicy

    steps = check_int(steps, "denoising_steps", 2)
    model = getattr(policy, "model", None)
    if not isinstance(model, FlowActionHead):
        raise ValueError(
            f"denoising_steps can only be overridden on the reference flow policy "
            f"(FlowMatchingPolicy), got {type(policy).__name__}"
        )
    rebuilt = FlowActionHead(dataclasses.replace(model.config, denoising_steps=steps))
    rebuilt.load_state_dict(model.state_dict())
    new = FlowMatchingPolicy(rebuilt.to(model.position.device), task=policy.task)
    new.metadata = dict(getattr(policy, "metadata", {}) or {})
    return new


def _setting_policy(
    setting: CheckSetting, tasks: Sequence[str]
) -> tuple[ChunkPolicy, dict[str, Any]]:
    from geoaac_gym.harness.sweep import check_policy_tasks
    from geoaac_gym.policies.pretrained import fingerprint, load, resolve_checkpoint

    check_policy_tasks(setting.policy, tasks)
    policy = load(setting.policy)
    checkpoint_steps = int(policy.denoising_steps)
    if setting.denoising_steps is not None and setting.denoising_steps != checkpoint_steps:
        policy = with_denoising_steps(policy, setting.denoising_steps)
    about = {
        "name": setting.policy,
        "checkpoint": str(resolve_checkpoint(setting.policy)),
        "config_sha256": fingerprint(setting.policy),
        "chunk_size": int(policy.chunk_size),
        "checkpoint_denoising_steps": checkpoint_steps,
        "denoising_steps": int(policy.denoising_steps),
    }
    return policy, about


def _run_setting(setting: CheckSetting, config: CheckConfig, bar: Progress) -> dict[str, Any]:
    """Rollouts, generations, gate and statistics of one setting."""
    started = time.perf_counter()
    calib = config.calibration_config(setting)
    policy, about = _setting_policy(setting, calib.tasks)
    if config.rollout_horizon > about["chunk_size"]:
        raise ValueError(
            f"rollout_horizon must be in [1, H={about['chunk_size']}], got {config.rollout_horizon}"
        )
    timings = {"rollouts_s": 0.0, "generation_s": 0.0}
    parts, times, listed, rollouts = _setting_traces(policy, setting, config, calib, bar, timings)
    result: dict[str, Any] = {
        "setting": dataclasses.asdict(setting),
        "policy": about,
        "counts": {"observations_requested": config.observations_per_task * len(calib.tasks)},
        "tasks_without_observations": [
            t for t in calib.tasks if not any(o["task"] == t for o in listed)
        ],
        "rollouts": rollouts,
    }
    arrays: dict[str, np.ndarray] = {}
    kept = np.zeros(0, dtype=bool)
    if times is not None:  # some task gave observations
        arrays, kept, result["fidelity"] = _fidelity_gate(
            parts, times, listed, config.fidelity_tol, timings
        )
    kept_count = int(kept.sum())
    result["counts"].update(
        observations_rolled=len(listed),
        observations_kept=kept_count,
        observations_refused=len(listed) - kept_count,
    )
    verdict_share: float = math.nan
    verdict_rho: dict[str, Any] = {}
    if kept_count >= 3:
        verdict_share, verdict_rho = _setting_statistics(
            result, listed, arrays, kept, times, config, timings
        )
    result["verdict"] = judge(kept_count, verdict_share, verdict_rho)
    result["observations"] = listed
    timings["total_s"] = time.perf_counter() - started
    result["timings"] = timings
    return result


def _setting_traces(
    policy: ChunkPolicy,
    setting: CheckSetting,
    config: CheckConfig,
    calib: CalibrationConfig,
    bar: Progress,
    timings: dict[str, float],
) -> tuple[dict[str, list[np.ndarray]], np.ndarray | None, list[dict[str, Any]], dict]:
    """The rollouts and generations of one setting, task by task: the generations' arrays
    (lists, one entry per task with observations), their flow times (``None``: no task gave
    observations), one entry per observation and the rollouts' episodes per task."""
    parts: dict[str, list[np.ndarray]] = {"actions": [], "velocities": [], "noise": []}
    listed: list[dict[str, Any]] = []
    rollouts: dict[str, list[dict[str, Any]]] = {}
    times = None
    for index, task in enumerate(calib.tasks):
        bar.set_postfix(f"{setting.name} {task}")
        tick = time.perf_counter()
        obs, records, episodes = rollout_observations(
            policy,
            task,
            config.observations_per_task,
            calib,
            failed_only=setting.failed_only,
            failed_episodes=config.failed_episodes,
            max_episodes=config.max_episodes,
        )
        timings["rollouts_s"] += time.perf_counter() - tick
        rollouts[task] = episodes
        if len(obs):
            tick = time.perf_counter()
            first = index * config.observations_per_task  # a task's noise streams are fixed
            arrays = generate(policy, task, obs, first, config.samples, config.seed)
            timings["generation_s"] += time.perf_counter() - tick
            if times is not None and not np.array_equal(times, arrays["times"]):
                raise ValueError(f"{task}: the flow times differ between tasks")
            times = arrays["times"]
            for name, values in parts.items():
                values.append(arrays[name])
            listed += [{"index": first + j, "task": task, **r} for j, r in enumerate(records)]
        bar.update(config.observations_per_task)
    return parts, times, listed, rollouts


def _fidelity_gate(
    parts: dict[str, list[np.ndarray]],
    times: np.ndarray,
    listed: list[dict[str, Any]],
    tol: float,
    timings: dict[str, float],
) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, float]]:
    """The generations' arrays joined, which observations pass the gate (each entry of
    ``listed`` gets its error and whether it was refused) and the gate's summary."""
    tick = time.perf_counter()
    arrays = {name: np.concatenate(values) for name, values in parts.items()}
    errors = trace_errors(arrays["actions"], arrays["velocities"], times, arrays["noise"])
    kept = errors <= tol
    timings["fidelity_s"] = time.perf_counter() - tick
    for entry, error, ok in zip(listed, errors, kept, strict=True):
        entry.update(fidelity_error=float(error), refused=not bool(ok))
    return arrays, kept, {"tol": tol, "max_error": float(errors.max())}


def _setting_statistics(
    result: dict[str, Any],
    listed: list[dict[str, Any]],
    arrays: dict[str, np.ndarray],
    kept: np.ndarray,
    times: np.ndarray | None,
    config: CheckConfig,
    timings: dict[str, float],
) -> tuple[float, dict[str, Any]]:
    """The statistics of the kept observations into ``result`` (and each used entry of
    ``listed`` gets its k50s); returns η² and ρ of the corrected profile, for the verdict."""
    tick = time.perf_counter()
    stats = check_traces(
        arrays["actions"][kept],
        arrays["velocities"][kept],
        times,
        bootstrap=config.bootstrap,
        seed=config.seed,
        groups=[e["task"] for e, ok in zip(listed, kept, strict=True) if ok],
    )
    timings["analysis_s"] = time.perf_counter() - tick
    for name in ("corrected", "uncorrected"):
        part = stats[name]
        result[name] = {
            k: part[k] for k in ("share", "rho", "within_group", "k50_histogram", "mean_k50")
        }
    result["reference_k50_histogram"] = stats["reference_k50_histogram"]
    result["scale"] = stats["scale"]
    corrected = stats["corrected"]
    used = [e for e in listed if not e["refused"]]
    for entry, row, ref in zip(used, corrected["k50"], stats["reference_k50"], strict=True):
        entry.update(reference_k50=int(ref), k50=row.astype(int).tolist())
    return corrected["share"]["eta2"], corrected["rho"]


def run_check(
    config: CheckConfig,
    out: str | os.PathLike = DEFAULT_OUT,
    *,
    quiet: bool = True,
    command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run every setting of ``config``; write ``out/check.json`` and ``out/check.md``.

    Returns:
        The content of ``check.json`` (JSON types), :data:`CRITERION` included.
    """
    if not isinstance(config, CheckConfig):
        raise ValueError(f"config must be a CheckConfig, got {type(config).__name__}")
    started = time.perf_counter()
    total = config.observations_per_task * len(config.tasks) * len(config.settings)
    results = {}
    with Progress(total, "calibration check", unit="obs", enabled=not quiet) as bar:
        for name in config.settings:
            results[name] = _run_setting(SETTINGS[name], config, bar)
    result = jsonable(
        {
            "format": FORMAT_VERSION,
            "command": list(sys.argv if command is None else command),
            "config": config.to_dict(),
            "criterion": CRITERION,
            "git": git_commit(),
            "versions": versions("torch", "scipy"),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "settings": results,
            "timings": {"total_s": time.perf_counter() - started},
        }
    )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / RESULT_FILE, result)
    table = check_table(result)
    atomic_write_bytes(out / TABLE_FILE, table.encode())
    return result


def _number(value: float | None, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def check_table(result: dict[str, Any]) -> str:
    """The markdown table of a ``check.json``: one row per setting."""
    lines = [
        "| setting | policy, T | observations kept (of requested) | between-share η² [95 % CI] "
        "| ICC(1) | ρ [95 % CI] | meets criterion | wall time | within-task η² / ρ |",
        "| --- | --- | ---: | --- | ---: | --- | --- | ---: | --- |",
    ]
    for name, s in result["settings"].items():
        counts, verdict = s["counts"], s["verdict"]
        share = s.get("corrected", {}).get("share", {})
        rho = s.get("corrected", {}).get("rho", {})
        within = s.get("corrected", {}).get("within_group", {})
        failed = [c for c, ok in verdict["checks"].items() if not ok]
        lines.append(
            f"| `{name}` | {s['policy']['name']}, T={s['policy']['denoising_steps']} "
            f"| {counts['observations_kept']} ({counts['observations_requested']}) "
            f"| {_number(share.get('eta2'))} [{_number(share.get('eta2_ci_low'))}, "
            f"{_number(share.get('eta2_ci_high'))}] | {_number(share.get('icc1'))} "
            f"| {_number(rho.get('value'))} [{_number(rho.get('ci_low'))}, "
            f"{_number(rho.get('ci_high'))}] "
            f"| {'yes' if verdict['meets'] else 'no (' + ', '.join(failed) + ')'} "
            f"| {s['timings']['total_s']:.0f} s "
            f"| {_number(within.get('eta2'))} / {_number(within.get('rho'))} |"
        )
    lines.append("")
    lines.append(f"Criterion (pre-registered): {result['criterion']['text']}")
    lines.append("")
    lines.append(
        "k50 from the profile U~ (the paper-exact geoaac selector's); within-task: the same "
        "statistics within each task, averaged over the tasks (secondary, point estimates)."
    )
    lines.append("")
    lines.append(f"Total wall time {result['timings']['total_s']:.0f} s.")
    return "\n".join(lines) + "\n"
