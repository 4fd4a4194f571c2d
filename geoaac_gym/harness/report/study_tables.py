"""Markdown tables of a study's summary rows (each one regime's
:func:`~geoaac_gym.harness.study.regime_summary`), for a study's summary template.

The ``*_cell`` functions format one method's entry of a row (``row["methods"][method]``);
:func:`method_table` lays a cell out as regimes × methods.

>>> m = {"mean_success": 0.5, "complete": False, "inferences_per_episode": 12.25}
>>> success_cell(m), cost_cell(m)
('50.0*', '12.2')
>>> method_table([{"regime": "clean", "methods": {"fixed-8": m}}], ["fixed-8", "ms"], success_cell)
['| regime | fixed-8 | ms |', '|---|---|---|', '| `clean` | 50.0* | — |']
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from geoaac_gym.harness.report import display_name

__all__ = [
    "baseline_lines",
    "baseline_tests_by_role",
    "cost_cell",
    "method_table",
    "paired_cell",
    "position_cell",
    "primitive_lines",
    "regime_lines",
    "samples_cell",
    "seconds_cell",
    "success_cell",
    "vs_cell",
    "vs_fixed_cells",
]

Row = dict[str, Any]
Cell = Callable[[dict[str, Any]], str]


def method_table(rows: Sequence[Row], methods: Sequence[str], cell: Cell) -> list[str]:
    """One line per regime, one column per method (kinds marked): ``cell`` of the method's
    entry, ``—`` where the regime did not run it."""
    header = " | ".join(map(display_name, methods))
    lines = [f"| regime | {header} |", "|---" * (len(methods) + 1) + "|"]
    for row in rows:
        cells = [cell(row["methods"][m]) if m in row["methods"] else "—" for m in methods]
        lines.append(f"| `{row['regime']}` | " + " | ".join(cells) + " |")
    return lines


def baseline_tests_by_role(
    row: Row, family: str | None = None
) -> dict[str, dict[str, dict[str, Any]]]:
    """``{method: {role: test}}`` of a row's baseline tests (of one Holm ``family`` only, if
    given); a test in several roles (best fixed and fixed-8) is listed under each."""
    tests: dict[str, dict[str, dict[str, Any]]] = {}
    for t in row.get("baseline_tests", []):
        if family is None or t.get("family") == family:
            for role in t["roles"]:
                tests.setdefault(t["method"], {})[role] = t
    return tests


def baseline_lines(rows: Sequence[Row]) -> list[str]:
    """One line per adaptive method (and privileged reference) and regime: wins / losses
    against the best fixed horizon, fixed-8 and its own control, p and Holm-adjusted p."""
    lines = [
        "| regime | method | success % | vs best fixed | vs fixed-8 | vs own control |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        for method, mine in baseline_tests_by_role(row).items():
            cells = [*vs_fixed_cells(mine), vs_cell(mine.get("own control"))]
            success = success_cell(row["methods"][method])
            lines.append(
                f"| `{row['regime']}` | {display_name(method)} | {success} | "
                + " | ".join(cells)
                + " |"
            )
    return lines + [
        "",
        "Cells: wins / losses of the method against the other (pooled over tasks), exact "
        "McNemar p, Holm-adjusted p; best fixed: which horizon it was. — : not run.",
    ]


def regime_lines(row: Row) -> list[str]:
    """The per-method table of one regime: success, cost, mean horizon and the test against
    its best fixed horizon."""
    tests = {t["method"]: t for t in row.get("baseline_tests", []) if "best fixed" in t["roles"]}
    lines = [
        "| method | success % | inferences / episode | samples / episode | policy s / episode "
        f"| mean horizon | vs best fixed ({row.get('best_fixed') or '—'}) |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, m in row["methods"].items():
        lines.append(
            f"| `{display_name(method)}` | {success_cell(m)} | {cost_cell(m)} "
            f"| {samples_cell(m)} | {seconds_cell(m)} | {m['mean_horizon']:.2f} "
            f"| {vs_cell(tests.get(method))} |"
        )
    return lines


def primitive_lines(rows: Sequence[Row], method: str) -> list[str]:
    """``method``'s mean horizon per motion primitive (:data:`~geoaac_gym.harness.phases.PRIMITIVES`),
    one line per regime."""
    from geoaac_gym.harness.phases import PRIMITIVES

    lines = [
        "| regime | " + " | ".join(PRIMITIVES) + " |",
        "|---" * (len(PRIMITIVES) + 1) + "|",
    ]
    for row in rows:
        mine = row.get("horizon_by_primitive", {}).get(method, {})
        cells = [f"{mine[p]:.2f}" if p in mine else "—" for p in PRIMITIVES]
        lines.append(f"| `{row['regime']}` | " + " | ".join(cells) + " |")
    return lines


# --- cells -----------------------------------------------------------------------------------


def vs_cell(test: dict[str, Any] | None, named: bool = False) -> str:
    """A baseline test: wins / losses, p and Holm p (``named``: the baseline first)."""
    if test is None:
        return "—"
    name = f"{test['baseline']}: " if named else ""
    if test["p_value"] is None:
        return f"{name}no pairs"
    return (
        f"{name}{test['wins']}/{test['losses']} "
        f"(p={test['p_value']:.2g}, Holm {test['p_holm']:.2g})"
    )


def vs_fixed_cells(tests: dict[str, dict[str, Any]]) -> list[str]:
    """The cells of a method's tests (by role) against the best fixed horizon (named) and
    fixed-8 (``= best fixed`` when it is that test)."""
    best, eight = tests.get("best fixed"), tests.get("fixed-8")
    same = eight is not None and eight is best
    return [vs_cell(best, named=True), "= best fixed" if same else vs_cell(eight)]


def success_cell(m: dict[str, Any]) -> str:
    """Mean success in %; ``*``: fewer episodes than the regime asks for."""
    return f"{100 * m['mean_success']:.1f}" + ("" if m["complete"] else "*")


def paired_cell(m: dict[str, Any]) -> str:
    """The pooled paired test against the regime's reference: wins / losses and p."""
    if m["wins"] is None:
        return "—"
    return f"{m['wins']}/{m['losses']} (p={m['p_value']:.2g})"


def position_cell(m: dict[str, Any]) -> str:
    """The trade-off position against the fixed-horizon front, with its rival."""
    if m["position"] is None:
        return "—"
    return m["position"] + (f" ({m['rival']})" if m["rival"] else "")


def cost_cell(m: dict[str, Any]) -> str:
    """Policy inferences per episode."""
    return f"{m['inferences_per_episode']:.1f}"


def samples_cell(m: dict[str, Any]) -> str:
    """Policy samples per episode."""
    return f"{m['samples_per_episode']:.1f}"


def seconds_cell(m: dict[str, Any]) -> str:
    """Measured policy seconds per episode; — unrecorded, † recorded in only some episodes."""
    seconds = m.get("policy_seconds_per_episode")
    if seconds is None:
        return "—"
    return f"{seconds:.3f}" + ("†" if m["policy_seconds_episodes"] < m["episodes"] else "")
