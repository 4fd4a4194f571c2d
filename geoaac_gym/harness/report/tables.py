"""The success table of a run (:func:`success_table`), as terminal text (:func:`format_table`,
:func:`format_summary`) and as ``table.csv``; pure Python on the episode dicts of
:func:`~geoaac_gym.harness.report.load_episodes`.

The names of the report's other modules (records, taxonomy, summaries, comparisons) are
importable from here too.
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.report.comparisons import (
    BEST_FIXED,
    COMPARISON_FIELDS,
    HAND_MADE_RULES,
    LEARNED_FAMILY,
    MAIN_FAMILY,
    OWN_CONTROL,
    POOLED,
    baseline_comparisons,
    best_fixed,
    holm_family,
    paired_comparisons,
    write_comparisons_csv,
)
from geoaac_gym.harness.report.records import (
    REQUIRED,
    load_episodes,
    method_specs,
    normalise_record,
)
from geoaac_gym.harness.report.summaries import (
    horizon_episode,
    horizon_histogram,
    method_summaries,
    pareto_positions,
    primitive_horizons,
    success_cell,
)
from geoaac_gym.harness.report.taxonomy import (
    FIXED_8,
    KINDS,
    control_of,
    display_name,
    is_adaptive,
    is_fixed,
    method_kind,
    method_order,
    run_tasks,
    samples_per_decision,
)
from geoaac_gym.selectors import MethodSpec

__all__ = [
    "BEST_FIXED",
    "COMPARISON_FIELDS",
    "FIXED_8",
    "HAND_MADE_RULES",
    "KINDS",
    "LEARNED_FAMILY",
    "MAIN_FAMILY",
    "OWN_CONTROL",
    "POOLED",
    "REQUIRED",
    "baseline_comparisons",
    "best_fixed",
    "control_of",
    "display_name",
    "format_summary",
    "format_table",
    "holm_family",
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


def success_table(
    episodes: Sequence[dict[str, Any]], *, specs: Mapping[str, MethodSpec] | None = None
) -> dict[str, Any]:
    """Success of every method on every task, with Wilson 95 % intervals.

    Returns:
        ``{"tasks", "methods", "cells": {task: {method: cell}}, "overall": {method: cell}}``,
        a cell ``{"successes", "n", "rate", "ci95"}`` (none where the method did not run the
        task). An overall cell pools the tasks and adds ``"mean_rate"`` (the mean of the
        per-task rates, the paper's average) and ``"tasks"`` (how many it averages).

    >>> t = success_table([{"task": "a", "method": "m", "success": s} for s in (1, 1, 0, 1)])
    >>> t["cells"]["a"]["m"]["rate"], t["overall"]["m"]["mean_rate"]
    (0.75, 0.75)
    """
    tasks = run_tasks(episodes)
    specs = method_specs(episodes) if specs is None else specs
    methods = method_order((e["method"] for e in episodes), specs=specs)
    counts: dict[tuple[str, str], list[int]] = {}
    for e in episodes:
        c = counts.setdefault((e["task"], e["method"]), [0, 0])
        c[0] += bool(e["success"])
        c[1] += 1
    cells = {
        task: {m: success_cell(*counts[(task, m)]) for m in methods if (task, m) in counts}
        for task in tasks
    }
    overall = {}
    for m in methods:
        rates = [row[m]["rate"] for row in cells.values() if m in row]
        pooled = success_cell(
            sum(row[m]["successes"] for row in cells.values() if m in row),
            sum(row[m]["n"] for row in cells.values() if m in row),
        )
        overall[m] = {**pooled, "mean_rate": sum(rates) / len(rates), "tasks": len(rates)}
    return {"tasks": tasks, "methods": methods, "cells": cells, "overall": overall}


def format_table(table: dict[str, Any], summaries: dict[str, dict[str, Any]] | None = None) -> str:
    """A :func:`success_table` as fixed-width text: cells ``rate % (successes/episodes)``, an
    ``overall`` row (the mean of the per-task rates, the pooled counts) and, with
    ``summaries`` (:func:`method_summaries`), the rows ``inferences / episode`` and ``mean
    horizon``; ``-``: not run (yet).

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
    """The terminal summary of a run: :func:`format_table` of its success table and cost for
    ``tasks`` and ``methods`` (default: those of ``episodes``), methods in report order.

    >>> eps = [{"task": "t", "method": m, "episode": 0, "success": m == "geoaac",
    ...         "inferences": n, "horizons": [h] * n} for m, n, h in (("geoaac", 3, 5), ("fixed-4", 4, 4))]
    >>> print(format_summary(eps, methods=["geoaac", "fixed-4", "fixed-8"]))
    task                  fixed-4    fixed-8  geoaac
    t                     0.0 (0/1)  -        100.0 (1/1)
    overall               0.0 (0/1)  -        100.0 (1/1)
    inferences / episode  4.00       -        3.00
    mean horizon          4.00       -        5.00
    """
    records = [normalise_record(e) for e in episodes]
    specs = method_specs(records)
    table = (
        success_table(records, specs=specs)
        if records
        else {"tasks": [], "cells": {}, "overall": {}}
    )
    table["tasks"] = list(tasks) if tasks is not None else table["tasks"]
    table["methods"] = method_order(
        methods if methods is not None else (e["method"] for e in records), specs=specs
    )
    return format_table(table, method_summaries(records, specs=specs) if records else {})


def percent(rate: float) -> str:
    """A rate as a percentage with one decimal (``0.5`` -> ``"50.0"``)."""
    return f"{100 * rate:.1f}"


def _pct_count(cell: dict[str, Any], key: str = "rate") -> str:
    return f"{percent(cell[key])} ({cell['successes']}/{cell['n']})"


def write_table_csv(path: Path, table: dict[str, Any]) -> None:
    """Write a :func:`success_table`'s rates as CSV: a row per task, then ``overall``."""
    methods = table["methods"]
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["task", *methods])
        for task in table["tasks"]:
            row = table["cells"][task]
            writer.writerow([task, *(row[m]["rate"] if m in row else "" for m in methods)])
        writer.writerow(["overall", *(table["overall"][m]["mean_rate"] for m in methods)])
