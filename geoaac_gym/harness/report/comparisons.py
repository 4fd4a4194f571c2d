"""The paired tests of a report and ``comparisons.csv``: exact McNemar comparisons of a
reference against every other method (:func:`paired_comparisons`), and of every adaptive
method against the best fixed horizon, fixed-8 and its own control, Holm-adjusted by family
(:func:`baseline_comparisons`). Episodes are paired on ``(task, episode)``, the same reset
seed.
"""

from __future__ import annotations

import csv
import warnings
from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

from geoaac_gym.harness.report.records import label_specs, method_specs
from geoaac_gym.harness.report.summaries import method_summaries
from geoaac_gym.harness.report.taxonomy import (
    FIXED_8,
    method_kind,
    method_order,
    own_controls,
    run_tasks,
    spec_of,
)
from geoaac_gym.harness.stats import holm, mcnemar_exact
from geoaac_gym.selectors import MethodKind, MethodSpec

__all__ = [
    "BEST_FIXED",
    "COMPARISON_FIELDS",
    "HAND_MADE_RULES",
    "LEARNED_FAMILY",
    "MAIN_FAMILY",
    "OWN_CONTROL",
    "POOLED",
    "baseline_comparisons",
    "best_fixed",
    "holm_family",
    "paired_comparisons",
    "write_comparisons_csv",
]

#: The ``task`` of the comparison rows pooled over all tasks (task ids contain a ``/``).
POOLED = "pooled"
#: The roles a baseline plays in :func:`baseline_comparisons`.
BEST_FIXED, OWN_CONTROL = "best fixed", "own control"
#: The hand-made rules a learned rule is also tested against, when run.
HAND_MADE_RULES = ("geoaac", "ms", "sa")
#: The Holm families of :func:`baseline_comparisons`: the tests of the hand-made rules, and
#: the learned rules' (kind ``learned``), kept apart so that adding a learned rule to a
#: regime leaves every adjusted p-value of the others as it was.
MAIN_FAMILY, LEARNED_FAMILY = "second round", "learned"
COMPARISON_FIELDS = (
    "reference",
    "method",
    "task",
    "pairs",
    "wins",
    "losses",
    "both_success",
    "both_fail",
    "reference_rate",
    "method_rate",
    "p_value",
)

_Index = dict[tuple[str, str], dict[int, dict[str, Any]]]


def holm_family(method: str | MethodSpec) -> str:
    """The Holm family of ``method``'s tests: :data:`LEARNED_FAMILY` for a learned rule
    (:attr:`~geoaac_gym.selectors.MethodKind.LEARNED`), else :data:`MAIN_FAMILY`.

    >>> holm_family("learned[path=mt10]"), holm_family("geoaac")
    ('learned', 'second round')
    """
    return LEARNED_FAMILY if spec_of(method).kind is MethodKind.LEARNED else MAIN_FAMILY


def _pair_row(
    reference: str, method: str, task: str, pairs: list[tuple[bool, bool]]
) -> dict[str, Any]:
    wins = sum(r and not o for r, o in pairs)
    losses = sum(o and not r for r, o in pairs)
    n = len(pairs)
    return {
        "reference": reference,
        "method": method,
        "task": task,
        "pairs": n,
        "wins": wins,
        "losses": losses,
        "both_success": sum(r and o for r, o in pairs),
        "both_fail": sum(not r and not o for r, o in pairs),
        "reference_rate": sum(r for r, _ in pairs) / n if n else float("nan"),
        "method_rate": sum(o for _, o in pairs) / n if n else float("nan"),
        "p_value": mcnemar_exact(wins, losses),
    }


def paired_comparisons(
    episodes: Sequence[dict[str, Any]],
    reference: str = "geoaac",
    *,
    specs: Mapping[str, MethodSpec] | None = None,
) -> list[dict[str, Any]]:
    """Exact McNemar comparisons of ``reference`` against every other method, per task and
    pooled, on the episodes both ran (episodes with different reset seeds are left out, with
    a warning).

    Returns:
        Rows method by method (report order), the tasks in run order, then the pooled row
        (``task`` :data:`POOLED`; a task without pairs has no row): ``reference``,
        ``method``, ``task``, ``pairs``, ``wins`` (the reference succeeded, the other
        failed), ``losses``, ``both_success``, ``both_fail``, ``reference_rate``,
        ``method_rate`` and ``p_value`` (:func:`mcnemar_exact`).

    Raises:
        ValueError: ``reference`` is not a method of ``episodes``.
    """
    specs = method_specs(episodes) if specs is None else specs
    methods = method_order((e["method"] for e in episodes), specs=specs)
    if reference not in methods:
        raise ValueError(
            f"reference method {reference!r} is not in the run; methods present: "
            f"{', '.join(methods)}"
        )
    index = _index(episodes)
    tasks = run_tasks(episodes)
    rows = []
    mismatched = 0
    for method in methods:
        if method == reference:
            continue
        pooled: list[tuple[bool, bool]] = []
        for task in tasks:
            pairs, skipped = _pairs(index, task, reference, method)
            mismatched += skipped
            if pairs:
                rows.append(_pair_row(reference, method, task, pairs))
                pooled.extend(pairs)
        rows.append(_pair_row(reference, method, POOLED, pooled))
    _warn_mismatched(mismatched)
    return rows


def _index(episodes: Sequence[dict[str, Any]]) -> _Index:
    """``{(task, method): {episode: record}}`` (a key written twice: its last record)."""
    out: _Index = {}
    for e in episodes:
        out.setdefault((e["task"], e["method"]), {})[e["episode"]] = e
    return out


def _pairs(
    index: _Index, task: str, first: str, second: str
) -> tuple[list[tuple[bool, bool]], int]:
    """The ``(first succeeded, second succeeded)`` of every episode of ``task`` both ran from
    the same reset seed, and how many common episodes were left out for different seeds."""
    pairs, mismatched = [], 0
    theirs = index.get((task, second), {})
    for i, mine in index.get((task, first), {}).items():
        other = theirs.get(i)
        if other is None:
            continue
        if _seed_mismatch(mine, other):
            mismatched += 1
            continue
        pairs.append((mine["success"], other["success"]))
    return pairs, mismatched


def _warn_mismatched(mismatched: int) -> None:
    if mismatched:
        warnings.warn(
            f"{mismatched} episode pair(s) have different reset seeds for the same (task, "
            "episode) and were left out: were the methods run with different --seed?",
            stacklevel=3,
        )


def _seed_mismatch(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a.get("seed") is not None and b.get("seed") is not None and a["seed"] != b["seed"]


def best_fixed(
    summaries: dict[str, dict[str, Any]], *, specs: Mapping[str, MethodSpec] | None = None
) -> str | None:
    """The regime's best fixed horizon: the highest pooled success, on a tie the fewer
    inferences per episode, then the longer horizon; ``None`` without fixed horizons.

    >>> best_fixed({"fixed-4": {"successes": 9, "episodes": 10, "mean_inferences": 20.0},
    ...             "fixed-8": {"successes": 9, "episodes": 10, "mean_inferences": 10.0},
    ...             "geoaac": {"successes": 10, "episodes": 10, "mean_inferences": 12.0}})
    'fixed-8'
    """
    # Chosen on the episodes it is then tested on, which favours it. Under latency the short
    # horizons the delay clamps alike run the same episodes: the longest ran as named.
    horizons = {
        m: spec.fixed_horizon
        for m, spec in label_specs(summaries, specs).items()
        if spec.fixed_horizon is not None and summaries[m]["episodes"]
    }

    def key(method: str) -> tuple[Fraction, float, int]:
        s = summaries[method]
        return Fraction(s["successes"], s["episodes"]), -s["mean_inferences"], horizons[method]

    return max(horizons, key=key, default=None)


def _baselines(
    method: str,
    specs: Mapping[str, MethodSpec],
    best: str | None,
    controls: Mapping[str, str],
    learned: Sequence[str],
) -> dict[str, list[str]]:
    """``{baseline: roles}`` of ``method``'s tests in :func:`baseline_comparisons`."""
    against: dict[str, list[str]] = {}
    if best is not None:
        against.setdefault(best, []).append(BEST_FIXED)
    if specs[method].kind is MethodKind.PRIVILEGED:
        return against
    if FIXED_8 in specs:
        against.setdefault(FIXED_8, []).append(FIXED_8)
    if method in controls:
        against.setdefault(controls[method], []).append(OWN_CONTROL)
    if method in learned:  # against the hand-made rules and the earlier learned ones
        for other in [*HAND_MADE_RULES, *learned[: learned.index(method)]]:
            if other in specs:
                against.setdefault(other, []).append(other)
    return against


def baseline_comparisons(
    episodes: Sequence[dict[str, Any]],
    summaries: dict[str, dict[str, Any]] | None = None,
    *,
    specs: Mapping[str, MethodSpec] | None = None,
) -> dict[str, Any]:
    """Every adaptive method against the regime's best fixed horizon (:func:`best_fixed`),
    fixed-8 and its own control (when run), and the privileged reference against the best
    fixed horizon; a learned rule also against :data:`HAND_MADE_RULES` and every learned rule
    before it in report order. Each test is the exact McNemar test of the pairs pooled over
    tasks; the tests of each :func:`holm_family` are one Holm family.

    Returns:
        ``{"best_fixed": label or None, "rows": [...]}``, rows method by method in report
        order: ``method``, ``kind``, ``family``, ``baseline``, ``roles`` (``"best fixed"``,
        ``"fixed-8"`` — both for one test when they are the same horizon —, ``"own control"``
        or another rule's label), ``pairs``, ``method_rate``, ``baseline_rate``, ``wins``
        (the method succeeded, the baseline failed), ``losses``, ``p_value`` and ``p_holm``.
        A test without pairs has ``p_value`` NaN and stays out of its family.
    """
    specs = method_specs(episodes) if specs is None else specs
    summaries = method_summaries(episodes, specs=specs) if summaries is None else summaries
    run = label_specs(summaries, specs)
    order = method_order(summaries, specs=run)
    best = best_fixed(summaries, specs=run)
    controls = own_controls(order, specs=run)
    learned = [m for m in order if holm_family(run[m]) == LEARNED_FAMILY]
    index = _index(episodes)
    tasks = run_tasks(episodes)
    rows: list[dict[str, Any]] = []
    mismatched = 0
    for method in order:
        spec = run[method]
        if not (spec.kind.is_adaptive or spec.kind is MethodKind.PRIVILEGED):
            continue
        for baseline, roles in _baselines(method, run, best, controls, learned).items():
            pooled: list[tuple[bool, bool]] = []
            for task in tasks:
                pairs, skipped = _pairs(index, task, method, baseline)
                pooled += pairs
                mismatched += skipped
            row = _pair_row(method, baseline, POOLED, pooled)
            n = row["pairs"]
            rows.append(
                {
                    "method": method,
                    "kind": method_kind(spec),
                    "family": holm_family(spec),
                    "baseline": baseline,
                    "roles": roles,
                    "pairs": n,
                    "method_rate": row["reference_rate"],
                    "baseline_rate": row["method_rate"],
                    "wins": row["wins"],
                    "losses": row["losses"],
                    "p_value": row["p_value"] if n else float("nan"),
                }
            )
    _warn_mismatched(mismatched)
    for family in dict.fromkeys(r["family"] for r in rows):
        members = [r for r in rows if r["family"] == family]
        for row, adjusted in zip(members, holm([r["p_value"] for r in members]), strict=True):
            row["p_holm"] = adjusted
    return {"best_fixed": best, "rows": rows}


def write_comparisons_csv(path: Path, comparisons: list[dict[str, Any]]) -> None:
    """Write the rows of :func:`paired_comparisons` as CSV (:data:`COMPARISON_FIELDS`)."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=COMPARISON_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(comparisons)
