"""The text of ``report.md``: one function per section, joined by :func:`markdown_report`."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.report.comparisons import (
    BEST_FIXED,
    LEARNED_FAMILY,
    MAIN_FAMILY,
    OWN_CONTROL,
    POOLED,
    baseline_comparisons,
)
from geoaac_gym.harness.report.records import method_specs, run_transfers
from geoaac_gym.harness.report.summaries import pareto_positions, primitive_horizons
from geoaac_gym.harness.report.tables import percent
from geoaac_gym.harness.report.taxonomy import FIXED_8, KINDS, display_name, method_kind
from geoaac_gym.harness.rundir import RUN_FILE
from geoaac_gym.selectors import MethodKind, MethodSpec
from geoaac_gym.utils.progress import plural

__all__ = ["markdown_report"]


def markdown_report(
    source: Path,
    run_dir: Path,
    episodes: Sequence[dict[str, Any]],
    table: dict[str, Any],
    comparisons: list[dict[str, Any]] | None,
    reference: str | None,
    summaries: dict[str, dict[str, Any]],
    plots: dict[str, Path],
    out_dir: Path,
    *,
    specs: Mapping[str, MethodSpec] | None = None,
) -> str:
    """``report.md`` of a run: header, success table, every adaptive method against the best
    fixed horizon, fixed-8 and its own control (Holm-adjusted), paired comparisons against
    the reference (unless ``comparisons`` is ``None``), cost, trade-off position, horizon per
    primitive, plots (their paths relative to ``out_dir``). ``specs``: the run's (default
    :func:`~geoaac_gym.harness.report.records.method_specs` of ``episodes``)."""
    specs = method_specs(episodes) if specs is None else specs
    transfers = {m: p for m, p in run_transfers(run_dir).items() if m in specs}
    names = {m: _shown_name(spec, m in transfers) for m, spec in specs.items()}
    lines = _header(source, run_dir, episodes, table)
    lines += _success_section(table, names)
    lines += _transfer_note(transfers, run_dir)
    baselines = baseline_comparisons(episodes, summaries, specs=specs)
    lines += _baselines_section(baselines, summaries, names, specs)
    if comparisons is not None:
        lines += _comparisons_section(comparisons, reference, names)
    lines += _cost_section(summaries, names)
    lines += _pareto_section(pareto_positions(summaries, specs=specs), summaries, names)
    lines += _primitive_section(primitive_horizons(episodes, specs=specs), names)
    lines += _plots_section(plots, out_dir)
    return "\n".join(lines).rstrip() + "\n"


# ----------------------------------------------------------------------------- sections


def _shown_name(spec: MethodSpec, transfer: bool) -> str:
    """The name tables print: :func:`display_name`, with ``transfer`` beside the kind's mark
    for a learned rule run on another policy (``learned[path=mt10] (ours, transfer)``)."""
    if not transfer:
        return display_name(spec)
    marks = [KINDS[method_kind(spec)].strip("()"), "transfer"]
    return f"{spec.label} ({', '.join(m for m in marks if m)})"


def _transfer_note(transfers: Mapping[str, str], run_dir: Path) -> list[str]:
    """The paragraph naming the learned rules run on another policy than their own."""
    if not transfers:
        return []
    by_policy: dict[str, list[str]] = {}
    for method, trained in transfers.items():
        by_policy.setdefault(trained, []).append(f"`{method}`")
    sources = "; ".join(
        f"{', '.join(rules)} on the chunks of `{trained}`" for trained, rules in by_policy.items()
    )
    return [
        "",
        f"**transfer**: these learned rules were trained on another policy than this run's "
        f"(`{_run_policy(run_dir)}`): {sources}. Their rows test each rule on a policy it was "
        "not trained for.",
    ]


def _run_policy(run_dir: Path) -> str:
    try:
        return str(json.loads((run_dir / RUN_FILE).read_text(encoding="utf-8"))["spec"]["policy"])
    except (OSError, ValueError, KeyError, TypeError):
        return "another"


def _header(
    source: Path, run_dir: Path, episodes: Sequence[dict[str, Any]], table: dict[str, Any]
) -> list[str]:
    lines = [f"# Evaluation report: `{run_dir.name or run_dir}`", ""]
    lines += [
        f"- **episodes**: {len(episodes)} ({len(table['tasks'])} task(s) × "
        f"{len(table['methods'])} method(s)) from `{source}`"
    ]
    return lines + _run_header(run_dir)


def _success_section(table: dict[str, Any], names: Mapping[str, str]) -> list[str]:
    methods = table["methods"]
    lines = ["", "## Success rate (%)", ""]
    lines += _markdown_table(["task", *(names[m] for m in methods)], _md_success_rows(table))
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
            f"† {', '.join(names[m] for m in partial)}: the mean of fewer tasks than the others (not ranked).",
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
    return lines


def _comparisons_section(
    comparisons: list[dict[str, Any]], reference: str | None, names: Mapping[str, str]
) -> list[str]:
    lines = ["", f"## Paired comparisons: `{reference}` against each method", ""]
    lines += [
        "Episodes paired on (task, episode), i.e. the same initial state. **wins**: "
        f"`{reference}` succeeded and the other failed; **losses**: the reverse. p: exact "
        "two-sided McNemar test on the discordant pairs (pooled: all tasks' pairs).",
        "",
    ]
    if not comparisons:
        return [*lines, "No other method to compare with."]
    header = ["method", "task", "pairs", "wins", "losses", "both ✓", "both ✗", "p"]
    ordered = [r for r in comparisons if r["task"] == POOLED] + [
        r for r in comparisons if r["task"] != POOLED
    ]
    return lines + _markdown_table(
        header,
        (
            [
                names[r["method"]],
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


def _baselines_section(
    baselines: dict[str, Any],
    summaries: dict[str, Any],
    names: Mapping[str, str],
    specs: Mapping[str, MethodSpec],
) -> list[str]:
    rows, best = baselines["rows"], baselines["best_fixed"]
    if not rows:
        return []
    lines = ["", f"## Adaptive methods against {_baselines_named(rows)}", ""]
    if best is not None:
        s = summaries[best]
        lines += [
            f"Best fixed horizon of this run: **{best}** ({percent(s['rate'])} % pooled success, "
            f"{s['mean_inferences']:.2f} inferences per episode): the highest pooled success of "
            "the fixed horizons, a tie going to the fewer inferences. It is chosen on these same "
            "episodes, which favours it.",
            "",
        ]
    tests = sum(not math.isnan(r["p_value"]) for r in rows)
    lines += _markdown_table(
        ["method", "against", "pairs", "success % (method)", "success % (against)",
         "wins / losses", "p", "p (Holm)"],
        (
            [
                names[r["method"]],
                _against(r, names),
                str(r["pairs"]),
                _rate(r["method_rate"]),
                _rate(r["baseline_rate"]),
                f"{r['wins']} / {r['losses']}",
                _fmt_p(r["p_value"]),
                _fmt_p(r["p_holm"]),
            ]
            for r in rows
        ),
    )  # fmt: skip  # the header in two lines
    control = any(OWN_CONTROL in r["roles"] for r in rows)
    return lines + [
        "",
        "Episodes paired on (task, episode), pooled over tasks. **wins**: the method succeeded "
        "and the one it is tested against failed; **losses**: the reverse. p: exact two-sided "
        f"McNemar test on the discordant pairs; **p (Holm)**: {_holm_words(rows, tests)}."
        + (
            " **own control**: `shuffled[of=<method>]`, the method's own horizon distribution "
            "drawn at random (paired): a win says its *timing* carries information."
            if control
            else ""
        )
        + _marks_words(rows, specs),
    ]


def _baselines_named(rows: list[dict[str, Any]]) -> str:
    """What the section's methods are tested against, as its heading names them: ``"the best
    fixed horizon, fixed-8 and their own control"`` (those the rows hold)."""
    roles = {role for r in rows for role in r["roles"]}
    named = [
        words
        for role, words in (
            (BEST_FIXED, "the best fixed horizon"),
            (FIXED_8, FIXED_8),
            (OWN_CONTROL, "their own control"),
        )
        if role in roles
    ]
    if not named:
        return "other rules"
    return named[0] if len(named) == 1 else f"{', '.join(named[:-1])} and {named[-1]}"


#: The Holm families (:func:`~geoaac_gym.harness.report.comparisons.holm_family`) in words.
_FAMILY_WORDS = {LEARNED_FAMILY: "the learned rules", MAIN_FAMILY: "every other method"}


def _holm_words(rows: list[dict[str, Any]], tests: int) -> str:
    """How the p-values are adjusted: over the table's tests, or within each Holm family
    (the learned rules' tests are a family of their own)."""
    counts: dict[str, int] = {}
    for r in rows:
        if not math.isnan(r["p_value"]):
            counts[r["family"]] = counts.get(r["family"], 0) + 1
    if len(counts) <= 1:
        return (
            f"Holm–Bonferroni adjusted over the {tests} test(s) of this table (one family), so "
            "p (Holm) ≤ 0.05 keeps the chance of any false positive within a family at 5 %"
        )
    families = ", and ".join(
        f"the {plural(n, 'test')} of {_FAMILY_WORDS.get(name, name)}" for name, n in counts.items()
    )
    return (
        f"Holm–Bonferroni adjusted within each family of tests: {families}, the learned "
        "rules a family of their own so that adding one leaves every other adjusted p-value "
        "as it is; p (Holm) ≤ 0.05 keeps the chance of any false positive within a family at 5 %"
    )


#: What each kind's mark means, in the order the legend gives them.
_MARK_WORDS = {
    MethodKind.OURS: "(ours): this project's variants, not the paper's rules",
    MethodKind.CONTROL: "(control): a null control",
    MethodKind.PRIVILEGED: "(privileged): reads the simulator's true task phase, a reference "
    "no deployable rule has",
}


def _marks_words(rows: list[dict[str, Any]], specs: Mapping[str, MethodSpec]) -> str:
    """The legend of the kind marks the table shows (`` (ours): ...; (control): ...``)."""
    shown = {m for r in rows for m in (r["method"], r["baseline"])}
    kinds = {MethodKind.OURS if specs[m].kind.is_ours else specs[m].kind for m in shown}
    words = [text for kind, text in _MARK_WORDS.items() if kind in kinds]
    return f" {'; '.join(words)}." if words else ""


def _against(row: dict[str, Any], names: Mapping[str, str]) -> str:
    roles = row["roles"]
    if roles == [BEST_FIXED]:
        return f"best fixed: {row['baseline']}"
    if BEST_FIXED in roles:  # the best fixed horizon is also a named one (fixed-8)
        return f"best fixed = {row['baseline']}"
    if row["baseline"] in roles:
        return row["baseline"]
    return f"{', '.join(roles)}: {names[row['baseline']]}"


def _rate(rate: float) -> str:
    return "—" if math.isnan(rate) else percent(rate)


def _cost_section(summaries: dict[str, dict[str, Any]], names: Mapping[str, str]) -> list[str]:
    lines = ["", "## Cost per method (pooled over tasks)", ""]
    lines += _markdown_table(
        [
            "method",
            "success % [95% CI]",
            "inferences / episode",
            "samples / decision",
            "policy samples / episode",
            "policy s / episode",
            "env steps / episode",
            "mean horizon",
            "median horizon",
        ],
        (
            [
                names[m],
                f"{percent(s['rate'])} [{percent(s['ci95'][0])}, {percent(s['ci95'][1])}]",
                f"{s['mean_inferences']:.2f}",
                str(s["samples_per_decision"]),
                f"{s['mean_samples']:.2f}",
                _policy_seconds(s),
                f"{s['mean_length']:.1f}",
                f"{s['mean_horizon']:.2f}",
                f"{s['median_horizon']:g}",
            ]
            for m, s in summaries.items()
        ),
    )
    return lines + [
        "",
        "**policy samples / episode**: inferences × the chunks each decision draws (MS draws N "
        "per decision, every other method one). **policy s / episode**: the measured wall time "
        "of the policy's inference per episode (a batched call's time shared equally among its "
        "episodes); — where the records do not carry it, † where only some do (mean of those). "
        "Episodes end at their first success, so a method that succeeds more also runs "
        "shorter episodes: compare inferences per env step (1 / mean horizon) as well.",
    ]


def _policy_seconds(summary: dict[str, Any]) -> str:
    """Measured policy seconds per episode: — unrecorded, † recorded in only some episodes."""
    seconds = summary.get("mean_policy_seconds")
    if seconds is None:
        return "—"
    partial = summary["policy_seconds_episodes"] < summary["episodes"]
    return f"{seconds:.3f}" + (" †" if partial else "")


def _pareto_section(
    positions: dict[str, dict[str, Any]],
    summaries: dict[str, dict[str, Any]],
    names: Mapping[str, str],
) -> list[str]:
    if not positions:
        return []
    lines = ["", "## Against the fixed-horizon trade-off", ""]
    lines += _markdown_table(
        ["method", "success %", "inferences / episode", "position", "rival fixed-h"],
        (
            [
                names[m],
                percent(summaries[m]["rate"]),
                f"{summaries[m]['mean_inferences']:.2f}",
                p["position"],
                "—"
                if p["rival"] is None
                else f"{p['rival']} ({percent(p['rival_rate'])} at {p['rival_inferences']:.2f})",
            ]
            for m, p in positions.items()
        ),
    )
    return lines + [
        "",
        "**rival**: the most successful fixed horizon that costs no more inferences per "
        "episode. **above**: more successful than it (or no fixed horizon is as cheap); "
        "**on**: as successful; **below**: less successful, i.e. dominated. Point "
        "estimates: the paired tests above say which differences are more than noise.",
    ]


def _primitive_section(
    by_primitive: dict[str, dict[str, dict[str, Any]]], names: Mapping[str, str]
) -> list[str]:
    if not by_primitive:
        return []
    from geoaac_gym.harness.phases import PRIMITIVES

    shown = [p for p in PRIMITIVES if any(p in v for v in by_primitive.values())]
    lines = ["", "## Mean horizon per motion primitive", ""]
    lines += _markdown_table(
        ["method", *shown],
        (
            [
                names[m],
                *(
                    f"{v[p]['mean_horizon']:.2f} ({v[p]['share']:.0%})" if p in v else "—"
                    for p in shown
                ),
            ]
            for m, v in by_primitive.items()
        ),
    )
    return lines + [
        "",
        "Each decision is labelled by the first actions of its chunk "
        "(`geoaac_gym.harness.phases`: gripper change → grasp/release; gripper as at the start → "
        "reach (fast) or align (slow); gripper changed → transport (fast) or place "
        "(slow)). Cells: mean horizon (share of the method's decisions).",
    ]


def _plots_section(plots: dict[str, Path], out_dir: Path) -> list[str]:
    lines = ["", "## Plots", ""]
    for name, path in plots.items():
        rel = path.relative_to(out_dir).as_posix()
        lines += [f"### {name.replace('_', ' ')}", "", f"![{name}]({rel})", ""]
    return lines


# ----------------------------------------------------------------------------- helpers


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
    rate = percent(cell[key])
    return f"{f'**{rate}**' if bold else rate} ({cell['successes']}/{cell['n']})"


def _fmt_p(p: float | None) -> str:
    if p is None or math.isnan(p):
        return "—"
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


def _best(values: dict[str, float]) -> set[str]:
    """The keys of the highest value, ties (up to rounding) included."""
    finite = {k: v for k, v in values.items() if not math.isnan(v)}
    if not finite:
        return set()
    top = max(finite.values())
    return {k for k, v in finite.items() if math.isclose(v, top, rel_tol=1e-12, abs_tol=1e-15)}
