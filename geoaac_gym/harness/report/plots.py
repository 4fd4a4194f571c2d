"""The report's figures (Matplotlib without pyplot, :mod:`geoaac_gym.harness.plotting`;
imported only when a figure is drawn).

Rates and shares are drawn on percent axes. In the cost-benefit figure a marker says the
method's kind (fixed horizons gray squares, adaptive rules circles, our variants diamonds,
shuffled controls crosses in their method's colour, the privileged reference a star) and
:func:`place_labels` names every point; where the names cannot all be set clear of each other
and near their points (or there are more than :data:`NAMED_POINTS`), the points are numbered
and a key names them. ``specs``: the run's ``{label: spec}`` map.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.harness.plotting import new_figure, renderer, save_figure
from geoaac_gym.harness.report.records import label_specs, method_specs
from geoaac_gym.harness.report.summaries import horizon_episode
from geoaac_gym.harness.report.taxonomy import display_name, method_kind
from geoaac_gym.selectors import MethodSpec

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.axis import Axis
    from matplotlib.backend_bases import RendererBase
    from matplotlib.figure import Figure
    from matplotlib.text import Annotation, Text
    from matplotlib.transforms import Bbox

__all__ = [
    "cost_benefit_figure",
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

#: Fixed horizons are gray squares; each other method gets its own colour (a circle).
FIXED_COLOR = "tab:gray"
_COLORS = (
    "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
    "tab:olive", "tab:cyan",
)  # fmt: skip  # a palette, not one colour a line
_LABEL_SIZE = 8
#: The marker of each method kind in the cost-benefit figure.
MARKERS = {"fixed": "s", "adaptive": "o", "ours": "D", "control": "X", "privileged": "*"}
#: At most this many points are named in place; more get numbers and a key.
NAMED_POINTS = 12
#: A name set further than this from its point (in points) reads as another's: numbers then.
_FAR_LABEL = 42.0
#: Entries of a one-column key (the figure's height holds about 30 at the key's size).
_KEY_ROWS = 28

_Specs = Mapping[str, MethodSpec]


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
        plots["horizon_by_primitive"] = _plot_primitive_horizons(
            out / "horizon_by_primitive.png",
            by_primitive,
            method_colors(list(summaries), specs=run),
        )
    return plots


def _percent_axis(axis: Axis) -> None:
    """Tick labels of a rate axis (values in [0, 1]) in %, with the fewest decimals that
    write every tick exactly (``95%`` beside ``100%``, ``97.5%`` beside ``98.0%``); ticks
    beyond [0 %, 100 %] stay unlabelled."""
    from matplotlib.ticker import FuncFormatter

    def decimals() -> int:
        ticks = [100 * t for t in axis.get_majorticklocs()]
        return next((d for d in range(4) if all(abs(t - round(t, d)) < 1e-6 for t in ticks)), 3)

    def label(value: float, _: int | None) -> str:  # no ticks past 0 % or 100 % (the labels' room)
        return f"{100 * value:.{decimals()}f}%" if -1e-9 <= value <= 1 + 1e-9 else ""

    axis.set_major_formatter(FuncFormatter(label))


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
    _percent_axis(ax.yaxis)
    ax.set_ylabel("success (Wilson 95% CI)")
    ax.set_title("Success per method, pooled over tasks")
    ax.grid(axis="y", alpha=0.3)
    return fig


# ----------------------------------------------------------------------------- cost-benefit


def method_colors(methods: Sequence[str], *, specs: _Specs | None = None) -> dict[str, str]:
    """Gray for the fixed horizons, a colour of its own for each other method (in order),
    a shuffled control the colour of the method it shuffles (when that one is drawn too):
    the same in every figure of a report."""
    run = label_specs(methods, specs)
    # the controls of a drawn method: the method each shuffles
    sources = {m: of for m, s in run.items() if (of := s.control_of) is not None and of in run}
    own = [m for m in methods if not run[m].kind.is_fixed and m not in sources]
    colors = {m: _COLORS[i % len(_COLORS)] for i, m in enumerate(own)}
    return {
        m: FIXED_COLOR if run[m].kind.is_fixed else colors.get(m) or colors[sources[m]]
        for m in methods
    }


def method_marker(method: str | MethodSpec) -> str:
    """The cost-benefit marker of a method: its kind's (:data:`MARKERS`)."""
    return MARKERS[method_kind(method)]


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


def _groups(
    summaries: dict[str, dict[str, Any]], specs: _Specs
) -> list[tuple[list[str], dict[str, Any], str]]:
    """One ``(methods, summary, colour)`` per distinct point: methods with the same cost and
    success (fixed-1, fixed-2 and fixed-4 when latency bounds them alike) share a label."""
    colors = method_colors(list(summaries), specs=specs)
    by_point: dict[tuple[float, float, float, float], list[str]] = {}
    for m, s in summaries.items():
        key = (s["mean_inferences"], s["rate"], *_interval(s))
        by_point.setdefault(key, []).append(m)
    return [(ms, summaries[ms[0]], colors[ms[0]]) for ms in by_point.values()]


def cost_benefit_figure(
    summaries: dict[str, dict[str, Any]], *, specs: _Specs | None = None
) -> Figure:
    """Success (Wilson 95 % interval) against policy inferences per episode, one labelled
    point per method (methods at the same point share a label), the fixed horizons joined by
    a gray line; beside it a zoom on the other methods when they crowd a part of it (the
    dashed box). The cost axis is logarithmic when it spans a factor of 4 or more."""
    run = label_specs(summaries, specs)
    groups = _groups(summaries, run)
    if len(groups) <= NAMED_POINTS:
        fig, clean = _cost_benefit(summaries, groups, numbered=False, specs=run)
        if clean:
            return fig
    return _cost_benefit(summaries, groups, numbered=True, specs=run)[0]


def _cost_benefit(
    summaries: dict[str, dict[str, Any]],
    groups: list[tuple[list[str], dict[str, Any], str]],
    numbered: bool,
    specs: _Specs,
) -> tuple[Figure, bool]:
    """The figure of :func:`cost_benefit_figure`, named or numbered, and whether every
    label found a place clear of the others and near its point."""
    colors = method_colors(list(summaries), specs=specs)
    zoom = zoom_region(summaries, specs=specs)
    panels = 2 if zoom else 1
    names = [", ".join(display_name(specs[m]) for m in ms) for ms, _, _ in groups]
    key_width = _key_width(names) if numbered else 0.0
    fig = new_figure((12.0 if zoom else 7.0) + key_width, 4.6)
    if numbered:
        ratios = [*([6.0 if zoom else 7.0] * panels), key_width]
        axes = list(fig.subplots(1, panels + 1, gridspec_kw={"width_ratios": ratios}))
        key_ax = axes.pop()
    else:
        axes = list(fig.subplots(1, 2)) if zoom else [fig.add_subplot()]
    full = axes[0]
    _draw_cost_benefit(full, summaries, colors, specs)
    xs = [s["mean_inferences"] for s in summaries.values()]
    x_low, x_high = min(xs), max(xs)
    y_low = min(_interval(s)[0] for s in summaries.values())
    y_high = max(_interval(s)[1] for s in summaries.values())
    if zoom:
        (x0, x1), (y0, y1) = zoom
        x_low, x_high = min(x_low, x0), max(x_high, x1)
        y_low, y_high = min(y_low, y0), max(y_high, y1)
    span = max(y_high - y_low, 0.05)
    full.set_ylim(y_low - 0.08 * span, y_high + 0.12 * span)
    if x_low > 0 and x_high >= 4 * x_low:
        from matplotlib.ticker import LogLocator, NullFormatter, StrMethodFormatter

        full.set_xscale("log")
        full.set_xlim(x_low / 1.35, x_high * 1.35)
        full.xaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        full.xaxis.set_major_formatter(StrMethodFormatter("{x:g}"))
        full.xaxis.set_minor_formatter(NullFormatter())
        full.set_xlabel("policy inferences per episode (log scale)")
    else:
        width = max(x_high - x_low, 0.1 * x_high, 1.0)
        full.set_xlim(x_low - 0.15 * width, x_high + 0.15 * width)
        full.set_xlabel("policy inferences per episode")
    full.set_title("Success against inference cost (gray line: fixed horizons)", fontsize=10)
    in_zoom: set[str] = set()
    if zoom:
        from matplotlib.patches import Rectangle

        (x0, x1), (y0, y1) = zoom
        right = axes[1]
        _draw_cost_benefit(right, summaries, colors, specs)
        right.set_xlim(x0, x1)
        right.set_ylim(y0, y1)
        right.set_xlabel("policy inferences per episode")
        right.set_title("Zoom: the dashed box on the left", fontsize=10)
        box = Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, linestyle="--", color="0.4")
        full.add_patch(box)
        in_zoom = {
            m for m, s in summaries.items()
            if x0 <= s["mean_inferences"] <= x1 and y0 <= s["rate"] <= y1
        }  # fmt: skip  # the condition on a line of its own
    if numbered:
        _draw_key(key_ax, groups, names, specs)
    fig.tight_layout()  # the final layout first: labels are placed in display coordinates
    points = [
        (str(k + 1) if numbered else name, s["mean_inferences"], s["rate"], color, *_interval(s))
        for k, (name, (_, s, color)) in enumerate(zip(names, groups, strict=True))
    ]
    inside = [ms[0] in in_zoom for ms, _, _ in groups]
    outside_points = [p for p, z in zip(points, inside, strict=True) if not z]
    zoom_points = [p for p, z in zip(points, inside, strict=True) if z]
    avoid = [box.get_window_extent(renderer(fig))] if zoom else []
    _, clean = _place(full, outside_points, zoom_points, avoid)
    if zoom:
        _, clean_zoom = _place(axes[1], zoom_points, outside_points, [])
        clean = clean and clean_zoom
    return fig, clean


def _key_width(names: Sequence[str]) -> float:
    """Inches for the key of numbered points: one column, or two past :data:`_KEY_ROWS`
    entries (about 0.055 in per character at the key's 7.5 pt, and the marker)."""
    longest = max((len(n) for n in names), default=0) + 4  # "12  " before the name
    columns = 1 if len(names) <= _KEY_ROWS else 2
    return columns * (0.055 * longest + 0.4)


def _draw_key(
    ax: Axes, groups: list[tuple[list[str], Any, str]], names: Sequence[str], specs: _Specs
) -> None:
    """The key of numbered points: marker, number and name(s) of each, in report order."""
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], linestyle="none", marker=method_marker(specs[ms[0]]), color=color,
               markersize=9 if method_marker(specs[ms[0]]) == "*" else 6,
               label=f"{k + 1}  {name}")
        for k, ((ms, _, color), name) in enumerate(zip(groups, names, strict=True))
    ]  # fmt: skip  # one handle's arguments together
    ax.set_axis_off()
    ax.legend(
        handles=handles, loc="center left", bbox_to_anchor=(0.0, 0.5), frameon=False,
        fontsize=_LABEL_SIZE - 0.5, ncol=1 if len(handles) <= _KEY_ROWS else 2,
        handletextpad=0.3, labelspacing=0.35, borderaxespad=0.0, title="key",
        title_fontsize=_LABEL_SIZE,
    )  # fmt: skip  # the legend's options in four lines, not twelve


def _draw_cost_benefit(
    ax: Axes, summaries: dict[str, dict[str, Any]], colors: dict[str, str], specs: _Specs
) -> None:
    fixed = sorted(
        (m for m in summaries if specs[m].kind.is_fixed),
        key=lambda m: summaries[m]["mean_inferences"],
    )
    if len(fixed) > 1:  # the fixed-h trade-off curve, against which the others are read
        ax.plot(
            [summaries[m]["mean_inferences"] for m in fixed],
            [summaries[m]["rate"] for m in fixed],
            "-",
            color=FIXED_COLOR,
            alpha=0.6,
            zorder=1,
        )
    for m, s in summaries.items():
        x, y = s["mean_inferences"], s["rate"]
        low, high = _interval(s)
        ax.errorbar(
            x,
            y,
            yerr=[[y - low], [high - y]],
            fmt=method_marker(specs[m]),
            color=colors[m],
            markersize=8 if method_marker(specs[m]) == "*" else 5,
            capsize=3,
            alpha=0.9,
            zorder=2,
        )
    ax.set_ylabel("success (Wilson 95% CI)")
    _percent_axis(ax.yaxis)
    ax.grid(alpha=0.3)


def label_box(text: Text, renderer: RendererBase) -> Bbox:
    """The display bounding box of a label's text alone (an annotation's own extent also
    covers its leader line)."""
    from matplotlib.text import Text

    if hasattr(text, "update_positions"):  # an annotation: place its text first
        text.update_positions(renderer)
    return Text.get_window_extent(text, renderer)


def _candidates() -> list[tuple[str, float, float, str, str]]:
    """Label positions, nearest first: ``(anchor, dx, dy, ha, va)``, offsets in points from
    the point (``anchor`` ``"point"``) or from the top or bottom end of its interval."""
    diagonal = ((1, 1), (1, -1), (-1, 1), (-1, -1))
    out: list[tuple[str, float, float, str, str]]
    out = [("point", 4 * ux, 3 * uy, "left" if ux > 0 else "right", "bottom" if uy > 0 else "top")
           for ux, uy in diagonal]  # fmt: skip  # one position a line
    out += [("top", 0, 2, "center", "bottom"), ("bottom", 0, -2, "center", "top")]
    out += [("point", 6, 0, "left", "center"), ("point", -6, 0, "right", "center")]
    directions = (*diagonal, (1, 0), (-1, 0), (0, 1), (0, -1))
    for radius in (12, 20, 30, 42, 56, 72):
        for ux, uy in directions:
            ha = "left" if ux > 0 else "right" if ux < 0 else "center"
            va = "bottom" if uy > 0 else "top" if uy < 0 else "center"
            out.append(("point", ux * radius, uy * radius * 0.7, ha, va))
    return out


def place_labels(
    ax: Axes,
    points: Sequence[tuple[str, float, float, str, float, float]],
    others: Sequence[tuple[Any, ...]] = (),
    avoid: Sequence[Bbox] = (),
) -> list[Annotation]:
    """Annotate each ``(label, x, y, colour, low, high)`` of ``ax`` (``low``–``high``: its
    error bar; limits and layout final) where the text lies inside the axes and overlaps no
    label placed before it, if possible also clear of every marker and error bar (those of
    ``others``, points of the same form drawn without a label here, included) and of the
    display boxes ``avoid``, and nearer its own point than any other; a label set further out
    gets a leader line. Returns the annotations, in the order of ``points``."""
    return _place(ax, points, others, avoid)[0]


def _place(
    ax: Axes,
    points: Sequence[tuple[str, float, float, str, float, float]],
    others: Sequence[tuple[Any, ...]],
    avoid: Sequence[Bbox],
) -> tuple[list[Annotation], bool]:
    """:func:`place_labels`, and whether every label is *clean*: inside the axes, clear of
    the labels before it and at most :data:`_FAR_LABEL` points from its point."""
    from matplotlib.transforms import Bbox

    agg = renderer(ax.figure)
    frame = ax.get_window_extent(agg)
    to_display = ax.transData.transform
    every = [*points, *others]
    display = [to_display((p[1], p[2])) for p in every]
    markers = [Bbox.from_bounds(px - 5, py - 5, 10, 10) for px, py in display]
    bars = [Bbox(to_display([(p[1], p[4]), (p[1], p[5])])).padded(2.0) for p in every]
    caps = [
        [
            Bbox.from_bounds(cx - 4, cy - 1, 8, 2)
            for cx, cy in to_display([(p[1], p[4]), (p[1], p[5])])
        ]
        for p in points
    ]
    placed: list[Any] = []
    labels = []
    clean = True
    for k, (label, x, y, color, low, high) in enumerate(points):
        anchors = {"point": (x, y), "top": (x, high), "bottom": (x, low)}
        best = None
        for rank, (anchor, dx, dy, ha, va) in enumerate(_candidates()):
            probe = ax.annotate(label, anchors[anchor], xytext=(dx, dy), textcoords="offset points",
                                ha=ha, va=va, fontsize=_LABEL_SIZE)  # fmt: skip  # a probe in two lines
            box = label_box(probe, agg).padded(1.0)
            probe.remove()
            inside = frame.x0 <= box.x0 and box.x1 <= frame.x1
            inside = inside and frame.y0 <= box.y0 and box.y1 <= frame.y1
            hard = (not inside) + sum(box.overlaps(b) for b in placed)
            soft = 10 * sum(box.overlaps(b) for b in markers)
            soft += sum(box.overlaps(b) for j, b in enumerate(bars) if j != k)
            soft += 3 * sum(box.overlaps(b) for b in avoid)
            # a label nearer another method's point than its own reads as that one's
            own = min(_distance(box, b) for b in (markers[k], *caps[k]))
            soft += 5 * any(_distance(box, m) < own + 6 for j, m in enumerate(markers) if j != k)
            cost = (hard, soft, rank)
            if best is None or cost < best[0]:
                best = (cost, anchor, dx, dy, ha, va)
            if hard == 0 and soft == 0:
                break
        assert best is not None
        (hard, _, _), anchor, dx, dy, ha, va = best
        clean = clean and hard == 0 and max(abs(dx), abs(dy)) <= _FAR_LABEL
        far = abs(dx) > 8 or abs(dy) > 8
        text = ax.annotate(
            label, anchors[anchor], xytext=(dx, dy), textcoords="offset points", ha=ha, va=va,
            fontsize=_LABEL_SIZE, color=color,
            arrowprops={"arrowstyle": "-", "color": color, "lw": 0.6, "shrinkA": 1, "shrinkB": 4}
            if far else None,
        )  # fmt: skip  # the leader line's options together
        placed.append(label_box(text, agg).padded(1.0))
        labels.append(text)
    return labels, clean


def _distance(box: Bbox, other: Bbox) -> float:
    """The gap between two display boxes (0 when they touch or overlap)."""
    dx = max(box.x0 - other.x1, 0.0, other.x0 - box.x1)
    dy = max(box.y0 - other.y1, 0.0, other.y0 - box.y1)
    return math.hypot(dx, dy)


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
    colors = method_colors(list(summaries), specs=specs)
    seed = next((e["seed"] for e in records.values() if "seed" in e), None)
    for m, e in records.items():
        if not e["horizons"]:
            continue
        steps = [0]  # a decision comes after the actions of the chunks before it
        for h in e["horizons"][:-1]:
            steps.append(steps[-1] + h)
        end = steps[-1] + e["horizons"][-1]  # (the episode may cut the last chunk short)
        outcome = "success" if e["success"] else "failure"
        ax.step(
            [*steps, end],
            [*e["horizons"], e["horizons"][-1]],
            where="post",
            color=colors[m],
            label=f"{m} ({outcome})",
        )
        ax.plot(steps, e["horizons"], "o", markersize=3, color=colors[m])
    ax.set_xlabel("chunk actions executed before the decision (held steps not counted)")
    ax.set_ylabel("chosen horizon")
    ax.set_title(
        f"Horizons chosen along {task}, episode {i}"
        + (f" (seed {seed})" if seed is not None else "")
        + "\na typical episode: its length, averaged over these methods, is the median",
        fontsize=10,
    )
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, title="method")
    fig.tight_layout()
    return fig


def _plot_primitive_horizons(
    path: Path, by_primitive: dict[str, dict[str, dict[str, Any]]], colors: dict[str, str]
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
        ax.bar(xs, means, width, yerr=errors, capsize=2, label=method, color=colors.get(method))
    ax.axhline(8, color=FIXED_COLOR, linestyle="--", linewidth=1, label="fixed-8")
    ax.set_xticks(range(len(names)), names)
    ax.set_ylabel("mean chosen horizon")
    ax.set_title("Horizon per motion primitive (± s.e.)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)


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
        _percent_axis(ax.yaxis)
        ax.tick_params(labelbottom=True)  # sharex hides the upper rows' labels otherwise
        ax.set_title(f"{methods[k]} (mean {s['mean_horizon']:.2f})", fontsize=9)
        ax.set_xlabel("horizon")
        ax.set_ylabel("share of decisions")
    fig.suptitle("Chosen horizons, pooled over tasks")
    return fig
