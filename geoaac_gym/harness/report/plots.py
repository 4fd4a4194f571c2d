"""The report's figures (Matplotlib without pyplot, :mod:`geoaac_gym.harness.plotting`;
imported only when a figure is drawn): success, cost against benefit
(:mod:`~geoaac_gym.harness.report.cost_benefit`), the horizons along an episode, their
distribution and their mean per motion primitive.

Rates and shares are drawn on percent axes. Every figure draws a method in the same colour
(:func:`~geoaac_gym.harness.report.figure_style.method_colors`), a shuffled control in its
method's colour but unlike it (a cross, a dashed line, hatched bars), and keeps its legend
off the data. ``specs``: the run's ``{label: spec}`` map.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.harness.plotting import new_figure, save_figure
from geoaac_gym.harness.report.cost_benefit import NAMED_POINTS, cost_benefit_figure, zoom_region
from geoaac_gym.harness.report.figure_style import (
    CONTROL_HATCH,
    CONTROL_LINESTYLE,
    FIXED_COLOR,
    MARKERS,
    is_control,
    method_colors,
    method_marker,
    percent_axis,
)
from geoaac_gym.harness.report.label_placement import label_box, place_labels
from geoaac_gym.harness.report.records import label_specs, method_specs
from geoaac_gym.harness.report.summaries import horizon_episode
from geoaac_gym.selectors import MethodSpec

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "FIXED_COLOR",
    "MARKERS",
    "NAMED_POINTS",
    "cost_benefit_figure",
    "horizon_by_primitive_figure",
    "horizon_distribution_figure",
    "horizon_over_time_figure",
    "label_box",
    "method_colors",
    "method_marker",
    "place_labels",
    "success_figure",
    "write_plots",
    "zoom_region",
]

_Specs = Mapping[str, MethodSpec]
#: Legend entries of one column beside a figure 4 inches high.
_LEGEND_ROWS = 16


def write_plots(
    out: Path,
    episodes: Sequence[dict[str, Any]],
    summaries: dict[str, dict[str, Any]],
    by_primitive: dict[str, dict[str, dict[str, Any]]],
    *,
    specs: _Specs | None = None,
) -> dict[str, Path]:
    """Draw the report's figures into ``out``: ``{name: path}`` (``horizon_by_primitive``
    only when ``by_primitive`` holds something). ``specs``: the run's (default
    :func:`~geoaac_gym.harness.report.records.method_specs` of ``episodes``)."""
    run = label_specs(summaries, method_specs(episodes) if specs is None else specs)
    plots = {
        "success": save_figure(success_figure(summaries, specs=run), out / "success.png"),
        "cost_benefit": save_figure(
            cost_benefit_figure(summaries, specs=run), out / "cost_benefit.png"
        ),
        "horizon_over_time": save_figure(
            horizon_over_time_figure(episodes, summaries, specs=run), out / "horizon_over_time.png"
        ),
        "horizon_distribution": save_figure(
            horizon_distribution_figure(summaries), out / "horizon_distribution.png"
        ),
    }
    if by_primitive:
        colors = method_colors(list(summaries), specs=run)
        plots["horizon_by_primitive"] = save_figure(
            horizon_by_primitive_figure(by_primitive, colors, specs=run),
            out / "horizon_by_primitive.png",
        )
    return plots


def success_figure(summaries: dict[str, dict[str, Any]], *, specs: _Specs | None = None) -> Figure:
    """Success per method, pooled over tasks, with its Wilson 95 % interval."""
    run = label_specs(summaries, specs)
    methods = list(summaries)
    rates = [summaries[m]["rate"] for m in methods]
    # max(0, ...): at a rate of exactly 0 or 1 the interval's end can round to just inside it.
    low = [max(0.0, r - summaries[m]["ci95"][0]) for m, r in zip(methods, rates, strict=True)]
    high = [max(0.0, summaries[m]["ci95"][1] - r) for m, r in zip(methods, rates, strict=True)]
    fig = new_figure(max(4.0, 0.9 * len(methods) + 2), 4.0)
    ax = fig.add_subplot()
    colors = [FIXED_COLOR if run[m].kind.is_fixed else "tab:blue" for m in methods]
    ax.bar(range(len(methods)), rates, yerr=[low, high], capsize=4, color=colors)
    ax.set_xticks(range(len(methods)), methods, rotation=30, ha="right")
    ax.set_ylim(0, 1.05)
    percent_axis(ax.yaxis)
    ax.set_ylabel("success (Wilson 95% CI)")
    ax.set_title("Success per method, pooled over tasks")
    ax.grid(axis="y", alpha=0.3)
    return fig


# ----------------------------------------------------------------------------- horizons


def horizon_over_time_figure(
    episodes: Sequence[dict[str, Any]],
    summaries: dict[str, dict[str, Any]],
    *,
    specs: _Specs | None = None,
) -> Figure:
    """The horizons each adaptive method chose along one episode that all of them ran: the
    one whose length, averaged over those methods, is the median (:func:`horizon_episode`)."""
    adaptive = [m for m, s in summaries.items() if s["adaptive"]]
    chosen = horizon_episode(episodes, adaptive) if adaptive else None
    fig = new_figure(8.5, 4.2)
    ax = fig.add_subplot()
    if chosen is None:
        ax.text(0.5, 0.5, "no adaptive method (all horizons constant)", ha="center")
        ax.set_axis_off()
        return fig
    task, i, records = chosen
    run = label_specs(summaries, specs)
    colors = method_colors(list(summaries), specs=run)
    seed = next((e["seed"] for e in records.values() if "seed" in e), None)
    for m, e in records.items():
        if not e["horizons"]:
            continue
        steps = [0]  # a decision comes after the actions of the chunks before it
        for h in e["horizons"][:-1]:
            steps.append(steps[-1] + h)
        end = steps[-1] + e["horizons"][-1]  # (the episode may cut the last chunk short)
        outcome = "success" if e["success"] else "failure"
        control = is_control(run[m])  # its method's colour, dashed, crosses
        ax.step(
            [*steps, end],
            [*e["horizons"], e["horizons"][-1]],
            where="post",
            color=colors[m],
            linestyle=CONTROL_LINESTYLE if control else "-",
            label=f"{m} ({outcome})",
        )
        ax.plot(steps, e["horizons"], "x" if control else "o", markersize=3, color=colors[m])
    ax.set_xlabel("chunk actions executed before the decision (held steps not counted)")
    ax.set_ylabel("chosen horizon")
    ax.set_title(
        f"Horizons chosen along {task}, episode {i}"
        + (f" (seed {seed})" if seed is not None else "")
        + "\na typical episode: its length, averaged over these methods, is the median",
        fontsize=10,
        x=0.0,  # from the axes' left edge over the legend beside them, not past the figure's
        horizontalalignment="left",
    )
    ax.grid(alpha=0.3)
    columns = 1 if len(records) <= _LEGEND_ROWS else 2
    ax.legend(
        loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, title="method", ncol=columns
    )
    fig.tight_layout()
    return fig


def horizon_by_primitive_figure(
    by_primitive: dict[str, dict[str, dict[str, Any]]],
    colors: Mapping[str, str],
    *,
    specs: _Specs | None = None,
) -> Figure:
    """The mean horizon of each method per motion primitive (± its standard error), bars in
    the methods' ``colors`` (a control's hatched), fixed-8 as a dashed line, the legend
    beside the axes."""
    from geoaac_gym.harness.phases import PRIMITIVES

    run = label_specs(by_primitive, specs)
    names = [p for p in PRIMITIVES if any(p in v for v in by_primitive.values())]
    entries = len(by_primitive) + 1
    columns = 1 if entries <= _LEGEND_ROWS else 2
    longest = max((len(m) for m in by_primitive), default=8)
    fig = new_figure(7.0 + columns * (0.07 * longest + 0.7), 4.0)
    ax = fig.add_subplot()
    width = 0.8 / max(len(by_primitive), 1)
    for j, (method, stats) in enumerate(by_primitive.items()):
        xs = [i + (j - (len(by_primitive) - 1) / 2) * width for i in range(len(names))]
        means = [stats[p]["mean_horizon"] if p in stats else float("nan") for p in names]
        errors = [stats[p]["sem"] if p in stats else float("nan") for p in names]
        color = colors.get(method)
        style: dict[str, Any] = {"color": color}
        if is_control(run[method]):  # its method's colour, hatched on white
            style = {"facecolor": "white", "edgecolor": color, "hatch": CONTROL_HATCH}
        ax.bar(xs, means, width, yerr=errors, capsize=2, label=method, **style)
    ax.axhline(8, color=FIXED_COLOR, linestyle="--", linewidth=1, label="fixed-8")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("mean chosen horizon")
    ax.set_title("Horizon per motion primitive (± s.e.)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(
        loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, title="method", ncol=columns
    )
    fig.tight_layout()
    return fig


def horizon_distribution_figure(summaries: dict[str, dict[str, Any]]) -> Figure:
    """Per method, the share of its decisions that chose each horizon."""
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
        percent_axis(ax.yaxis)
        ax.tick_params(labelbottom=True)  # sharex hides the upper rows' labels otherwise
        ax.set_title(f"{methods[k]} (mean {s['mean_horizon']:.2f})", fontsize=9)
        ax.set_xlabel("horizon")
        ax.set_ylabel("share of decisions")
    fig.suptitle("Chosen horizons, pooled over tasks")
    return fig
