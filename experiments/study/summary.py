"""The study's summary template: ``results/study/summary.md`` from the regimes' rows.

The evaluation regimes (``kind="evaluation"``) share cross-regime tables (success, the tests
against the baselines, the learned rules' own tests, GeoAAC against each method, cost, the
trade-off position, GeoAAC's horizon per motion primitive); every other regime (tuning,
motion scale) gets a section of its own. The tables come from
:mod:`geoaac_gym.harness.report.study_tables`.
"""

from __future__ import annotations

from typing import Any

from geoaac_gym.harness.report import LEARNED_FAMILY, holm_family, method_order
from geoaac_gym.harness.report.study_tables import (
    baseline_lines,
    baseline_tests_by_role,
    cost_cell,
    method_table,
    paired_cell,
    position_cell,
    primitive_lines,
    regime_lines,
    samples_cell,
    seconds_cell,
    success_cell,
    vs_cell,
    vs_fixed_cells,
)
from geoaac_gym.harness.study import TIMINGS_FILE, Study
from geoaac_gym.selectors import describe_label

#: The console's copy of the summary ends before this heading.
PREVIEW_UNTIL = "## GeoAAC against"

INTRO = (
    "Written by `geoaac-gym study --summary` from the regimes' `episodes.jsonl.gz`. "
    "Cells marked * hold fewer episodes than the regime asks for (a run still in progress). "
    "Every adaptive method is tested, paired per episode and pooled over tasks (exact "
    "McNemar), against the regime's **best fixed horizon** (the highest pooled success "
    "among its fixed horizons, a tie going to fewer inferences; chosen on the same "
    "episodes, which favours it), against fixed-8 and against its own shuffled control "
    "`shuffled[of=<method>]` (its own horizon distribution at random: a win says its "
    "timing carries information); the privileged phase reference against the best fixed "
    "horizon. **Holm**: p-values Holm–Bonferroni adjusted over all such tests of the "
    "regime (one family per regime; the learned rules' tests, added later, are a family "
    "of their own, so they leave the others' adjusted p-values as they were). Cost is "
    "given in policy inferences, in policy samples (MS draws N chunks per inference) and "
    "in measured policy seconds per episode. (ours): this project's variants, not the "
    "paper's rules; (control): a null control; (privileged): reads the simulator's true "
    "task phase."
)


def render_summary(study: Study, rows: list[dict[str, Any]]) -> str:
    """The summary's markdown: the evaluation regimes' tables, then one section per other
    regime, then where the timings and the per-regime reports are."""
    lines = ["# Study summary", "", INTRO, ""]
    evaluation = [r for r in rows if study.regimes[r["regime"]].kind == "evaluation"]
    if evaluation:
        lines += _evaluation_lines(study, evaluation)
    for row in rows:
        if study.regimes[row["regime"]].kind != "evaluation":
            lines += ["", f"## `{row['regime']}`: {row['description']}", ""]
            lines += regime_lines(row)
    lines += ["", f"Timings: `{TIMINGS_FILE}`. Per-regime detail: `<regime>/report/report.md`."]
    return "\n".join(lines) + "\n"


def _evaluation_lines(study: Study, rows: list[dict[str, Any]]) -> list[str]:
    """The cross-regime tables of the evaluation regimes."""
    methods = method_order(m for r in rows for m in r["methods"])
    per_task = sorted({study.regimes[r["regime"]].episodes for r in rows})
    lines = [
        "## Mean success over tasks (%), "
        f"{' or '.join(map(str, per_task))} paired episodes per task and method",
        "",
        *method_table(rows, methods, success_cell),
        "",
        "## Against the best fixed horizon, fixed-8 and the method's own shuffled control",
        "",
        *baseline_lines(rows),
        *_learned_lines(rows),
    ]
    sections = [
        (
            "GeoAAC against each method: wins / losses (pooled), exact McNemar p",
            [m for m in methods if m != "geoaac"],
            paired_cell,
        ),
        ("Policy inferences per episode", methods, cost_cell),
        (
            "Policy samples per episode (inferences × chunks drawn per decision: MS's N)",
            methods,
            samples_cell,
        ),
        (
            "Measured policy seconds per episode (—: not recorded; †: in some episodes only)",
            methods,
            seconds_cell,
        ),
        (
            "Against the fixed-horizon front (rival: best fixed-h at most as costly)",
            [m for m in methods if not describe_label(m).kind.is_fixed],
            position_cell,
        ),
    ]
    for heading, columns, cell in sections:
        lines += ["", f"## {heading}", "", *method_table(rows, columns, cell)]
    lines += [
        "",
        "## GeoAAC's mean horizon per motion primitive (`geoaac_gym.harness.phases`)",
        "",
        *primitive_lines(rows, "geoaac"),
    ]
    return lines


def _learned_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The learned rules' tests (their own Holm family per regime): against the best fixed
    horizon, GeoAAC, MS, SA, the rule's own control, and one learned rule against the other
    (the rule against its ablation)."""
    tested = [t for row in rows for t in row.get("baseline_tests", [])]
    if not any(t.get("family") == LEARNED_FAMILY for t in tested):
        return []
    lines = [
        "",
        "## The learned rules (issue 18): their own Holm family per regime",
        "",
        "| regime | method | success % | inferences / episode | vs best fixed | vs fixed-8 "
        "| vs geoaac | vs ms | vs sa | vs own control | vs the other learned rule |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        for method, mine in baseline_tests_by_role(row, LEARNED_FAMILY).items():
            rule = next((r for r in mine if holm_family(r) == LEARNED_FAMILY), None)
            cells = [
                *vs_fixed_cells(mine),
                *(vs_cell(mine.get(m)) for m in ("geoaac", "ms", "sa")),
                vs_cell(mine.get("own control")),
                vs_cell(mine.get(rule)) if rule else "—",
            ]
            m = row["methods"][method]
            lines.append(
                f"| `{row['regime']}` | {method} | {success_cell(m)} | {cost_cell(m)} | "
                + " | ".join(cells)
                + " |"
            )
    return lines
