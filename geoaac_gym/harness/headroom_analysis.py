"""The headroom of a base rule from branched decisions (:mod:`geoaac_gym.harness.headroom`):
pure functions of the continuations' outcomes, and the table.

At decision s, ``Q(s, h)`` is estimated by the share of K continuations that succeed after
candidate h; the base's own horizon gives ``Q(s, h_base)``. The *headroom* of s is
``max_h Q(s, h) - Q(s, h_base)`` (the base among the h, so it is never negative), averaged over
decisions (:func:`headroom`). With small K the max of noisy estimates is biased upwards: even
where every h has the same Q, the max of K-sample estimates exceeds it. The *split-half* gain
(:func:`split_half_gain`) chooses h on half of the continuations and scores it on the other
half (both ways, averaged); since the continuations are independent given s, it is unbiased
for the gain of choosing h from K/2 continuations: a lower bound in expectation of the oracle
headroom, as the naive max is an upper one.

Intervals are percentile bootstraps over episodes (a cluster bootstrap: the decisions of an
episode share its start and are resampled together), seeded
(:func:`~geoaac_gym.harness.stats.bootstrap_counts`).

The oracle reference's episodes (:mod:`geoaac_gym.harness.headroom_oracle`) are compared with
the base rule's on the same episodes (:func:`oracle_summary`): Wilson intervals of both success
rates and the exact McNemar test of the pairs.

>>> flat = np.ones((3, 2, 4))                       # 3 decisions, 2 candidates, K = 4
>>> headroom(flat, np.ones((3, 4))).tolist(), split_half_gain(flat, np.ones((3, 4))).tolist()
([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
"""

from __future__ import annotations

import dataclasses
import math
import statistics
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from geoaac_gym.harness.stats import (
    bootstrap_counts,
    mcnemar_exact,
    percentile_ci,
    wilson_interval,
)

__all__ = [
    "RESAMPLES",
    "QTable",
    "best_fixed_horizon",
    "best_horizon_shares",
    "cluster_interval",
    "headroom",
    "markdown_table",
    "oracle_choice",
    "oracle_summary",
    "oracle_table",
    "q_table",
    "split_half_gain",
    "summarize",
]

#: Bootstrap resamples of the intervals.
RESAMPLES = 2000


@dataclasses.dataclass(frozen=True, eq=False)
class QTable:
    """The outcomes of n branched decisions.

    Attributes:
        tasks: (n,) each decision's task.
        clusters: (n,) each decision's episode, as an index of the (task, episode) pairs.
        candidates: the C candidate horizons.
        horizons: the horizons they ran (async latency clamps them: two may run the same).
        outcomes: (n, C, K) 1.0 where continuation k succeeded after candidate c.
        base: (n, K) the same after the base rule's own decision.
    """

    tasks: tuple[str, ...]
    clusters: np.ndarray
    candidates: tuple[int, ...]
    horizons: tuple[int, ...]
    outcomes: np.ndarray
    base: np.ndarray

    def rows(self, task: str | None) -> QTable:
        """The decisions of ``task`` (``None``: all)."""
        if task is None:
            return self
        keep = np.array([t == task for t in self.tasks], dtype=bool)
        return QTable(
            tuple(t for t in self.tasks if t == task),
            self.clusters[keep],
            self.candidates,
            self.horizons,
            self.outcomes[keep],
            self.base[keep],
        )


def q_table(records: Sequence[Mapping[str, Any]]) -> QTable:
    """The :class:`QTable` of decision records; a ``ValueError`` when they do not share their
    candidates, the horizons those ran and K, or hold none."""
    if not records:
        raise ValueError("no decision records: nothing to analyse")

    def design(r: Mapping[str, Any]) -> tuple[Any, ...]:
        return tuple(r["candidates"]), tuple(r["horizons"]), r["continuations"]

    first = design(records[0])
    episodes: dict[tuple[str, int], int] = {}
    for r in records:
        if design(r) != first:
            raise ValueError(
                "decision records must share candidates, horizons and continuations: "
                f"{first} first, then {design(r)} ({r['task']} episode {r['episode']})"
            )
        episodes.setdefault((r["task"], int(r["episode"])), len(episodes))
    return QTable(
        tasks=tuple(r["task"] for r in records),
        clusters=np.array([episodes[(r["task"], int(r["episode"]))] for r in records]),
        candidates=first[0],
        horizons=first[1],
        outcomes=np.array([r["outcomes"] for r in records], dtype=np.float64),
        base=np.array([r["base_outcomes"] for r in records], dtype=np.float64),
    )


def headroom(outcomes: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Per decision, ``max_h Q(s, h) - Q(s, h_base)`` of outcomes (n, C, K) and the base's
    (n, K), the base among the h: (n,), never negative.

    >>> headroom(np.array([[[1, 0], [1, 1]]]), np.array([[1, 0]])).tolist()
    [0.5]
    """
    q, q_base = np.mean(outcomes, axis=-1), np.mean(base, axis=-1)
    return np.maximum(np.max(q, axis=-1), q_base) - q_base


def _chosen_gain(outcomes: np.ndarray, base: np.ndarray, choose: slice, score: slice) -> np.ndarray:
    """Choose h on the continuations ``choose`` (the base where it ties the best), score the
    choice's gain over the base on the continuations ``score``."""
    q, q_base = np.mean(outcomes[..., choose], axis=-1), np.mean(base[..., choose], axis=-1)
    keep_base = q_base >= np.max(q, axis=-1)
    pick = np.argmax(q, axis=-1)
    held, held_base = np.mean(outcomes[..., score], axis=-1), np.mean(base[..., score], axis=-1)
    picked = np.take_along_axis(held, pick[..., None], axis=-1)[..., 0]
    return np.where(keep_base, held_base, picked) - held_base


def split_half_gain(outcomes: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Per decision, the gain of choosing h on half of the K continuations, scored on the
    other half, averaged over both ways: (n,); NaN where K < 2.

    >>> outcomes = np.array([[[0, 0], [1, 1]]])     # candidate 2 always succeeds
    >>> split_half_gain(outcomes, np.array([[0, 0]])).tolist()
    [1.0]
    """
    outcomes, base = np.asarray(outcomes, dtype=np.float64), np.asarray(base, dtype=np.float64)
    k = outcomes.shape[-1]
    if k < 2:
        return np.full(outcomes.shape[0], np.nan)
    first, second = slice(0, k // 2), slice(k // 2, k)
    forward = _chosen_gain(outcomes, base, first, second)
    return 0.5 * (forward + _chosen_gain(outcomes, base, second, first))


def best_horizon_shares(outcomes: np.ndarray, horizons: Sequence[int]) -> dict[int, float]:
    """The oracle's best horizon: for each distinct horizon run (candidates clamped to the same
    one count once), the share of decisions where its Q is the largest (ties split evenly
    among the tied horizons).

    >>> best_horizon_shares(np.array([[[1.0], [0.0]], [[1.0], [1.0]]]), [4, 8])
    {4: 0.75, 8: 0.25}
    """
    distinct = list(dict.fromkeys(int(h) for h in horizons))
    columns = [list(horizons).index(h) for h in distinct]
    q = np.mean(np.asarray(outcomes)[:, columns], axis=-1)
    best = q >= np.max(q, axis=-1, keepdims=True)
    shares = np.mean(best / best.sum(axis=-1, keepdims=True), axis=0)
    return {h: float(share) for h, share in zip(distinct, shares, strict=True)}


def cluster_interval(
    values: np.ndarray,
    clusters: np.ndarray,
    *,
    resamples: int = RESAMPLES,
    seed: int = 0,
    level: float = 0.95,
) -> tuple[float, float]:
    """The percentile bootstrap interval of the mean of ``values`` (n,) over decisions,
    resampling whole clusters (episodes; ``clusters`` (n,) their ids); NaN values left out.

    >>> cluster_interval(np.array([0.0, 0.0, 1.0]), np.array([0, 0, 1]), resamples=200)
    (0.0, 1.0)
    """
    values, clusters = np.asarray(values, dtype=np.float64), np.asarray(clusters)
    valid = np.isfinite(values)
    values, clusters = values[valid], clusters[valid]
    if not len(values):
        return (math.nan, math.nan)
    ids, index = np.unique(clusters, return_inverse=True)
    sums = np.bincount(index, weights=values, minlength=len(ids))
    sizes = np.bincount(index, minlength=len(ids)).astype(np.float64)
    counts = bootstrap_counts(len(ids), resamples, seed).astype(np.float64)
    low, high = percentile_ci((counts @ sums) / (counts @ sizes), level)
    return (float(low), float(high))


def _row(table: QTable, scope: str, resamples: int, seed: int, level: float) -> dict[str, Any]:
    gains = headroom(table.outcomes, table.base)
    halves = split_half_gain(table.outcomes, table.base)

    def interval(values: np.ndarray) -> list[float]:
        found = cluster_interval(
            values, table.clusters, resamples=resamples, seed=seed, level=level
        )
        return list(found)

    return {
        "scope": scope,
        "episodes": len(np.unique(table.clusters)),
        "decisions": len(table.tasks),
        "q_base": float(np.mean(table.base)),
        "headroom": float(np.mean(gains)),
        "headroom_ci": interval(gains),
        "split_half": float(np.nanmean(halves)) if np.isfinite(halves).any() else math.nan,
        "split_half_ci": interval(halves),
        "best_h": best_horizon_shares(table.outcomes, table.horizons),
        "base_best": float(np.mean(gains == 0.0)),
    }


def summarize(
    records: Sequence[Mapping[str, Any]],
    *,
    resamples: int = RESAMPLES,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, Any]:
    """The headroom per task and pooled over them (the last row), with cluster-bootstrap
    intervals (``resamples``, ``seed``, ``level``): what :func:`markdown_table` shows."""
    table = q_table(records)
    tasks = list(dict.fromkeys(table.tasks))
    rows = [_row(table.rows(t), t, resamples, seed, level) for t in tasks]
    if len(tasks) > 1:
        rows.append(_row(table, "pooled", resamples, seed, level))
    return {
        "base": sorted({str(r["base"]) for r in records}),
        "candidates": list(table.candidates),
        "horizons": list(table.horizons),
        "continuations": int(table.outcomes.shape[-1]),
        "level": level,
        "rows": rows,
    }


def _interval(mean: float, ci: Sequence[float]) -> str:
    if not math.isfinite(mean):
        return "n/a"
    return f"{mean:+.3f} [{ci[0]:+.3f}, {ci[1]:+.3f}]"


def markdown_table(summary: Mapping[str, Any]) -> str:
    """The table of :func:`summarize`: one row per task, then the pooled row."""
    percent = round(100 * summary["level"])
    candidates = ", ".join(map(str, summary["candidates"]))
    if summary["horizons"] != summary["candidates"]:
        candidates += f" (run as {', '.join(map(str, summary['horizons']))})"
    lines = [
        f"Headroom of {', '.join(summary['base'])} over candidates "
        f"{candidates} (K = {summary['continuations']} "
        f"continuations per candidate; {percent}% cluster-bootstrap intervals over episodes).",
        "",
        "| scope | episodes | decisions | Q(base) | headroom (max, biased up) | "
        "split-half gain (unbiased, K/2) | best h (oracle share) | base best |",
        "| --- | ---: | ---: | ---: | --- | --- | --- | ---: |",
    ]
    for row in summary["rows"]:
        best = ", ".join(f"{h}: {s:.2f}" for h, s in row["best_h"].items())
        lines.append(
            f"| {row['scope']} | {row['episodes']} | {row['decisions']} | {row['q_base']:.3f} | "
            f"{_interval(row['headroom'], row['headroom_ci'])} | "
            f"{_interval(row['split_half'], row['split_half_ci'])} | {best} | {row['base_best']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def best_fixed_horizon(episodes: Sequence[Mapping[str, Any]]) -> tuple[str, float, int]:
    """The fixed horizon with the highest success over episode records (a tuning run's),
    as (label, success rate, episodes); a tie goes to the larger horizon (fewer inferences).
    A ``ValueError`` when no record is of a fixed horizon."""
    from geoaac_gym.selectors import describe_label

    found: dict[str, list[bool]] = {}
    horizon: dict[str, int] = {}
    for e in episodes:
        spec = describe_label(str(e["method"]))
        if spec.base == "fixed":
            found.setdefault(spec.label, []).append(bool(e["success"]))
            horizon[spec.label] = int(dict(spec.options)["h"])
    if not found:
        raise ValueError("no episodes of a fixed horizon (fixed-<h>) to choose the base from")
    rates = {label: float(np.mean(v)) for label, v in found.items()}
    label = max(rates, key=lambda m: (rates[m], horizon[m]))
    return label, rates[label], len(found[label])


# --- the oracle reference against the base rule ----------------------------------------------


def oracle_choice(
    successes: Sequence[int], horizons: Sequence[int], base_successes: int
) -> int | None:
    """The horizon the oracle runs: of the candidates that ran ``horizons`` with
    ``successes`` of K continuations each, and the base rule's own step with
    ``base_successes``, the one of most successes. A tie keeps the base's step (``None``)
    when the base is among the best, else takes the smallest horizon among them.

    >>> oracle_choice([2, 1, 2], [4, 8, 12], base_successes=1)  # 4 and 12 tie: the smaller
    4
    >>> oracle_choice([2, 2, 1], [4, 8, 12], base_successes=2) is None  # the base is best
    True
    """
    best = max(max(successes), base_successes)
    if base_successes == best:
        return None
    return min(h for h, s in zip(horizons, successes, strict=True) if s == best)


def _oracle_row(records: Sequence[Mapping[str, Any]], scope: str, z: float) -> dict[str, Any]:
    """One row of :func:`oracle_summary`: the episodes ``records``, paired."""
    oracle = [bool(r["success"]) for r in records]
    base = [bool(r["base_success"]) for r in records]
    gained = sum(o and not b for o, b in zip(oracle, base, strict=True))
    lost = sum(b and not o for o, b in zip(oracle, base, strict=True))
    n, decisions = len(records), sum(int(r["decisions"]) for r in records)
    departures = sum(
        int(h != hb) for r in records for h, hb in zip(r["chosen"], r["base_horizons"], strict=True)
    )
    return {
        "scope": scope,
        "episodes": n,
        "base_successes": sum(base),
        "base_ci": list(wilson_interval(sum(base), n, z)),
        "oracle_successes": sum(oracle),
        "oracle_ci": list(wilson_interval(sum(oracle), n, z)),
        "gain": (sum(oracle) - sum(base)) / n,
        "oracle_only": gained,
        "base_only": lost,
        "p_value": mcnemar_exact(gained, lost),
        "decisions": decisions,
        "departures": departures / decisions if decisions else math.nan,
        "continuations": sum(int(r["runs"]) for r in records),
    }


def oracle_summary(records: Sequence[Mapping[str, Any]], *, level: float = 0.95) -> dict[str, Any]:
    """The oracle reference's success next to the base rule's on the same episodes, per task
    and pooled over them (the last row): Wilson intervals at ``level`` and the exact McNemar
    p-value of the pairs; what :func:`oracle_table` shows.

    >>> records = [
    ...     {"task": "a", "success": s, "base_success": b, "decisions": 2, "chosen": [8, 4],
    ...      "base_horizons": [8, 8], "runs": 8, "continuations": 2, "base": "fixed-8"}
    ...     for s, b in [(1, 0), (1, 1), (1, 0)]
    ... ]
    >>> row = oracle_summary(records)["rows"][0]
    >>> row["oracle_successes"], row["base_successes"], row["oracle_only"], row["p_value"]
    (3, 1, 2, 0.5)
    """
    if not records:
        raise ValueError("no oracle records: nothing to analyse")
    z = statistics.NormalDist().inv_cdf(0.5 + level / 2)
    tasks = list(dict.fromkeys(str(r["task"]) for r in records))
    rows = [_oracle_row([r for r in records if r["task"] == t], t, z) for t in tasks]
    if len(tasks) > 1:
        rows.append(_oracle_row(records, "pooled", z))
    return {
        "base": sorted({str(r["base"]) for r in records}),
        "continuations": sorted({int(r["continuations"]) for r in records}),
        "level": level,
        "rows": rows,
    }


def _rate(successes: int, episodes: int, ci: Sequence[float]) -> str:
    return f"{successes}/{episodes} = {successes / episodes:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]"


def oracle_table(summary: Mapping[str, Any]) -> str:
    """The table of :func:`oracle_summary`: one row per task, then the pooled row."""
    percent = round(100 * summary["level"])
    k = ", ".join(map(str, summary["continuations"]))
    lines = [
        "Oracle reference (privileged: it reads the simulator's future) against "
        f"{', '.join(summary['base'])} on the same episodes. At every decision the oracle "
        f"branches each candidate (K = {k} continuations of the base rule) and runs the h of "
        "highest estimated Q (a tie keeps the base's h, else the smallest h). Wilson "
        f"{percent}% intervals; exact McNemar test of the pairs.",
        "",
        "| scope | episodes | base success | oracle success | oracle − base | oracle only | "
        "base only | McNemar p | decisions | departures from the base | continuations |",
        "| --- | ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in summary["rows"]:
        n = row["episodes"]
        lines.append(
            f"| {row['scope']} | {n} | {_rate(row['base_successes'], n, row['base_ci'])} | "
            f"{_rate(row['oracle_successes'], n, row['oracle_ci'])} | {row['gain']:+.3f} | "
            f"{row['oracle_only']} | {row['base_only']} | {row['p_value']:.3g} | "
            f"{row['decisions']} | {row['departures']:.2f} | {row['continuations']} |"
        )
    return "\n".join(lines) + "\n"
