"""Tables, paired tests and plots of an evaluation run: ``geoaac-gym report RUN_DIR``.

A run directory holds ``episodes.jsonl`` — one JSON object per finished episode, with
``task``, ``method`` (the selector label), ``episode``, ``seed``, ``success``,
``episode_return``, ``length``, ``inferences``, ``horizons`` and ``seconds`` — and optionally
``run.json`` (free metadata: command, versions, commit). Episodes are *paired*: episode ``i``
of every method of a task starts from the same reset seed, so methods are compared episode by
episode with McNemar's exact test rather than as two independent proportions.

``geoaac-gym report RUN_DIR`` writes into ``RUN_DIR/report/``:

* ``report.md`` — the tasks × methods success table (the paper's Table III; best per row in
  bold), the paired comparisons of the reference (default ``geoaac``) against every other
  method, the per-method cost table and the plots;
* ``table.csv`` (success rates), ``comparisons.csv`` (paired counts and p-values);
* ``success.png``, ``cost_benefit.png``, ``horizon_over_time.png``,
  ``horizon_distribution.png`` and, when the records carry motion primitives
  (:mod:`geoaac_gym.harness.phases`), ``horizon_by_primitive.png`` (the paper's Fig. 4 analogue).

Matplotlib is imported only when plotting, so ``import geoaac_gym.harness.report`` stays cheap.

>>> mcnemar_exact(1, 9)
0.021484375
>>> method_order(["geoaac", "fixed-16", "sa", "fixed-4", "ms"])
['fixed-4', 'fixed-16', 'ms', 'sa', 'geoaac']
"""

from __future__ import annotations

import csv
import gzip
import json
import math
import re
import statistics
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.plotting import new_figure, save_figure
from geoaac_gym.harness.stats import mcnemar_exact, wilson_interval

__all__ = [
    "POOLED",
    "format_table",
    "horizon_histogram",
    "load_episodes",
    "mcnemar_exact",
    "method_order",
    "method_summaries",
    "paired_comparisons",
    "pareto_positions",
    "primitive_horizons",
    "success_table",
    "write_report",
]

#: The ``task`` of the comparison rows pooled over all tasks (task ids contain a ``/``).
POOLED = "pooled"

EPISODES_FILE = "episodes.jsonl"
RUN_FILE = "run.json"
_REQUIRED = ("task", "method", "episode", "success")
_FIXED = re.compile(r"fixed-(\d+)")
#: Adaptive selectors in the order the paper lists them; others follow alphabetically.
_NAMED_ORDER = ("ms", "sa", "geoaac")


# ----------------------------------------------------------------------------- loading


def load_episodes(run_dir_or_file: str | Path) -> list[dict[str, Any]]:
    """The episode records of a run: ``RUN_DIR/episodes.jsonl`` or a ``.jsonl`` file itself
    (gzipped ``episodes.jsonl.gz`` too, the form committed results take).

    A resumed run may write an episode twice: records are deduplicated on
    ``(task, method, episode)``, the last one kept (in the place of the first). A line that
    is not valid JSON — the truncated last line of a killed process, or the fragment a resumed
    run appended to — is skipped with a warning. Unknown keys are kept.

    Raises:
        FileNotFoundError: no such directory or file.
        ValueError: a record lacks a required key, or the file holds no episode.
    """
    path = _episodes_path(Path(run_dir_or_file))
    if not path.is_file():
        raise FileNotFoundError(f"no episodes file: {path}")
    records: dict[tuple[str, str, int], dict[str, Any]] = {}
    skipped: list[int] = []
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                skipped.append(lineno)
                continue
            if not isinstance(record, dict):
                skipped.append(lineno)
                continue
            record = _normalise(record, path, lineno)
            records[(record["task"], record["method"], record["episode"])] = record
    if skipped:
        warnings.warn(
            f"{path}: skipped {len(skipped)} unreadable line(s) (truncated or interleaved "
            f"writes): line(s) {', '.join(map(str, skipped[:10]))}"
            + (" ..." if len(skipped) > 10 else ""),
            stacklevel=2,
        )
    if not records:
        raise ValueError(f"{path}: no episode records found")
    return list(records.values())


def _episodes_path(path: Path) -> Path:
    """The episodes file of a run directory (plain, else gzipped) or the file itself."""
    if not path.is_dir():
        return path
    plain = path / EPISODES_FILE
    packed = path / (EPISODES_FILE + ".gz")  # as committed results are stored
    return plain if plain.is_file() or not packed.is_file() else packed


def _normalise(record: dict[str, Any], path: Path, lineno: int) -> dict[str, Any]:
    """Check the keys the report needs and coerce their types (JSON ints may be floats)."""
    missing = [key for key in _REQUIRED if key not in record]
    if missing:
        raise ValueError(f"{path}:{lineno}: episode record lacks {', '.join(missing)}")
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


def _tasks(episodes: Sequence[dict[str, Any]]) -> list[str]:
    """Tasks in order of first appearance (the order the run evaluated them)."""
    return list(dict.fromkeys(e["task"] for e in episodes))


def _is_fixed(method: str) -> bool:
    return _FIXED.fullmatch(method) is not None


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
    tasks = _tasks(episodes)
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


def _best(values: dict[str, float]) -> set[str]:
    """The keys of the highest value, ties (up to rounding) included."""
    finite = {k: v for k, v in values.items() if not math.isnan(v)}
    if not finite:
        return set()
    top = max(finite.values())
    return {k for k, v in finite.items() if math.isclose(v, top, rel_tol=1e-12, abs_tol=1e-15)}


def format_table(table: dict[str, Any]) -> str:
    """A :func:`success_table` as fixed-width text for a terminal (rates in %).

    >>> print(format_table(success_table([{"task": "a", "method": "m", "success": True}])))
    task     m
    a        100.0 (1/1)
    overall  100.0 (1/1)
    """
    methods = table["methods"]
    rows = [["task", *methods]]
    for task in table["tasks"]:
        row = table["cells"][task]
        rows.append([task, *(_pct_count(row[m]) if m in row else "-" for m in methods)])
    rows.append(["overall", *(_pct_count(table["overall"][m], "mean_rate") for m in methods)])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join(
        "  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows
    )


def _pct(rate: float) -> str:
    return f"{100 * rate:.1f}"


def _pct_count(cell: dict[str, Any], key: str = "rate") -> str:
    return f"{_pct(cell[key])} ({cell['successes']}/{cell['n']})"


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
    by_key = {(e["task"], e["method"], e["episode"]): e for e in episodes}
    tasks = _tasks(episodes)
    rows = []
    mismatched = 0
    for method in methods:
        if method == reference:
            continue
        pooled: list[tuple[bool, bool]] = []
        for task in tasks:
            pairs = []
            for (t, m, i), ref in by_key.items():
                other = by_key.get((task, method, i))
                if t != task or m != reference or other is None:
                    continue
                if _seed_mismatch(ref, other):
                    mismatched += 1
                    continue
                pairs.append((ref["success"], other["success"]))
            if pairs:
                rows.append(_pair_row(reference, method, task, pairs))
                pooled.extend(pairs)
        rows.append(_pair_row(reference, method, POOLED, pooled))
    if mismatched:
        warnings.warn(
            f"{mismatched} episode pair(s) have different reset seeds for the same (task, "
            "episode) and were left out: were the methods run with different --seed?",
            stacklevel=2,
        )
    return rows


def _seed_mismatch(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a.get("seed") is not None and b.get("seed") is not None and a["seed"] != b["seed"]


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
    calls per episode), ``mean_length`` (env steps per episode; NaN if not recorded),
    ``decisions``, ``mean_horizon`` and ``median_horizon`` (over all decisions), ``adaptive``
    (whether its horizons vary) and ``horizon_histogram`` (counts of ``1..max_horizon``;
    default the largest horizon in ``episodes``, so all methods share one axis).
    """
    max_horizon = _max_horizon(episodes) if max_horizon is None else max_horizon
    out = {}
    for method in method_order(e["method"] for e in episodes):
        mine = [e for e in episodes if e["method"] == method]
        horizons = [h for e in mine for h in e["horizons"]]
        lengths = [e["length"] for e in mine if "length" in e]
        successes = sum(e["success"] for e in mine)
        out[method] = {
            **_cell(successes, len(mine)),
            "episodes": len(mine),
            "mean_inferences": statistics.fmean(e["inferences"] for e in mine),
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
    fixed = {m: v for m, v in summaries.items() if _is_fixed(m)}
    out = {}
    for method, summary in summaries.items():
        if _is_fixed(method) or not summary.get("adaptive"):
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
        if _is_fixed(method):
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


# ----------------------------------------------------------------------------- markdown / csv


def _markdown_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines


def _md_success_rows(table: dict[str, Any]) -> list[list[str]]:
    """Table III rows: rate in % (bold where best in the row) and (successes/n)."""
    methods = table["methods"]
    rows = []
    for task in table["tasks"]:
        row = table["cells"][task]
        best = _best({m: cell["rate"] for m, cell in row.items()})
        rows.append([f"`{task}`", *(_md_cell(row.get(m), "rate", m in best) for m in methods)])
    overall = table["overall"]
    # a mean over fewer tasks is another average: it is marked and never the best
    complete = {m: c["mean_rate"] for m, c in overall.items() if c["tasks"] == len(table["tasks"])}
    best = _best(complete)
    rows.append(
        [
            "**overall**",
            *(
                _md_cell(overall[m], "mean_rate", m in best) + ("" if m in complete else " †")
                for m in methods
            ),
        ]
    )
    return rows


def _md_cell(cell: dict[str, Any] | None, key: str, bold: bool) -> str:
    if cell is None:
        return "–"
    rate = _pct(cell[key])
    return f"{f'**{rate}**' if bold else rate} ({cell['successes']}/{cell['n']})"


def _fmt_p(p: float) -> str:
    return f"{p:.3g}" if p >= 1e-3 else f"{p:.2e}"


def _run_header(run_dir: Path) -> list[str]:
    """``run.json`` as a bullet list (nested values as inline JSON)."""
    path = run_dir / RUN_FILE
    if not path.is_file():
        return []
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        return [f"- `{RUN_FILE}`: unreadable ({exc})"]
    if not isinstance(meta, dict):
        return [f"- `{RUN_FILE}`: `{json.dumps(meta)}`"]
    lines = []
    for key, value in meta.items():
        if isinstance(value, list) and all(isinstance(v, str) for v in value):
            value = " ".join(value)  # a command line
        text = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
        lines.append(f"- **{key}**: `{text}`")
    return lines


def _markdown(
    source: Path,
    run_dir: Path,
    episodes: Sequence[dict[str, Any]],
    table: dict[str, Any],
    comparisons: list[dict[str, Any]] | None,
    reference: str | None,
    summaries: dict[str, dict[str, Any]],
    plots: dict[str, Path],
    out_dir: Path,
) -> str:
    methods = table["methods"]
    lines = [f"# Evaluation report: `{run_dir.name or run_dir}`", ""]
    lines += [
        f"- **episodes**: {len(episodes)} ({len(table['tasks'])} task(s) × "
        f"{len(methods)} method(s)) from `{source}`"
    ]
    lines += _run_header(run_dir)
    lines += ["", "## Success rate (%)", ""]
    lines += _markdown_table(["task", *methods], _md_success_rows(table))
    lines += [
        "",
        "Cells: success rate in % (successes/episodes); the best method of each row in bold "
        "(ties all bold). **overall**: the mean of the per-task rates, with the successes and "
        "episodes pooled over tasks.",
    ]
    partial = [m for m, c in table["overall"].items() if c["tasks"] < len(table["tasks"])]
    if partial:
        lines += [
            "",
            f"† {', '.join(partial)}: the mean of fewer tasks than the others (not ranked).",
        ]
    unequal = [t for t in table["tasks"] if len({c["n"] for c in table["cells"][t].values()}) > 1]
    missing = [t for t in table["tasks"] if len(table["cells"][t]) < len(methods)]
    if unequal or missing:
        lines += [
            "",
            "**Note:** not every method ran the same episodes of "
            f"{', '.join(f'`{t}`' for t in dict.fromkeys(unequal + missing))}; "
            "compare those cells with care (the paired tests below use common episodes only).",
        ]
    if comparisons is not None:
        lines += ["", f"## Paired comparisons: `{reference}` against each method", ""]
        lines += [
            "Episodes paired on (task, episode), i.e. the same initial state. **wins**: "
            f"`{reference}` succeeded and the other failed; **losses**: the reverse. p: exact "
            "two-sided McNemar test on the discordant pairs (pooled: all tasks' pairs).",
            "",
        ]
        if not comparisons:
            lines += ["No other method to compare with."]
        else:
            header = ["method", "task", "pairs", "wins", "losses", "both ✓", "both ✗", "p"]
            ordered = [r for r in comparisons if r["task"] == POOLED] + [
                r for r in comparisons if r["task"] != POOLED
            ]
            lines += _markdown_table(
                header,
                (
                    [
                        r["method"],
                        "**pooled**" if r["task"] == POOLED else f"`{r['task']}`",
                        str(r["pairs"]),
                        str(r["wins"]),
                        str(r["losses"]),
                        str(r["both_success"]),
                        str(r["both_fail"]),
                        _fmt_p(r["p_value"]),
                    ]
                    for r in ordered
                ),
            )
    lines += ["", "## Cost per method (pooled over tasks)", ""]
    lines += _markdown_table(
        [
            "method",
            "success % [95% CI]",
            "inferences / episode",
            "env steps / episode",
            "mean horizon",
            "median horizon",
        ],
        (
            [
                m,
                f"{_pct(s['rate'])} [{_pct(s['ci95'][0])}, {_pct(s['ci95'][1])}]",
                f"{s['mean_inferences']:.2f}",
                f"{s['mean_length']:.1f}",
                f"{s['mean_horizon']:.2f}",
                f"{s['median_horizon']:g}",
            ]
            for m, s in summaries.items()
        ),
    )
    lines += [
        "",
        "Episodes end at their first success, so a method that succeeds more also runs "
        "shorter episodes: compare inferences per env step (1 / mean horizon) as well.",
    ]
    positions = pareto_positions(summaries)
    if positions:
        lines += ["", "## Against the fixed-horizon trade-off", ""]
        lines += _markdown_table(
            ["method", "success %", "inferences / episode", "position", "rival fixed-h"],
            (
                [
                    m,
                    _pct(summaries[m]["rate"]),
                    f"{summaries[m]['mean_inferences']:.2f}",
                    p["position"],
                    "—"
                    if p["rival"] is None
                    else f"{p['rival']} ({_pct(p['rival_rate'])} at {p['rival_inferences']:.2f})",
                ]
                for m, p in positions.items()
            ),
        )
        lines += [
            "",
            "**rival**: the most successful fixed horizon that costs no more inferences per "
            "episode. **above**: more successful than it (or no fixed horizon is as cheap); "
            "**on**: as successful; **below**: less successful, i.e. dominated. Point "
            "estimates: the paired tests above say which differences are more than noise.",
        ]
    by_primitive = primitive_horizons(episodes)
    if by_primitive:
        from geoaac_gym.harness.phases import PRIMITIVES

        names = [p for p in PRIMITIVES if any(p in v for v in by_primitive.values())]
        lines += ["", "## Mean horizon per motion primitive", ""]
        lines += _markdown_table(
            ["method", *names],
            (
                [
                    m,
                    *(
                        f"{v[p]['mean_horizon']:.2f} ({v[p]['share']:.0%})" if p in v else "—"
                        for p in names
                    ),
                ]
                for m, v in by_primitive.items()
            ),
        )
        lines += [
            "",
            "Each decision is labelled by the first actions of its chunk "
            "(`geoaac_gym.harness.phases`: gripper change → grasp/release; gripper as at the start → "
            "reach (fast) or align (slow); gripper changed → transport (fast) or place "
            "(slow)). Cells: mean horizon (share of the method's decisions).",
        ]
    lines += ["", "## Plots", ""]
    for name, path in plots.items():
        rel = path.relative_to(out_dir).as_posix()
        lines += [f"### {name.replace('_', ' ')}", "", f"![{name}]({rel})", ""]
    return "\n".join(lines).rstrip() + "\n"


def _write_table_csv(path: Path, table: dict[str, Any]) -> None:
    methods = table["methods"]
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["task", *methods])
        for task in table["tasks"]:
            row = table["cells"][task]
            writer.writerow([task, *(row[m]["rate"] if m in row else "" for m in methods)])
        writer.writerow(["overall", *(table["overall"][m]["mean_rate"] for m in methods)])


_COMPARISON_FIELDS = (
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


def _write_comparisons_csv(path: Path, comparisons: list[dict[str, Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=_COMPARISON_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(comparisons)


# ----------------------------------------------------------------------------- plots


def _plot_success(path: Path, summaries: dict[str, dict[str, Any]]) -> Path:
    methods = list(summaries)
    rates = [summaries[m]["rate"] for m in methods]
    # max(0, ...): at a rate of exactly 0 or 1 the interval's end can round to just inside it.
    low = [max(0.0, r - summaries[m]["ci95"][0]) for m, r in zip(methods, rates, strict=True)]
    high = [max(0.0, summaries[m]["ci95"][1] - r) for m, r in zip(methods, rates, strict=True)]
    fig = new_figure(max(4.0, 0.9 * len(methods) + 2), 4.0)
    ax = fig.add_subplot()
    colors = ["tab:gray" if _is_fixed(m) else "tab:blue" for m in methods]
    ax.bar(range(len(methods)), rates, yerr=[low, high], capsize=4, color=colors)
    ax.set_xticks(range(len(methods)), methods, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (Wilson 95% CI)")
    ax.set_title("Success per method, pooled over tasks")
    ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def _plot_cost_benefit(path: Path, summaries: dict[str, dict[str, Any]]) -> Path:
    fig = new_figure(11.0, 4.2)
    full, zoom = fig.subplots(1, 2)
    for ax in (full, zoom):
        _draw_cost_benefit(ax, summaries)
    full.set_title("Success against inference cost")
    adaptive = [s for m, s in summaries.items() if not _is_fixed(m)]
    if adaptive:  # the right panel: around the adaptive methods, where the labels crowd
        xs = [s["mean_inferences"] for s in adaptive]
        ys = [s["rate"] for s in adaptive]
        low, high = min(xs), max(xs)
        pad = max(0.25 * (high - low), 0.15 * high, 0.5)
        zoom.set_xlim(low - pad, high + pad)
        bottom = min(
            ys
            + [
                s["rate"]
                for m, s in summaries.items()
                if _is_fixed(m) and low - pad <= s["mean_inferences"] <= high + pad
            ]
        )
        zoom.set_ylim(max(bottom - 0.05, -0.02), min(max(ys) + 0.03, 1.05))
        zoom.set_title("zoom on the adaptive methods")
    else:
        zoom.set_axis_off()
    return save_figure(fig, path)


def _draw_cost_benefit(ax: Any, summaries: dict[str, dict[str, Any]]) -> None:
    fixed = [m for m in summaries if _is_fixed(m)]
    if len(fixed) > 1:  # the fixed-h trade-off curve, against which adaptive points are read
        ax.plot(
            [summaries[m]["mean_inferences"] for m in fixed],
            [summaries[m]["rate"] for m in fixed],
            "-",
            color="tab:gray",
            alpha=0.7,
            label="fixed-h",
        )
    for m, s in summaries.items():
        x, y = s["mean_inferences"], s["rate"]
        ax.errorbar(
            x,
            y,
            yerr=[[y - s["ci95"][0]], [s["ci95"][1] - y]],
            fmt="s" if _is_fixed(m) else "o",
            color="tab:gray" if _is_fixed(m) else "tab:blue",
            capsize=3,
            alpha=0.9,
        )
        ax.annotate(m, (x, y), textcoords="offset points", xytext=(5, 5), fontsize=8, clip_on=True)
    ax.set_xlabel("policy inferences per episode")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.05)
    ax.grid(alpha=0.3)
    if len(fixed) > 1:
        ax.legend(loc="best", fontsize=8)


def _horizon_episode(
    episodes: Sequence[dict[str, Any]], methods: Sequence[str]
) -> tuple[str, int, dict[str, dict[str, Any]]] | None:
    """A typical episode that all ``methods`` ran: of median length.

    Among the (task, episode) pairs every method ran, the one whose mean length over the
    methods is nearest the median of those means (the first in run order on ties); records
    without a length count as length 0, so the first common episode is then chosen.
    """
    by_key = {(e["task"], e["method"], e["episode"]): e for e in episodes}
    common = []
    for task in _tasks(episodes):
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


def _plot_horizon_over_time(
    path: Path, episodes: Sequence[dict[str, Any]], summaries: dict[str, dict[str, Any]]
) -> Path:
    adaptive = [m for m, s in summaries.items() if s["adaptive"]]
    chosen = _horizon_episode(episodes, adaptive) if adaptive else None
    fig = new_figure(7.0, 4.0)
    ax = fig.add_subplot()
    if chosen is None:
        ax.text(0.5, 0.5, "no adaptive method (all horizons constant)", ha="center")
        ax.set_axis_off()
        return save_figure(fig, path)
    task, i, records = chosen
    for m, e in records.items():
        if not e["horizons"]:
            continue
        steps = [0]  # a decision comes after the actions of the chunks before it
        for h in e["horizons"][:-1]:
            steps.append(steps[-1] + h)
        end = steps[-1] + e["horizons"][-1]  # (the episode may cut the last chunk short)
        outcome = "success" if e["success"] else "failure"
        (line,) = ax.step(
            [*steps, end],
            [*e["horizons"], e["horizons"][-1]],
            where="post",
            label=f"{m} ({outcome})",
        )
        ax.plot(steps, e["horizons"], "o", markersize=3, color=line.get_color())
    ax.set_xlabel("chunk actions executed before the decision (held steps not counted)")
    ax.set_ylabel("chosen horizon")
    ax.set_title(
        f"{task}, episode {i}" + (f" (seed {e['seed']})" if "seed" in e else "") + ", median length"
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)


def _plot_primitive_horizons(
    path: Path, by_primitive: dict[str, dict[str, dict[str, Any]]]
) -> Path:
    from geoaac_gym.harness.phases import PRIMITIVES

    names = [p for p in PRIMITIVES if any(p in v for v in by_primitive.values())]
    fig = new_figure(7.0, 4.0)
    ax = fig.add_subplot()
    width = 0.8 / max(len(by_primitive), 1)
    for j, (method, stats) in enumerate(by_primitive.items()):
        xs = [i + (j - (len(by_primitive) - 1) / 2) * width for i in range(len(names))]
        means = [stats[p]["mean_horizon"] if p in stats else float("nan") for p in names]
        errors = [stats[p]["sem"] if p in stats else float("nan") for p in names]
        ax.bar(xs, means, width, yerr=errors, capsize=2, label=method)
    ax.axhline(8, color="tab:gray", linestyle="--", linewidth=1, label="fixed-8")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("mean chosen horizon")
    ax.set_title("Horizon per motion primitive (± s.e.)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)


def _plot_horizon_distribution(path: Path, summaries: dict[str, dict[str, Any]]) -> Path:
    from matplotlib.ticker import MaxNLocator

    methods = list(summaries)
    cols = min(3, len(methods))
    rows = math.ceil(len(methods) / cols)
    fig = new_figure(3.2 * cols, 2.4 * rows + 0.4)
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True)
    for k, ax in enumerate(axes.flat):
        if k >= len(methods):
            ax.set_axis_off()
            continue
        s = summaries[methods[k]]
        counts = s["horizon_histogram"]
        total = sum(counts) or 1
        ax.bar(range(1, len(counts) + 1), [c / total for c in counts], width=0.8)
        ax.set_xlim(0.4, len(counts) + 0.6)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.tick_params(labelbottom=True)  # sharex hides the upper rows' labels otherwise
        ax.set_title(f"{methods[k]} (mean {s['mean_horizon']:.2f})", fontsize=9)
        ax.set_xlabel("horizon")
        ax.set_ylabel("fraction of decisions")
    fig.suptitle("Chosen horizons, pooled over tasks")
    return save_figure(fig, path)


# ----------------------------------------------------------------------------- report


def write_report(
    run_dir: str | Path, out_dir: str | Path | None = None, reference: str | None = "geoaac"
) -> dict[str, Path]:
    """Write the report of a run (see the module docstring); returns the written paths.

    Args:
        run_dir: the run directory (or its ``episodes.jsonl``).
        out_dir: where to write; default ``RUN_DIR/report/``.
        reference: the method the paired comparisons test the others against; ``None``
            leaves the comparisons out (``comparisons.csv`` is not written).

    Returns:
        ``{"report", "table", "comparisons", "success", "cost_benefit", "horizon_over_time",
        "horizon_distribution"}`` -> path (``"comparisons"`` only with a reference).

    Raises:
        FileNotFoundError, ValueError: as :func:`load_episodes`; ValueError also when
        ``reference`` is not a method of the run.
    """
    source = Path(run_dir)
    episodes = load_episodes(source)
    return _write_report(episodes, source, out_dir, reference)


def _write_report(
    episodes: list[dict[str, Any]],
    source: Path,
    out_dir: str | Path | None,
    reference: str | None,
) -> dict[str, Path]:
    run_dir = source if source.is_dir() else source.parent
    comparisons = None if reference is None else paired_comparisons(episodes, reference)
    out = Path(out_dir) if out_dir is not None else run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    table = success_table(episodes)
    summaries = method_summaries(episodes)
    paths: dict[str, Path] = {"table": out / "table.csv"}
    _write_table_csv(paths["table"], table)
    if comparisons is not None:
        paths["comparisons"] = out / "comparisons.csv"
        _write_comparisons_csv(paths["comparisons"], comparisons)
    plots = {
        "success": _plot_success(out / "success.png", summaries),
        "cost_benefit": _plot_cost_benefit(out / "cost_benefit.png", summaries),
        "horizon_over_time": _plot_horizon_over_time(
            out / "horizon_over_time.png", episodes, summaries
        ),
        "horizon_distribution": _plot_horizon_distribution(
            out / "horizon_distribution.png", summaries
        ),
    }
    by_primitive = primitive_horizons(episodes)
    if by_primitive:
        plots["horizon_by_primitive"] = _plot_primitive_horizons(
            out / "horizon_by_primitive.png", by_primitive
        )
    paths.update(plots)
    paths["report"] = out / "report.md"
    text = _markdown(
        _episodes_path(source),
        run_dir,
        episodes,
        table,
        comparisons,
        reference,
        summaries,
        plots,
        out,
    )
    paths["report"].write_text(text, encoding="utf-8")
    return paths


# ----------------------------------------------------------------------------- CLI
