"""The cost-benefit figure: success against policy inferences per episode, one marker and
one label per method (Matplotlib imported only when drawing).

A marker says the method's kind (:data:`~geoaac_gym.harness.report.figure_style.MARKERS`)
in the method's colour. Methods drawn alike at the same point (fixed-1, fixed-2 and fixed-4
when latency bounds them alike) share one marker and one label; markers that would cover one
another (GeoAAC and ``geoaac-latency`` at one point under hold latency) are set side by side,
centred where they were, so that every method's marker shows, and each label, in its
method's colour, sits by its own marker (:mod:`~geoaac_gym.harness.report.label_placement`).
Where the names cannot all be set clear of each other and near their markers (or there are
more than :data:`NAMED_POINTS`), the points are numbered and a key names them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

from geoaac_gym.harness.plotting import new_figure, renderer
from geoaac_gym.harness.report.figure_style import (
    FIXED_COLOR,
    method_colors,
    method_marker,
    percent_axis,
)
from geoaac_gym.harness.report.label_placement import (
    LABEL_SIZE,
    LabelPoint,
    place_named,
    shifted,
)
from geoaac_gym.harness.report.records import label_specs
from geoaac_gym.harness.report.taxonomy import display_name
from geoaac_gym.selectors import MethodSpec

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

__all__ = ["NAMED_POINTS", "cost_benefit_figure", "marker_size", "zoom_region"]

#: At most this many points are named in place; more get numbers and a key.
NAMED_POINTS = 12
#: Entries of a one-column key (the figure's height holds about 30 at the key's size).
_KEY_ROWS = 28
#: Markers whose centres are closer than this (points, on both axes) are set side by side,
#: this far apart.
_MARKER_GAP = 8.0

_Specs = Mapping[str, MethodSpec]


class _Group(NamedTuple):
    """Methods drawn alike at one point: one marker, one label."""

    methods: list[str]
    summary: dict[str, Any]
    color: str
    marker: str


def marker_size(marker: str) -> float:
    """The size (points) a cost-benefit marker is drawn at: a star larger than the rest."""
    return 8.0 if marker == "*" else 5.0


def _interval(s: dict[str, Any]) -> tuple[float, float]:
    return min(s["ci95"][0], s["rate"]), max(s["ci95"][1], s["rate"])


def zoom_region(
    summaries: dict[str, dict[str, Any]], *, specs: _Specs | None = None
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The zoom panel's ``(xlim, ylim)``: around the methods that are not fixed horizons (in
    inferences per episode, padded for their labels), and high enough for the whole 95 %
    interval of every method whose point falls in that x-range, fixed horizons included.
    ``None`` without such methods, or when the region would hold every method anyway."""
    run = label_specs(summaries, specs)
    others = [s for m, s in summaries.items() if not run[m].kind.is_fixed]
    if not others:
        return None
    xs = [s["mean_inferences"] for s in others]
    low, high = min(xs), max(xs)
    pad = max(0.25 * (high - low), 0.15 * high, 0.5)
    x0, x1 = max(low - pad, low / 2), high + pad  # x0 > 0: the overview's x-axis is log
    shown = [s for s in summaries.values() if x0 <= s["mean_inferences"] <= x1]
    if len(shown) == len(summaries):
        return None  # the overview is the zoom
    y0 = min(_interval(s)[0] for s in shown)
    y1 = max(_interval(s)[1] for s in shown)
    span = max(y1 - y0, 0.02)
    return (x0, x1), (y0 - 0.1 * span, y1 + 0.15 * span)


def _groups(summaries: dict[str, dict[str, Any]], specs: _Specs) -> list[_Group]:
    """One :class:`_Group` per point and look: methods with the same cost and success drawn
    with the same colour and marker share one; any other two methods have one each."""
    colors = method_colors(list(summaries), specs=specs)
    by_look: dict[tuple[Any, ...], list[str]] = {}
    for m, s in summaries.items():
        key = (s["mean_inferences"], s["rate"], *_interval(s), colors[m], method_marker(specs[m]))
        by_look.setdefault(key, []).append(m)
    return [
        _Group(ms, summaries[ms[0]], colors[ms[0]], method_marker(specs[ms[0]]))
        for ms in by_look.values()
    ]


def cost_benefit_figure(
    summaries: dict[str, dict[str, Any]], *, specs: _Specs | None = None
) -> Figure:
    """Success (Wilson 95 % interval) against policy inferences per episode, one labelled
    marker per method (methods drawn alike at the same point share one), the fixed horizons
    joined by a gray line; beside it a zoom on the other methods when they crowd a part of
    it (the dashed box). The cost axis is logarithmic when it spans a factor of 4 or more."""
    run = label_specs(summaries, specs)
    groups = _groups(summaries, run)
    if len(groups) <= NAMED_POINTS:
        fig, clean = _cost_benefit(summaries, groups, numbered=False, specs=run)
        if clean:
            return fig
    return _cost_benefit(summaries, groups, numbered=True, specs=run)[0]


def _cost_benefit(
    summaries: dict[str, dict[str, Any]], groups: list[_Group], numbered: bool, specs: _Specs
) -> tuple[Figure, bool]:
    """The figure of :func:`cost_benefit_figure`, named or numbered, and whether every
    label found a place clear of the others and near its marker."""
    zoom = zoom_region(summaries, specs=specs)
    names = [", ".join(display_name(specs[m]) for m in g.methods) for g in groups]
    key_width = _key_width(names) if numbered else 0.0
    panels = 2 if zoom else 1
    fig = new_figure((12.0 if zoom else 7.0) + key_width, 4.6)
    if numbered:
        ratios = [*([6.0 if zoom else 7.0] * panels), key_width]
        axes = list(fig.subplots(1, panels + 1, gridspec_kw={"width_ratios": ratios}))
        _draw_key(axes.pop(), groups, names)
    else:
        axes = list(fig.subplots(1, 2)) if zoom else [fig.add_subplot()]
    _frame_overview(axes[0], summaries, zoom)
    box = None if zoom is None else _frame_zoom(axes[1], axes[0], zoom)
    for ax in axes:
        _draw_fixed_line(ax, summaries, specs)
    fig.tight_layout()  # the final layout first: markers and labels are set in display space
    inside = [_in_zoom(g.summary, zoom) for g in groups]
    points = [
        LabelPoint(str(k + 1) if numbered else name, g.summary["mean_inferences"],
                   g.summary["rate"], g.color, *_interval(g.summary))
        for k, (name, g) in enumerate(zip(names, groups, strict=True))
    ]  # fmt: skip  # one point's fields together
    clean = True
    for panel, ax in enumerate(axes):
        mine = [k for k, z in enumerate(inside) if z == (panel == 1)]
        shifts = _dodges(ax, [points[k] for k in mine], [groups[k].marker for k in mine])
        shift = dict(zip(mine, shifts, strict=True))
        for k, g in enumerate(groups):
            _draw_markers(ax, g, shift.get(k, 0.0))
        labelled = [points[k]._replace(shift=shift[k]) for k in mine]
        rest = [points[k] for k in range(len(points)) if k not in shift]
        avoid = [box.get_window_extent(renderer(fig))] if box is not None and panel == 0 else []
        clean = place_named(ax, labelled, rest, avoid)[1] and clean
    return fig, clean


def _in_zoom(summary: dict[str, Any], zoom: Any) -> bool:
    if zoom is None:
        return False
    (x0, x1), (y0, y1) = zoom
    return bool(x0 <= summary["mean_inferences"] <= x1 and y0 <= summary["rate"] <= y1)


def _frame_overview(ax: Axes, summaries: dict[str, dict[str, Any]], zoom: Any) -> None:
    """Limits, scale, labels and title of the overview (every point, and the zoom's box)."""
    xs = [s["mean_inferences"] for s in summaries.values()]
    x_low, x_high = min(xs), max(xs)
    y_low = min(_interval(s)[0] for s in summaries.values())
    y_high = max(_interval(s)[1] for s in summaries.values())
    if zoom:
        (x0, x1), (y0, y1) = zoom
        x_low, x_high = min(x_low, x0), max(x_high, x1)
        y_low, y_high = min(y_low, y0), max(y_high, y1)
    span = max(y_high - y_low, 0.05)
    ax.set_ylim(y_low - 0.08 * span, y_high + 0.12 * span)
    if x_low > 0 and x_high >= 4 * x_low:
        from matplotlib.ticker import LogLocator, NullFormatter, StrMethodFormatter

        ax.set_xscale("log")
        ax.set_xlim(x_low / 1.35, x_high * 1.35)
        ax.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(StrMethodFormatter("{x:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("policy inferences per episode (log scale)")
    else:
        width = max(x_high - x_low, 0.1 * x_high, 1.0)
        ax.set_xlim(x_low - 0.15 * width, x_high + 0.15 * width)
        ax.set_xlabel("policy inferences per episode")
    ax.set_title("Success against inference cost (gray line: fixed horizons)", fontsize=10)
    _style_panel(ax)


def _frame_zoom(ax: Axes, overview: Axes, zoom: Any) -> Rectangle:
    """The zoom panel's limits and title, and the dashed box it draws on the overview."""
    from matplotlib.patches import Rectangle

    (x0, x1), (y0, y1) = zoom
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_xlabel("policy inferences per episode")
    ax.set_title("Zoom: the dashed box on the left", fontsize=10)
    _style_panel(ax)
    box = Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, linestyle="--", color="0.4")
    overview.add_patch(box)
    return box


def _style_panel(ax: Axes) -> None:
    ax.set_ylabel("success (Wilson 95% CI)")
    percent_axis(ax.yaxis)
    ax.grid(alpha=0.3)


def _dodges(ax: Axes, points: Sequence[LabelPoint], markers: Sequence[str]) -> list[float]:
    """The shift (points, to the right) of each point's marker in ``ax`` (limits and layout
    final): markers that would cover one another (centres closer than :data:`_MARKER_GAP`
    on both axes, transitively) are set side by side, :data:`_MARKER_GAP` apart (a star's
    size more), centred where they were; the others stay."""
    scale = 72.0 / ax.figure.dpi  # display pixels -> points
    centres = [ax.transData.transform((p.x, p.y)) * scale for p in points]
    cluster = list(range(len(points)))
    for i in range(len(points)):
        for j in range(i):
            dx, dy = abs(centres[i] - centres[j])
            if dx < _MARKER_GAP and dy < _MARKER_GAP:
                old, new = cluster[i], cluster[j]
                cluster = [new if c == old else c for c in cluster]
    shifts = [0.0] * len(points)
    for c in set(cluster):
        members = sorted(
            (k for k in range(len(points)) if cluster[k] == c), key=lambda k: (centres[k][0], k)
        )
        if len(members) < 2:
            continue
        gap = _MARKER_GAP + max(marker_size(markers[k]) for k in members) - marker_size("o")
        middle = sum(centres[k][0] for k in members) / len(members)
        for rank, k in enumerate(members):
            shifts[k] = middle + (rank - (len(members) - 1) / 2) * gap - centres[k][0]
    return shifts


def _draw_markers(ax: Axes, group: _Group, shift: float) -> None:
    """The marker and error bar of each method of ``group``, ``shift`` points right of its
    point (the marker's line carries the method's label as its ``gid``)."""
    s = group.summary
    x, y = s["mean_inferences"], s["rate"]
    low, high = _interval(s)
    for method in group.methods:
        drawn = ax.errorbar(
            x, y, yerr=[[y - low], [high - y]], fmt=group.marker, color=group.color,
            markersize=marker_size(group.marker), capsize=3, alpha=0.9, zorder=2,
            transform=shifted(ax, shift),
        )  # fmt: skip  # the marker's options together
        drawn.lines[0].set_gid(method)


def _draw_fixed_line(ax: Axes, summaries: dict[str, dict[str, Any]], specs: _Specs) -> None:
    """The fixed-h trade-off curve, against which the others are read."""
    fixed = sorted(
        (m for m in summaries if specs[m].kind.is_fixed),
        key=lambda m: summaries[m]["mean_inferences"],
    )
    if len(fixed) > 1:
        ax.plot(
            [summaries[m]["mean_inferences"] for m in fixed],
            [summaries[m]["rate"] for m in fixed],
            "-",
            color=FIXED_COLOR,
            alpha=0.6,
            zorder=1,
        )


def _key_width(names: Sequence[str]) -> float:
    """Inches for the key of numbered points: one column, or two past :data:`_KEY_ROWS`
    entries (about 0.055 in per character at the key's 7.5 pt, and the marker)."""
    longest = max((len(n) for n in names), default=0) + 4  # "12  " before the name
    columns = 1 if len(names) <= _KEY_ROWS else 2
    return columns * (0.055 * longest + 0.4)


def _draw_key(ax: Axes, groups: list[_Group], names: Sequence[str]) -> None:
    """The key of numbered points: marker, number and name(s) of each, in report order."""
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], linestyle="none", marker=g.marker, color=g.color,
               markersize=marker_size(g.marker) + 1, label=f"{k + 1}  {name}")
        for k, (g, name) in enumerate(zip(groups, names, strict=True))
    ]  # fmt: skip  # one handle's arguments together
    ax.set_axis_off()
    ax.legend(
        handles=handles, loc="center left", bbox_to_anchor=(0.0, 0.5), frameon=False,
        fontsize=LABEL_SIZE - 0.5, ncol=1 if len(handles) <= _KEY_ROWS else 2,
        handletextpad=0.3, labelspacing=0.35, borderaxespad=0.0, title="key",
        title_fontsize=LABEL_SIZE,
    )  # fmt: skip  # the legend's options in four lines, not twelve
