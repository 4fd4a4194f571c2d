"""Per-method numbers of a run, pooled over tasks: success and cost (:func:`method_summaries`),
the position against the fixed-horizon front (:func:`pareto_positions`), horizons per motion
primitive (:func:`primitive_horizons`) and a typical episode (:func:`horizon_episode`).
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from geoaac_gym.harness.report.records import label_specs, method_specs
from geoaac_gym.harness.report.taxonomy import method_order, run_tasks, samples_per_decision
from geoaac_gym.harness.stats import wilson_interval
from geoaac_gym.selectors import MethodSpec

__all__ = [
    "horizon_episode",
    "horizon_histogram",
    "method_summaries",
    "pareto_positions",
    "primitive_horizons",
    "success_cell",
]


def success_cell(successes: int, n: int) -> dict[str, Any]:
    """``{"successes", "n", "rate", "ci95"}`` (the Wilson 95 % interval; rate NaN if n is 0)."""
    return {
        "successes": successes,
        "n": n,
        "rate": successes / n if n else float("nan"),
        "ci95": wilson_interval(successes, n),
    }


def horizon_histogram(horizons: Iterable[int], max_horizon: int) -> list[int]:
    """Counts of the horizons ``1..max_horizon`` (index ``h - 1``).

    >>> horizon_histogram([1, 3, 3, 4], 4)
    [1, 0, 2, 1]
    """
    counts = [0] * max_horizon
    for h in horizons:
        if not 1 <= h <= max_horizon:
            raise ValueError(f"horizon {h} outside [1, {max_horizon}]")
        counts[h - 1] += 1
    return counts


def _max_horizon(episodes: Sequence[dict[str, Any]]) -> int:
    return max((h for e in episodes for h in e["horizons"]), default=1)


def method_summaries(
    episodes: Sequence[dict[str, Any]],
    max_horizon: int | None = None,
    *,
    specs: Mapping[str, MethodSpec] | None = None,
) -> dict[str, dict[str, Any]]:
    """Per method (report order), pooled over tasks: success and what it cost.

    Returns:
        ``{method: summary}``: ``episodes``, ``successes``, ``rate``, ``ci95``,
        ``mean_inferences`` (policy calls per episode), ``samples_per_decision``,
        ``mean_samples`` (policy samples per episode), ``mean_policy_seconds`` (over the
        ``policy_seconds_episodes`` records that carry it; ``None`` when none does),
        ``mean_length`` (NaN if not recorded), ``decisions``, ``mean_horizon``,
        ``median_horizon``, ``adaptive`` (whether its horizons vary) and
        ``horizon_histogram`` (counts of ``1..max_horizon``, default the largest horizon in
        ``episodes``).
    """
    max_horizon = _max_horizon(episodes) if max_horizon is None else max_horizon
    specs = method_specs(episodes) if specs is None else specs
    out = {}
    for method in method_order((e["method"] for e in episodes), specs=specs):
        mine = [e for e in episodes if e["method"] == method]
        horizons = [h for e in mine for h in e["horizons"]]
        lengths = [e["length"] for e in mine if "length" in e]
        successes = sum(e["success"] for e in mine)
        timed = [float(e["policy_seconds"]) for e in mine if e.get("policy_seconds") is not None]
        mean_inferences = statistics.fmean(e["inferences"] for e in mine)
        samples = samples_per_decision(specs[method])
        out[method] = {
            **success_cell(successes, len(mine)),
            "episodes": len(mine),
            "mean_inferences": mean_inferences,
            "samples_per_decision": samples,
            "mean_samples": samples * mean_inferences,
            "mean_policy_seconds": statistics.fmean(timed) if timed else None,
            "policy_seconds_episodes": len(timed),
            "mean_length": statistics.fmean(lengths) if lengths else float("nan"),
            "decisions": len(horizons),
            "mean_horizon": statistics.fmean(horizons) if horizons else float("nan"),
            "median_horizon": float(statistics.median(horizons)) if horizons else float("nan"),
            "adaptive": len(set(horizons)) > 1,
            "horizon_histogram": horizon_histogram(horizons, max_horizon),
        }
    return out


def pareto_positions(
    summaries: dict[str, dict[str, Any]], *, specs: Mapping[str, MethodSpec] | None = None
) -> dict[str, dict[str, Any]]:
    """Where each adaptive method lies against the fixed-horizon trade-off (cost-benefit plot).

    The ``rival`` of an adaptive method M is the most successful fixed horizon that costs
    (inferences per episode) no more than M: M is ``"above"`` the front if it beats the rival
    (or none is as cheap), ``"on"`` it on a tie, else ``"below"``. Point estimates.

    >>> s = {"fixed-4": {"mean_inferences": 20.0, "rate": 0.9, "adaptive": False},
    ...      "fixed-8": {"mean_inferences": 10.0, "rate": 0.8, "adaptive": False},
    ...      "geoaac": {"mean_inferences": 12.0, "rate": 0.85, "adaptive": True}}
    >>> pareto_positions(s)["geoaac"]["position"], pareto_positions(s)["geoaac"]["rival"]
    ('above', 'fixed-8')
    """
    kinds = label_specs(summaries, specs)
    fixed = {m: v for m, v in summaries.items() if kinds[m].kind.is_fixed}
    out = {}
    for method, summary in summaries.items():
        if kinds[method].kind.is_fixed or not summary.get("adaptive"):
            continue
        cheaper = {
            m: v for m, v in fixed.items() if v["mean_inferences"] <= summary["mean_inferences"]
        }
        rival = max(
            cheaper,
            key=lambda m: (cheaper[m]["rate"], -cheaper[m]["mean_inferences"]),
            default=None,
        )
        if rival is None or summary["rate"] > cheaper[rival]["rate"]:
            position = "above"
        elif summary["rate"] == cheaper[rival]["rate"]:
            position = "on"
        else:
            position = "below"
        out[method] = {
            "position": position,
            "rival": rival,
            "rival_rate": None if rival is None else cheaper[rival]["rate"],
            "rival_inferences": None if rival is None else cheaper[rival]["mean_inferences"],
        }
    return out


def primitive_horizons(
    episodes: Sequence[dict[str, Any]], *, specs: Mapping[str, MethodSpec] | None = None
) -> dict[str, dict[str, dict[str, Any]]]:
    """Mean horizon per motion primitive and adaptive method: ``{method: {primitive: stats}}``.

    From the episodes' ``phases`` (:mod:`geoaac_gym.harness.phases`); episodes without them
    and fixed horizons are left out. Stats: ``decisions``, ``share`` (of the method's
    labelled decisions), ``mean_horizon`` and ``sem`` (its standard error).

    >>> eps = [{"method": "geoaac", "horizons": [4, 12, 8], "phases": ["align", "reach", "reach"]}]
    >>> primitive_horizons(eps)["geoaac"]["reach"]["mean_horizon"]
    10.0
    """
    specs = method_specs(episodes) if specs is None else specs
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for method in method_order((e["method"] for e in episodes), specs=specs):
        if specs[method].kind.is_fixed:
            continue
        by_phase: dict[str, list[int]] = {}
        for e in episodes:
            phases = e.get("phases") or []
            if e["method"] != method or len(phases) != len(e["horizons"]):
                continue
            for phase, h in zip(phases, e["horizons"], strict=True):
                by_phase.setdefault(phase, []).append(h)
        if by_phase:
            out[method] = _phase_stats(by_phase)
    return out


def _phase_stats(by_phase: dict[str, list[int]]) -> dict[str, dict[str, Any]]:
    """The stats of :func:`primitive_horizons` of one method's horizons by primitive."""
    from geoaac_gym.harness.phases import PRIMITIVES

    total = sum(len(v) for v in by_phase.values())
    order = [p for p in PRIMITIVES if p in by_phase] + sorted(set(by_phase) - set(PRIMITIVES))
    return {
        phase: {
            "decisions": len(by_phase[phase]),
            "share": len(by_phase[phase]) / total,
            "mean_horizon": statistics.fmean(by_phase[phase]),
            "sem": (
                statistics.stdev(by_phase[phase]) / math.sqrt(len(by_phase[phase]))
                if len(by_phase[phase]) > 1
                else float("nan")
            ),
        }
        for phase in order
    }


def horizon_episode(
    episodes: Sequence[dict[str, Any]], methods: Sequence[str]
) -> tuple[str, int, dict[str, dict[str, Any]]] | None:
    """A typical episode all ``methods`` ran: ``(task, episode, {method: record})`` of the
    common episode whose mean length is nearest the median (the first on ties; a missing
    length counts as 0), or ``None``."""
    by_key = {(e["task"], e["method"], e["episode"]): e for e in episodes}
    common = []
    for task in run_tasks(episodes):
        ids = None
        for m in methods:
            mine = {i for (t, mm, i) in by_key if t == task and mm == m}
            ids = mine if ids is None else ids & mine
        common += [(task, i) for i in sorted(ids or ())]
    if not common:
        return None
    means = [
        statistics.fmean(by_key[(t, m, i)].get("length", 0) for m in methods) for t, i in common
    ]
    median = statistics.median(means)
    task, i = common[min(range(len(common)), key=lambda j: abs(means[j] - median))]
    return task, i, {m: by_key[(task, m, i)] for m in methods}
