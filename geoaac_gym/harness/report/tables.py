"""The numbers of a run's report: the episodes it reads, the kind of each method, success
tables, paired McNemar comparisons (against a reference, and of every adaptive method against
the best fixed horizon, fixed-8 and its own shuffled control, Holm-adjusted), per-method cost,
positions against the fixed-horizon front, horizons per motion primitive, and the CSV files of
the tables.

Pure Python on the episode dicts of :func:`load_episodes` (no NumPy, no plotting).
"""

from __future__ import annotations

import csv
import functools
import math
import re
import statistics
import warnings
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

from geoaac_gym.harness.rundir import episodes_path, read_episodes
from geoaac_gym.harness.stats import holm, mcnemar_exact, wilson_interval

__all__ = [
    "COMPARISON_FIELDS",
    "BEST_FIXED",
    "FIXED_8",
    "KINDS",
    "OWN_CONTROL",
    "POOLED",
    "REQUIRED",
    "baseline_comparisons",
    "best_fixed",
    "control_of",
    "display_name",
    "format_summary",
    "format_table",
    "horizon_episode",
    "horizon_histogram",
    "is_adaptive",
    "is_fixed",
    "load_episodes",
    "method_kind",
    "method_order",
    "method_summaries",
    "paired_comparisons",
    "pareto_positions",
    "percent",
    "primitive_horizons",
    "run_tasks",
    "samples_per_decision",
    "success_table",
    "write_comparisons_csv",
    "write_table_csv",
]

#: The ``task`` of the comparison rows pooled over all tasks (task ids contain a ``/``).
POOLED = "pooled"
#: The keys every episode record of a report must have.
REQUIRED = ("task", "method", "episode", "success")
_FIXED = re.compile(r"fixed-(\d+)")
#: Adaptive selectors in the order the paper lists them; others follow alphabetically.
_NAMED_ORDER = ("ms", "sa", "geoaac")
#: The fixed horizon of the paper's comparisons, tested against beside the best one.
FIXED_8 = "fixed-8"
#: Method kinds (:func:`method_kind`) and the mark tables put after their labels.
KINDS = {
    "fixed": "",
    "adaptive": "",
    "ours": "(ours)",
    "control": "(control)",
    "privileged": "(privileged)",
}
#: Label prefixes of the project's own variants (not the paper's rules).
#: The label prefix of the learned horizon rules (``learned[path=...]``), ours too.
_LEARNED = "learned["
_OURS = ("geoaac-latency", "geoaac-scaled", _LEARNED)


# ----------------------------------------------------------------------------- loading


def load_episodes(run_dir_or_file: str | Path) -> list[dict[str, Any]]:
    """The episode records of a run: ``RUN_DIR/episodes.jsonl`` or a ``.jsonl`` file itself
    (gzipped ``episodes.jsonl.gz`` too, the form committed results take).

    Read with :func:`geoaac_gym.harness.rundir.read_episodes` by the report's rules: a key
    written twice (``(task, method, episode)``) keeps its last record, in the place of the
    first (``duplicates="last"``: a stale record followed by the one that superseded it); a
    line that is not valid JSON — the truncated last line of a killed process, or the
    fragment a resumed run appended to — is skipped with a warning (``bad_lines="skip"``).
    Unknown keys are kept; the keys the report uses get their types (JSON ints may be floats).

    Raises:
        FileNotFoundError: no such directory or file.
        ValueError: a record lacks a required key, or the file holds no episode.
    """
    path = episodes_path(run_dir_or_file)
    if not path.is_file():
        raise FileNotFoundError(f"no episodes file: {path}")
    records = read_episodes(path, duplicates="last", bad_lines="skip", required=REQUIRED)
    if not records:
        raise ValueError(f"{path}: no episode records found")
    return [_normalise(record) for record in records]


def _normalise(record: dict[str, Any]) -> dict[str, Any]:
    """Coerce the types of the keys the report needs."""
    out = dict(record)
    out["task"] = str(record["task"])
    out["method"] = str(record["method"])
    out["episode"] = int(record["episode"])
    out["success"] = bool(record["success"])
    out["horizons"] = [int(h) for h in record.get("horizons") or []]
    out["inferences"] = int(record.get("inferences", len(out["horizons"])))
    if "length" in record:
        out["length"] = int(record["length"])
    return out


# ----------------------------------------------------------------------------- ordering


def method_order(methods: Iterable[str]) -> list[str]:
    """Methods in report order: ``fixed-h`` by ``h``, then ms, sa, geoaac, then the rest A–Z.

    >>> method_order(["zeta", "geoaac-uncorrected", "fixed-8", "geoaac", "fixed-2"])
    ['fixed-2', 'fixed-8', 'geoaac', 'geoaac-uncorrected', 'zeta']
    """

    def key(method: str) -> tuple[int, int, str]:
        fixed = _FIXED.fullmatch(method)
        if fixed:
            return (0, int(fixed.group(1)), method)
        if method in _NAMED_ORDER:
            return (1, _NAMED_ORDER.index(method), method)
        return (2, 0, method)

    return sorted(set(methods), key=key)


def run_tasks(episodes: Sequence[dict[str, Any]]) -> list[str]:
    """Tasks in order of first appearance (the order the run evaluated them)."""
    return list(dict.fromkeys(e["task"] for e in episodes))


def is_fixed(method: str) -> bool:
    return _FIXED.fullmatch(method) is not None


# ----------------------------------------------------------------------------- kinds


def method_kind(method: str) -> str:
    """What a method label is (one of :data:`KINDS`): ``"fixed"`` (``fixed-<h>``),
    ``"control"`` (the null ``shuffled[of=<method>]``), ``"privileged"``
    (``phase-reference[...]``, keyed on the simulator's task phase), ``"ours"`` (this
    project's variants: labels starting ``geoaac-latency``, ``geoaac-scaled`` or ``learned[``,
    the learned horizon rules) or
    ``"adaptive"`` (any other horizon rule: the paper's and a user's).

    >>> [method_kind(m) for m in ("fixed-8", "shuffled[of=ms]", "phase-reference[early=4]",
    ...                           "geoaac-scaled[alpha=15.0]", "learned[path=mt10]",
    ...                           "geoaac[k_min=6]")]
    ['fixed', 'control', 'privileged', 'ours', 'ours', 'adaptive']
    """
    base = method.split("[", 1)[0]
    if is_fixed(method):
        return "fixed"
    if base == "shuffled":
        return "control"
    if base == "phase-reference":
        return "privileged"
    if method.startswith(_OURS):
        return "ours"
    return "adaptive"


def is_adaptive(method: str) -> bool:
    """A horizon rule under test: not a fixed horizon, a control or the privileged reference."""
    return method_kind(method) in ("adaptive", "ours")


def display_name(method: str) -> str:
    """The label as tables print it: with its kind's mark (:data:`KINDS`).

    >>> display_name("geoaac-latency"), display_name("shuffled[of=sa]"), display_name("sa")
    ('geoaac-latency (ours)', 'shuffled[of=sa] (control)', 'sa')
    """
    mark = KINDS[method_kind(method)]
    return f"{method} {mark}" if mark else method


def control_of(method: str) -> str | None:
    """The method whose horizons a shuffled control draws from (its ``of`` option, brackets
    of a configured label kept); ``None`` for any other label.

    >>> control_of("shuffled[of=geoaac[alpha=8.0,k_min=6]]"), control_of("ms")
    ('geoaac[alpha=8.0,k_min=6]', None)
    """
    if method_kind(method) != "control":
        return None
    from geoaac_gym.selectors import parse_selector_name

    try:
        of = parse_selector_name(method)[1].get("of")
    except ValueError:
        return None
    return str(of) if of else None


@functools.cache
def samples_per_decision(method: str) -> int:
    """Policy samples (chunks) one decision of ``method`` draws: the selector's
    ``samples_per_decision`` (MS: its N), at least 1, as the evaluation draws them; a label
    that does not build here (an uninstalled plugin, a control needing its source's
    distribution) counts 1.

    >>> samples_per_decision("ms"), samples_per_decision("fixed-8"), samples_per_decision("nope")
    (20, 1, 1)
    """
    from geoaac_gym.selectors import make_selector

    try:
        selector = make_selector(method)
    except (ValueError, TypeError, ImportError):
        return 1
    return max(1, int(getattr(selector, "samples_per_decision", 0) or 0))


# ----------------------------------------------------------------------------- success


def _cell(successes: int, n: int) -> dict[str, Any]:
    return {
        "successes": successes,
        "n": n,
        "rate": successes / n if n else float("nan"),
        "ci95": wilson_interval(successes, n),
    }


def success_table(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Success of every method on every task, with Wilson 95 % intervals.

    Returns ``{"tasks": [...], "methods": [...], "cells": {task: {method: cell}},
    "overall": {method: cell}}``; a cell is ``{"successes", "n", "rate", "ci95"}`` (a task a
    method did not run has no cell). An overall cell pools the successes and episodes of all
    tasks and adds ``"mean_rate"``, the mean of the per-task rates (the paper's average, which
    weighs tasks equally) and ``"tasks"``, how many tasks it averages.

    >>> t = success_table([{"task": "a", "method": "m", "success": s} for s in (1, 1, 0, 1)])
    >>> t["cells"]["a"]["m"]["rate"], t["overall"]["m"]["mean_rate"]
    (0.75, 0.75)
    """
    tasks = run_tasks(episodes)
    methods = method_order(e["method"] for e in episodes)
    counts: dict[tuple[str, str], list[int]] = {}
    for e in episodes:
        c = counts.setdefault((e["task"], e["method"]), [0, 0])
        c[0] += bool(e["success"])
        c[1] += 1
    cells = {
        task: {m: _cell(*counts[(task, m)]) for m in methods if (task, m) in counts}
        for task in tasks
    }
    overall = {}
    for m in methods:
        rates = [row[m]["rate"] for row in cells.values() if m in row]
        pooled = _cell(
            sum(row[m]["successes"] for row in cells.values() if m in row),
            sum(row[m]["n"] for row in cells.values() if m in row),
        )
        overall[m] = {**pooled, "mean_rate": sum(rates) / len(rates), "tasks": len(rates)}
    return {"tasks": tasks, "methods": methods, "cells": cells, "overall": overall}


def format_table(table: dict[str, Any], summaries: dict[str, dict[str, Any]] | None = None) -> str:
    """A :func:`success_table` as fixed-width text for a terminal: the report's success table
    (cells ``rate % (successes/episodes)``, methods in report order, an ``overall`` row: the
    mean of the per-task rates, with the pooled counts), and with ``summaries``
    (:func:`method_summaries`) two rows of cost per method, pooled over tasks: ``inferences /
    episode`` and ``mean horizon``, as in the report's cost table. ``-``: not run (yet).

    >>> print(format_table(success_table([{"task": "a", "method": "m", "success": True}])))
    task     m
    a        100.0 (1/1)
    overall  100.0 (1/1)
    """
    methods = table["methods"]
    rows = [["task", *methods]]
    for task in table["tasks"]:
        row = table["cells"].get(task, {})
        rows.append([task, *(_pct_count(row[m]) if m in row else "-" for m in methods)])
    overall = table["overall"]
    rows.append(
        [
            "overall",
            *(_pct_count(overall[m], "mean_rate") if m in overall else "-" for m in methods),
        ]
    )
    if summaries is not None:
        for name, key in (
            ("inferences / episode", "mean_inferences"),
            ("mean horizon", "mean_horizon"),
        ):
            rows.append(
                [name, *(f"{summaries[m][key]:.2f}" if m in summaries else "-" for m in methods)]
            )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join(
        "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows
    )


def format_summary(
    episodes: Sequence[dict[str, Any]],
    tasks: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
) -> str:
    """The terminal summary of a run (``sweep``, ``eval``, ``compare``, ``report``):
    :func:`format_table` of its success table and cost, for ``tasks`` (default: those of
    ``episodes``, in run order) and ``methods`` (default: those of ``episodes``), methods
    always in report order (:func:`method_order`); a cell not run yet is ``-``.

    >>> eps = [{"task": "t", "method": m, "episode": 0, "success": m == "geoaac",
    ...         "inferences": n, "horizons": [h] * n} for m, n, h in (("geoaac", 3, 5), ("fixed-4", 4, 4))]
    >>> print(format_summary(eps, methods=["geoaac", "fixed-4", "fixed-8"]))
    task                  fixed-4    fixed-8  geoaac
    t                     0.0 (0/1)  -        100.0 (1/1)
    overall               0.0 (0/1)  -        100.0 (1/1)
    inferences / episode  4.00       -        3.00
    mean horizon          4.00       -        5.00
    """
    records = [_normalise(e) for e in episodes]
    table = success_table(records) if records else {"tasks": [], "cells": {}, "overall": {}}
    table["tasks"] = list(tasks) if tasks is not None else table["tasks"]
    table["methods"] = method_order(
        methods if methods is not None else (e["method"] for e in records)
    )
    return format_table(table, method_summaries(records) if records else {})


def percent(rate: float) -> str:
    return f"{100 * rate:.1f}"


def _pct_count(cell: dict[str, Any], key: str = "rate") -> str:
    return f"{percent(cell[key])} ({cell['successes']}/{cell['n']})"


# ----------------------------------------------------------------------------- paired tests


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
    episodes: Sequence[dict[str, Any]], reference: str = "geoaac"
) -> list[dict[str, Any]]:
    """McNemar comparisons of ``reference`` against every other method, per task and pooled.

    Episodes are paired on ``(task, episode)``; only episodes both methods ran count. Each
    row: ``reference, method, task`` (:data:`POOLED` for the row over all tasks), ``pairs``,
    ``wins`` (reference succeeded, the other failed), ``losses``, ``both_success``,
    ``both_fail``, ``reference_rate`` and ``method_rate`` (over the pairs) and ``p_value``
    (:func:`mcnemar_exact`; the pooled test pools the discordant pairs of all tasks). Rows
    come method by method (report order), the tasks in run order, then the pooled row; a
    task without pairs has no row. Paired episodes whose reset seeds differ are not paired
    at all (different initial states): a warning names how many.

    Raises:
        ValueError: ``reference`` is not a method of ``episodes``.
    """
    methods = method_order(e["method"] for e in episodes)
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


def _index(episodes: Sequence[dict[str, Any]]) -> dict[tuple[str, str], dict[int, dict[str, Any]]]:
    """``{(task, method): {episode: record}}`` (a key written twice: its last record)."""
    out: dict[tuple[str, str], dict[int, dict[str, Any]]] = {}
    for e in episodes:
        out.setdefault((e["task"], e["method"]), {})[e["episode"]] = e
    return out


def _pairs(
    index: dict[tuple[str, str], dict[int, dict[str, Any]]], task: str, first: str, second: str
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


def best_fixed(summaries: dict[str, dict[str, Any]]) -> str | None:
    """The regime's best fixed horizon: the ``fixed-<h>`` of highest pooled success (exact
    ``successes / episodes``), on a tie the one with fewer inferences per episode, then the
    longer horizon (under latency the short ones that the delay clamps alike run the same
    episodes: the longest of them is the horizon that ran as named); ``None`` without fixed
    horizons. It is chosen on the same episodes it is then tested on, which favours it: an
    adaptive method that beats it has beaten every fixed horizon of the regime.

    >>> best_fixed({"fixed-4": {"successes": 9, "episodes": 10, "mean_inferences": 20.0},
    ...             "fixed-8": {"successes": 9, "episodes": 10, "mean_inferences": 10.0},
    ...             "geoaac": {"successes": 10, "episodes": 10, "mean_inferences": 12.0}})
    'fixed-8'
    """

    def key(method: str) -> tuple[Fraction, float, int]:
        s = summaries[method]
        h = int(_FIXED.fullmatch(method).group(1))  # type: ignore[union-attr]
        return Fraction(s["successes"], s["episodes"]), -s["mean_inferences"], h

    fixed = [m for m in summaries if is_fixed(m) and summaries[m]["episodes"]]
    return max(fixed, key=key, default=None)


#: The roles a baseline plays in :func:`baseline_comparisons`.
BEST_FIXED, OWN_CONTROL = "best fixed", "own control"
#: The hand-made rules a learned rule is also tested against (issue 18), when run.
HAND_MADE_RULES = ("geoaac", "ms", "sa")
#: The Holm families of :func:`baseline_comparisons`: the second round's tests, and the
#: learned rules' (issue 18), kept apart so that adding a learned rule to a regime leaves
#: every adjusted p-value of the second round as it was.
MAIN_FAMILY, LEARNED_FAMILY = "second round", "learned"


def holm_family(method: str) -> str:
    """The Holm family of ``method``'s tests (:data:`LEARNED_FAMILY` for a learned rule).

    >>> holm_family("learned[path=mt10]"), holm_family("geoaac")
    ('learned', 'second round')
    """
    return LEARNED_FAMILY if method.startswith(_LEARNED) else MAIN_FAMILY


def baseline_comparisons(
    episodes: Sequence[dict[str, Any]], summaries: dict[str, dict[str, Any]] | None = None
) -> dict[str, Any]:
    """Every adaptive method (:func:`is_adaptive`) against the regime's best fixed horizon
    (:func:`best_fixed`), against fixed-8 and against its own shuffled control
    ``shuffled[of=<method>]`` (when run); the privileged reference against the best fixed
    horizon. A learned rule (``learned[...]``) is also tested against the hand-made rules
    :data:`HAND_MADE_RULES` and against every learned rule before it in report order (so of
    two rules one is tested against the other: in the study, the rule against its
    ablation). Each test is the exact McNemar test of the pairs pooled over tasks (as the
    pooled rows of :func:`paired_comparisons`); the tests of each :func:`holm_family` are
    one Holm family (:func:`~geoaac_gym.harness.stats.holm`).

    Returns ``{"best_fixed": label or None, "rows": [...]}``; a row: ``method``, ``kind``
    (:func:`method_kind`), ``family``, ``baseline``, ``roles`` (``["best fixed"]``,
    ``["fixed-8"]``, both when the best fixed horizon is fixed-8 — one test then, not two —,
    ``["own control"]`` or, for a learned rule, the other rule's label), ``pairs``,
    ``method_rate`` and ``baseline_rate`` (over the pairs), ``wins`` (the method succeeded, the baseline failed), ``losses``, ``p_value``
    and ``p_holm``. Rows come method by method in report order. Without pairs a test has
    ``p_value`` NaN (rates NaN) and stays out of the family.
    """
    summaries = method_summaries(episodes) if summaries is None else summaries
    best = best_fixed(summaries)
    index = _index(episodes)
    tasks = run_tasks(episodes)
    rows: list[dict[str, Any]] = []
    mismatched = 0
    learned = [m for m in method_order(summaries) if holm_family(m) == LEARNED_FAMILY]
    for method in method_order(summaries):
        kind = method_kind(method)
        if kind not in ("adaptive", "ours", "privileged"):
            continue
        against: dict[str, list[str]] = {}
        if best is not None:
            against.setdefault(best, []).append(BEST_FIXED)
        if kind != "privileged" and FIXED_8 in summaries:
            against.setdefault(FIXED_8, []).append(FIXED_8)
        control = f"shuffled[of={method}]"
        if kind != "privileged" and control in summaries:
            against.setdefault(control, []).append(OWN_CONTROL)
        family = holm_family(method)
        if family == LEARNED_FAMILY:  # against the hand-made rules and the earlier learned ones
            for other in [*HAND_MADE_RULES, *learned[: learned.index(method)]]:
                if other in summaries:
                    against.setdefault(other, []).append(other)
        for baseline, roles in against.items():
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
                    "kind": kind,
                    "family": family,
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


# ----------------------------------------------------------------------------- cost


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
    episodes: Sequence[dict[str, Any]], max_horizon: int | None = None
) -> dict[str, dict[str, Any]]:
    """Per method, pooled over tasks: success and what it cost.

    Each value: ``episodes``, ``successes``, ``rate``, ``ci95``, ``mean_inferences`` (policy
    calls per episode), ``samples_per_decision`` (:func:`samples_per_decision`),
    ``mean_samples`` (policy samples per episode: inferences × samples per decision; MS's N
    chunks per call show here), ``mean_policy_seconds`` (the measured ``policy_seconds`` per
    episode, over the ``policy_seconds_episodes`` records that carry it; ``None`` when none
    does), ``mean_length`` (env steps per episode; NaN if not recorded), ``decisions``,
    ``mean_horizon`` and ``median_horizon`` (over all decisions), ``adaptive`` (whether its
    horizons vary) and ``horizon_histogram`` (counts of ``1..max_horizon``; default the
    largest horizon in ``episodes``, so all methods share one axis).
    """
    max_horizon = _max_horizon(episodes) if max_horizon is None else max_horizon
    out = {}
    for method in method_order(e["method"] for e in episodes):
        mine = [e for e in episodes if e["method"] == method]
        horizons = [h for e in mine for h in e["horizons"]]
        lengths = [e["length"] for e in mine if "length" in e]
        successes = sum(e["success"] for e in mine)
        timed = [float(e["policy_seconds"]) for e in mine if e.get("policy_seconds") is not None]
        mean_inferences = statistics.fmean(e["inferences"] for e in mine)
        samples = samples_per_decision(method)
        out[method] = {
            **_cell(successes, len(mine)),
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


def pareto_positions(summaries: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Where each adaptive method lies against the fixed-horizon trade-off (cost-benefit plot).

    Cost is policy inferences per episode. For an adaptive method M, the fixed horizon that
    matters is the most successful one that costs no more than M (``rival``): M is *above*
    the fixed-h front if it beats that rival (or no fixed horizon is as cheap), *on* it if it
    ties, *below* it if the rival is both cheaper and more successful. Point estimates: read
    them with the paired tests. Methods that are neither fixed nor adaptive are left out.

    >>> s = {"fixed-4": {"mean_inferences": 20.0, "rate": 0.9, "adaptive": False},
    ...      "fixed-8": {"mean_inferences": 10.0, "rate": 0.8, "adaptive": False},
    ...      "geoaac": {"mean_inferences": 12.0, "rate": 0.85, "adaptive": True}}
    >>> pareto_positions(s)["geoaac"]["position"], pareto_positions(s)["geoaac"]["rival"]
    ('above', 'fixed-8')
    """
    fixed = {m: v for m, v in summaries.items() if is_fixed(m)}
    out = {}
    for method, summary in summaries.items():
        if is_fixed(method) or not summary.get("adaptive"):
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


def primitive_horizons(episodes: Sequence[dict[str, Any]]) -> dict[str, dict[str, dict[str, Any]]]:
    """Mean horizon per motion primitive and adaptive method: ``{method: {primitive: stats}}``.

    Uses the episodes' ``phases`` (one primitive per decision, :mod:`geoaac_gym.harness.phases`);
    episodes without them and fixed horizons are left out. Stats: ``decisions``, ``share``
    (of the method's labelled decisions), ``mean_horizon`` and ``sem`` (its standard error).

    >>> eps = [{"method": "geoaac", "horizons": [4, 12, 8], "phases": ["align", "reach", "reach"]}]
    >>> primitive_horizons(eps)["geoaac"]["reach"]["mean_horizon"]
    10.0
    """
    from geoaac_gym.harness.phases import PRIMITIVES

    out: dict[str, dict[str, dict[str, Any]]] = {}
    for method in method_order(e["method"] for e in episodes):
        if is_fixed(method):
            continue
        by_phase: dict[str, list[int]] = {}
        for e in episodes:
            phases = e.get("phases") or []
            if e["method"] != method or len(phases) != len(e["horizons"]):
                continue
            for phase, h in zip(phases, e["horizons"], strict=True):
                by_phase.setdefault(phase, []).append(h)
        total = sum(len(v) for v in by_phase.values())
        if not total:
            continue
        order = [p for p in PRIMITIVES if p in by_phase] + sorted(set(by_phase) - set(PRIMITIVES))
        out[method] = {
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
    return out


def horizon_episode(
    episodes: Sequence[dict[str, Any]], methods: Sequence[str]
) -> tuple[str, int, dict[str, dict[str, Any]]] | None:
    """A typical episode that all ``methods`` ran: of median length.

    Among the (task, episode) pairs every method ran, the one whose mean length over the
    methods is nearest the median of those means (the first in run order on ties); records
    without a length count as length 0, so the first common episode is then chosen.
    """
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


# ----------------------------------------------------------------------------- csv


def write_table_csv(path: Path, table: dict[str, Any]) -> None:
    methods = table["methods"]
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["task", *methods])
        for task in table["tasks"]:
            row = table["cells"][task]
            writer.writerow([task, *(row[m]["rate"] if m in row else "" for m in methods)])
        writer.writerow(["overall", *(table["overall"][m]["mean_rate"] for m in methods)])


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


def write_comparisons_csv(path: Path, comparisons: list[dict[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=COMPARISON_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(comparisons)
