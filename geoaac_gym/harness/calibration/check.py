"""``geoaac-gym analyze calibration-check``: does GeoAAC's boundary k50 have something to find?

Issue 16, item 4. Per setting (a policy, a task set, T, which episodes), from N generations
of each of about 100 observations (``docs/calibration.md``, "Calibration check"):

* **k50 of a generation**: :func:`geoaac_gym.geometry.boundary` of its profile Ũ_k (Eq. 5,
  the paper-exact ``geoaac`` selector's), ``k50[o, i]`` (O, N); U_k (Eq. 3) as a secondary;
* **the between-observation share** of k50's variance, the one-way ANOVA's
  η² = SS_B / SS_T = Var_o(k̄_o) / Var_{o,i}(k50) (population variances; the observation is
  the factor, N generations each), with the random-effects ICC(1) beside it
  (:func:`variance_share`);
* **ρ**: for each generation i the Spearman ρ across observations of k50[o, i] with the
  boundary of the observation's reference profile R_k^{(o)}, the prefix variance of all N
  generations (:func:`reference_profile`, :func:`reference_boundaries`), averaged over i,
  with a bootstrap interval over observations (:func:`boundary_correlation`);
* **the verdict** of the pre-registered :data:`CRITERION` (:func:`judge`).

The settings are :data:`SETTINGS`; the observations come from the calibration's rollouts
(:func:`~geoaac_gym.harness.calibration.run.rollout_observations`, ``failed_only`` for the
shift setting), the generations from its noise streams and fidelity gate.

>>> k50 = np.array([[4, 4, 4], [9, 9, 9]])        # constant within each observation
>>> float(variance_share(k50)["eta2"])
1.0
>>> float(variance_share(np.array([[4, 9, 6], [9, 6, 4]]))["eta2"])   # equal means
0.0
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

from geoaac_gym.geometry import EPS, boundary, prefix_geometry, temporal_weights
from geoaac_gym.harness.calibration.analysis import pooled_scale, trace_errors
from geoaac_gym.harness.calibration.run import (
    CalibrationConfig,
    generate,
    jsonable,
    rollout_observations,
)
from geoaac_gym.harness.stats import (
    bootstrap_counts,
    bootstrap_spearman,
    percentile_ci,
    spearman_by_column,
    warnings_ignored,
)
from geoaac_gym.utils.io_utils import atomic_write, write_json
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

#: The pre-registered rule (issue 16, item 4), fixed in docs/calibration.md before any number
#: of the check was computed: the brief's example thresholds.
CRITERION: dict[str, Any] = {
    "min_observations": 30,
    "min_between_share": 0.5,
    "min_rho": 0.3,
    "min_rho_ci_low": 0.1,
    "text": (
        "A setting has within-chunk structure worth a study regime if, with at least 30 "
        "observations kept, (1) the between-observation share of k50's variance (eta^2 = "
        "SS_between / SS_total of the one-way ANOVA over observations, k50 from the profile "
        "U~ of the paper-exact geoaac selector) is >= 0.5, (2) the mean rho over the N "
        "generations (Spearman across observations of one generation's k50 with the k50 of "
        "the observation's N-sample reference profile R_k) is >= 0.3, and (3) the lower end "
        "of rho's 95% bootstrap interval is > 0.1. Fixed before any number of the check was "
        "computed; the baseline is judged by the same rule (it is the study's clean regime "
        "already); secondary numbers (ICC(1), the uncorrected profile U) are not part of it."
    ),
}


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
        suffix = f"@{self.perturbation}" if self.perturbation else ""
        return tuple(t + suffix for t in tasks)


#: The settings of issue 16, item 4: the baseline and (a), (b), (c).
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
    )  # fmt: skip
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
        data = dataclasses.asdict(self)
        data["tasks"], data["settings"] = list(self.tasks), list(self.settings)
        return data

    def calibration_config(self, setting: CheckSetting) -> CalibrationConfig:
        """The calibration's configuration of ``setting``'s rollouts and generations."""
        tasks = setting.tasks(self.tasks)
        return CalibrationConfig(
            setting.policy, tasks, observations=self.observations_per_task * len(tasks),
            samples=self.samples, episodes=self.episodes, rollout_horizon=self.rollout_horizon,
            max_episode_steps=self.max_episode_steps, seed=self.seed, bootstrap=self.bootstrap,
            fidelity_tol=self.fidelity_tol,
        )  # fmt: skip


# --- the statistics (pure, on arrays) --------------------------------------------------------


def _k50_matrix(k50: Any) -> np.ndarray:
    k50 = np.asarray(k50, dtype=np.float64)
    if k50.ndim != 2 or k50.shape[0] < 2 or k50.shape[1] < 2:
        raise ValueError(
            f"k50 must have shape (O, N) with O >= 2 observations and N >= 2 generations, "
            f"got {k50.shape}"
        )
    return k50


def variance_share(k50: Any) -> dict[str, float]:
    """The one-way ANOVA of k50 (O, N) with the observation as the factor.

    Returns ``eta2`` = SS_B / SS_T = Var_o(k̄_o) / Var(k50) (population variances: the share
    of the total variance that lies between the observations' means), ``within_share`` =
    1 − η², the random-effects ``icc1`` = (MS_B − MS_W) / (MS_B + (N − 1)·MS_W) (the
    between variance component's share, without the σ²_W / N that the means carry),
    ``total_variance``, ``between_variance`` (of the means) and ``within_variance`` (the
    mean of the observations' population variances). All NaN when k50 is constant.

    >>> s = variance_share(np.array([[2.0, 4.0], [6.0, 8.0]]))  # means 3, 7; within ±1
    >>> [float(s[k]) for k in ("total_variance", "between_variance", "within_variance", "eta2")]
    [5.0, 4.0, 1.0, 0.8]
    """
    k50 = _k50_matrix(k50)
    obs, count = k50.shape
    means = k50.mean(axis=1)
    between = float(means.var())  # Var_o(k̄_o), population
    within = float(k50.var(axis=1).mean())  # mean over o of the population variance
    total = between + within  # = k50.var(): the law of total variance, balanced design
    ms_between = count * obs * between / (obs - 1)
    ms_within = count * obs * within / (obs * (count - 1))
    nan = math.nan
    denominator = ms_between + (count - 1) * ms_within
    return {
        "eta2": between / total if total > 0 else nan,
        "within_share": within / total if total > 0 else nan,
        "icc1": (ms_between - ms_within) / denominator if denominator > 0 else nan,
        "total_variance": total,
        "between_variance": between,
        "within_variance": within,
    }


def bootstrap_share(k50: Any, counts: np.ndarray) -> np.ndarray:
    """η² of :func:`variance_share` in each bootstrap resample of the observations: (B,).

    ``counts`` (B, O) from :func:`~geoaac_gym.harness.stats.bootstrap_counts`; observation o
    enters resample b ``counts[b, o]`` times with all its N generations.

    >>> k50 = np.array([[2.0, 4.0], [6.0, 8.0], [1.0, 1.0]])
    >>> float(bootstrap_share(k50, np.array([[1, 1, 0]]))[0])   # the first two: 0.8
    0.8
    """
    k50 = _k50_matrix(k50)
    counts = np.asarray(counts, dtype=np.float64)
    if counts.ndim != 2 or counts.shape[1] != k50.shape[0]:
        raise ValueError(f"counts must have shape (B, O={k50.shape[0]}), got {counts.shape}")
    weights = counts / counts.sum(axis=1, keepdims=True)
    means, own = k50.mean(axis=1), k50.var(axis=1)
    grand = weights @ means
    between = weights @ means**2 - grand**2
    within = weights @ own
    total = between + within
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(total > 0, np.maximum(between, 0.0) / total, np.nan)


def generation_boundaries(
    velocities: Any, times: Any = None, *, corrected: bool = True, eps: float = EPS
) -> np.ndarray:
    """k50 of every generation, (...): ``boundary`` of its Ũ_k (``corrected``) or U_k.

    ``velocities`` (..., T, H, D), as the GeoAAC selector reads them (T >= 2).
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.ndim < 3 or velocities.shape[-3] < 2:
        raise ValueError(
            f"velocities must have shape (..., T, H, D) with T >= 2, got {velocities.shape}"
        )
    weights = temporal_weights(velocities.shape[-3]) if corrected else None
    return boundary(prefix_geometry(velocities, times, weights, eps), eps)[0]


def reference_profile(actions: Any, scale: Any = None) -> np.ndarray:
    """R_k^{(o)}: the per-element variance of all N generations' prefixes, (O, H).

    ``actions`` (O, N, H, D) standardised by ``scale`` (D,) (default
    :func:`~geoaac_gym.harness.calibration.analysis.pooled_scale`);
    ``R_k = Σ_i ‖P_i − m̄‖² / ((N − 1)·k·D)``, ``P_i = vec(A_i[:k] / σ)``.

    >>> a = np.array([0.0, 2.0, 4.0, 2.0, 6.0, 0.0]).reshape(1, 3, 2, 1)  # N=3, H=2
    >>> # step 1: {0, 4, 6}, SS = 56/3, R_1 = SS / 2; step 2: {2, 2, 0}, SS = 8/3, R_2 = 64/3 / 4
    >>> np.round(reference_profile(a, np.ones(1)), 6).tolist()
    [[9.333333, 5.333333]]
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 4 or actions.shape[1] < 2:
        raise ValueError(f"actions must have shape (O, N >= 2, H, D), got {actions.shape}")
    count, horizon, dim = actions.shape[1:]
    scale = pooled_scale(actions) if scale is None else np.asarray(scale, dtype=np.float64)
    if scale.shape != (dim,) or not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError(f"scale must hold {dim} positive finite numbers, got {scale!r}")
    standard = actions / scale
    deviation = standard - standard.mean(axis=1, keepdims=True)
    per_step = np.einsum("onhd,onhd->oh", deviation, deviation)  # Σ_i ‖Ã_i,h − m̄_h‖²
    elements = (count - 1) * dim * np.arange(1, horizon + 1, dtype=np.float64)
    return np.cumsum(per_step, axis=-1) / elements


def reference_boundaries(actions: Any, scale: Any = None, eps: float = EPS) -> np.ndarray:
    """k50 of each observation's reference profile :func:`reference_profile`: (O,) ints."""
    return boundary(reference_profile(actions, scale), eps)[0]


def boundary_correlation(k50: Any, reference: Any, counts: np.ndarray) -> dict[str, Any]:
    """ρ = mean_i Spearman_o(k50[o, i], reference[o]) and its bootstrap interval.

    ``k50`` (O, N), ``reference`` (O,), ``counts`` (B, O). Undefined ρ_i (a constant column)
    are left out of the mean (``undefined_generations`` counts them); ``undefined_resamples``
    counts the resamples with no defined ρ_i.

    >>> k50 = np.array([[1, 2], [2, 1], [3, 3]]); ref = np.array([1, 2, 3])
    >>> float(boundary_correlation(k50, ref, np.array([[1, 1, 1]]))["value"])   # (1 + 0.5) / 2
    0.75
    """
    k50 = _k50_matrix(k50)
    reference = np.asarray(reference, dtype=np.float64)
    if reference.shape != k50.shape[:1]:
        raise ValueError(f"reference must have shape ({k50.shape[0]},), got {reference.shape}")
    per_generation = spearman_by_column(k50, reference[:, None])  # (N,)
    with warnings_ignored():
        boot = np.nanmean(bootstrap_spearman(k50, reference[:, None], counts), axis=1)
        value = float(np.nanmean(per_generation))
        spread = float(np.nanstd(per_generation))
    low, high = percentile_ci(boot)
    return {
        "value": value,
        "ci_low": float(low),
        "ci_high": float(high),
        "generation_std": spread,
        "undefined_generations": int(np.isnan(per_generation).sum()),
        "undefined_resamples": int(np.isnan(boot).sum()),
    }


def _histogram(values: np.ndarray, horizon: int) -> list[int]:
    """How often each of 1..H occurs."""
    return np.bincount(np.asarray(values, dtype=np.int64).ravel(), minlength=horizon + 1)[
        1 : horizon + 1
    ].tolist()


def check_traces(
    actions: Any,
    velocities: Any,
    times: Any = None,
    *,
    bootstrap: int = 1000,
    seed: int = 3000,
    eps: float = EPS,
    groups: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """The check's numbers from N generations of O observations.

    ``actions`` (O, N, H, D), ``velocities`` (O, N, T, H, D), ``times`` (T,). Returns, for
    the corrected profile Ũ (``corrected``) and U (``uncorrected``): ``share``
    (:func:`variance_share` with η²'s interval), ``rho`` (:func:`boundary_correlation`), the
    per-observation ``k50`` (O, N), its histogram over 1..H and, with ``groups`` (a label
    per observation: its task), ``within_group``: η² and ρ within each group of at least 3
    observations and their means over the groups (point estimates; no difference between
    the groups' levels can make them). Also ``reference_k50`` (O,), its histogram and the
    pooled ``scale``.
    """
    actions = np.asarray(actions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    if actions.ndim != 4 or velocities.ndim != 5 or velocities.shape[:2] != actions.shape[:2]:
        raise ValueError(
            f"actions (O, N, H, D) and velocities (O, N, T, H, D) must agree, got "
            f"{actions.shape}, {velocities.shape}"
        )
    obs, _, horizon, _ = actions.shape
    if obs < 3:
        raise ValueError(f"a rank correlation across observations needs O >= 3, got O={obs}")
    counts = bootstrap_counts(obs, check_int(bootstrap, "bootstrap", 1), seed)
    scale = pooled_scale(actions)
    reference = reference_boundaries(actions, scale, eps)
    out: dict[str, Any] = {"observations": obs, "samples": int(actions.shape[1])}
    for name, corrected in (("corrected", True), ("uncorrected", False)):
        k50 = generation_boundaries(velocities, times, corrected=corrected, eps=eps)
        low, high = percentile_ci(bootstrap_share(k50, counts))
        out[name] = {
            "share": {
                **variance_share(k50),
                "eta2_ci_low": float(low),
                "eta2_ci_high": float(high),
            },
            "rho": boundary_correlation(k50, reference, counts),
            "k50": k50,
            "k50_histogram": _histogram(k50, horizon),
            "mean_k50": float(k50.mean()),
        }
        if groups is not None:
            out[name]["within_group"] = _within_groups(groups, k50, reference)
    out.update(
        reference_k50=reference,
        reference_k50_histogram=_histogram(reference, horizon),
        scale=scale,
        bootstrap=int(bootstrap),
    )
    return out


def _within_groups(groups: Sequence[Any], k50: np.ndarray, reference: np.ndarray) -> dict:
    """η² and ρ within each group of >= 3 observations, and their means over the groups."""
    labels = list(groups)
    if len(labels) != len(k50):
        raise ValueError(f"groups must label the {len(k50)} observations, got {len(labels)}")
    per_group = {}
    for label in dict.fromkeys(labels):
        rows = np.array([g == label for g in labels])
        if rows.sum() >= 3:
            with warnings_ignored():
                rho = np.nanmean(spearman_by_column(k50[rows], reference[rows, None]))
            per_group[str(label)] = {
                "observations": int(rows.sum()),
                "eta2": variance_share(k50[rows])["eta2"],
                "rho": float(rho),
            }
    with warnings_ignored():
        means = {
            key: float(np.nanmean([g[key] for g in per_group.values()])) if per_group else math.nan
            for key in ("eta2", "rho")
        }
    return {"groups": len(per_group), **means, "per_group": per_group}


def judge(
    observations: int, share: float, rho: dict[str, Any], criterion: dict | None = None
) -> dict:
    """The verdict of ``criterion`` (default :data:`CRITERION`): each condition and ``meets``.

    >>> judge(100, 0.62, {"value": 0.41, "ci_low": 0.2})["meets"]
    True
    >>> judge(100, 0.62, {"value": 0.41, "ci_low": 0.05})["checks"]["rho_ci_low"]
    False
    """
    rule = CRITERION if criterion is None else criterion

    def at_least(value: Any, bound: float, strict: bool = False) -> bool:  # NaN/None: no
        if value is None or not math.isfinite(value):
            return False
        return value > bound if strict else value >= bound

    checks = {
        "observations": observations >= rule["min_observations"],
        "between_share": at_least(share, rule["min_between_share"]),
        "rho": at_least(rho.get("value"), rule["min_rho"]),
        "rho_ci_low": at_least(rho.get("ci_low"), rule["min_rho_ci_low"], strict=True),
    }
    return {"meets": all(checks.values()), "checks": checks}


# --- the run ---------------------------------------------------------------------------------


def with_denoising_steps(policy: Any, steps: int) -> Any:
    """The reference flow policy ``policy`` with its weights in a sampler of T = ``steps``.

    T is a field of :class:`~geoaac_gym.policies.FlowPolicyConfig` that the network reads
    when it samples (no parameter depends on it), so the network is rebuilt from the config
    with ``denoising_steps = steps`` and the same state dict; nothing is retrained.
    """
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


def _setting_policy(setting: CheckSetting, tasks: Sequence[str]) -> tuple[Any, dict[str, Any]]:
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
    parts: dict[str, list[np.ndarray]] = {"actions": [], "velocities": [], "noise": []}
    listed: list[dict[str, Any]] = []
    rollouts: dict[str, list[dict[str, Any]]] = {}
    times = None
    for index, task in enumerate(calib.tasks):
        bar.set_postfix(f"{setting.name} {task}")
        tick = time.perf_counter()
        obs, records, episodes = rollout_observations(
            policy, task, config.observations_per_task, calib, failed_only=setting.failed_only,
            failed_episodes=config.failed_episodes, max_episodes=config.max_episodes,
        )  # fmt: skip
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
    result: dict[str, Any] = {
        "setting": dataclasses.asdict(setting),
        "policy": about,
        "counts": {"observations_requested": config.observations_per_task * len(calib.tasks)},
        "tasks_without_observations": [
            t for t in calib.tasks if not any(o["task"] == t for o in listed)
        ],  # fmt: skip
        "rollouts": rollouts,
    }
    kept_count = 0
    if listed:
        tick = time.perf_counter()
        arrays = {name: np.concatenate(values) for name, values in parts.items()}
        errors = trace_errors(arrays["actions"], arrays["velocities"], times, arrays["noise"])
        kept = errors <= config.fidelity_tol
        timings["fidelity_s"] = time.perf_counter() - tick
        for entry, error, ok in zip(listed, errors, kept, strict=True):
            entry.update(fidelity_error=float(error), refused=not bool(ok))
        kept_count = int(kept.sum())
        result["fidelity"] = {"tol": config.fidelity_tol, "max_error": float(errors.max())}
    result["counts"].update(
        observations_rolled=len(listed), observations_kept=kept_count,
        observations_refused=len(listed) - kept_count,
    )  # fmt: skip
    if kept_count >= 3:
        tick = time.perf_counter()
        stats = check_traces(
            arrays["actions"][kept], arrays["velocities"][kept], times,
            bootstrap=config.bootstrap, seed=config.seed,
            groups=[e["task"] for e, ok in zip(listed, kept, strict=True) if ok],
        )  # fmt: skip
        timings["analysis_s"] = time.perf_counter() - tick
        for name in ("corrected", "uncorrected"):
            part = stats[name]
            result[name] = {
                k: part[k] for k in ("share", "rho", "within_group", "k50_histogram", "mean_k50")
            }
        result["reference_k50_histogram"] = stats["reference_k50_histogram"]
        result["scale"] = stats["scale"]
        corrected = stats["corrected"]
        verdict_share, verdict_rho = corrected["share"]["eta2"], corrected["rho"]
        used = [e for e in listed if not e["refused"]]
        for entry, row, ref in zip(used, corrected["k50"], stats["reference_k50"], strict=True):
            entry.update(reference_k50=int(ref), k50=row.astype(int).tolist())
    else:
        verdict_share, verdict_rho = math.nan, {}
    result["verdict"] = judge(kept_count, verdict_share, verdict_rho)
    result["observations"] = listed
    timings["total_s"] = time.perf_counter() - started
    result["timings"] = timings
    return result


def run_check(
    config: CheckConfig,
    out: str | os.PathLike = DEFAULT_OUT,
    *,
    quiet: bool = True,
    command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run every setting of ``config``; write ``out/check.json`` and ``out/check.md``.

    Returns the content of ``check.json`` (JSON types). The criterion written into it is
    :data:`CRITERION`, fixed before the first run.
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
    atomic_write(out / TABLE_FILE, lambda f: f.write(table.encode()))
    return result


def _number(value: Any, digits: int = 3) -> str:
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
