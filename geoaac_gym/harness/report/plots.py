"""The report's figures (Matplotlib without pyplot, via :mod:`geoaac_gym.harness.plotting`;
imported only when a figure is drawn)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.plotting import new_figure, save_figure
from geoaac_gym.harness.report.tables import horizon_episode, is_fixed

__all__ = ["write_plots"]


def write_plots(
    out: Path,
    episodes: Sequence[dict[str, Any]],
    summaries: dict[str, dict[str, Any]],
    by_primitive: dict[str, dict[str, dict[str, Any]]],
) -> dict[str, Path]:
    """Draw the report's figures into ``out``: ``{name: path}`` (``horizon_by_primitive``
    only when ``by_primitive`` holds something)."""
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
    if by_primitive:
        plots["horizon_by_primitive"] = _plot_primitive_horizons(
            out / "horizon_by_primitive.png", by_primitive
        )
    return plots


def _plot_success(path: Path, summaries: dict[str, dict[str, Any]]) -> Path:
    methods = list(summaries)
    rates = [summaries[m]["rate"] for m in methods]
    # max(0, ...): at a rate of exactly 0 or 1 the interval's end can round to just inside it.
    low = [max(0.0, r - summaries[m]["ci95"][0]) for m, r in zip(methods, rates, strict=True)]
    high = [max(0.0, summaries[m]["ci95"][1] - r) for m, r in zip(methods, rates, strict=True)]
    fig = new_figure(max(4.0, 0.9 * len(methods) + 2), 4.0)
    ax = fig.add_subplot()
    colors = ["tab:gray" if is_fixed(m) else "tab:blue" for m in methods]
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
    adaptive = [s for m, s in summaries.items() if not is_fixed(m)]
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
                if is_fixed(m) and low - pad <= s["mean_inferences"] <= high + pad
            ]
        )
        zoom.set_ylim(max(bottom - 0.05, -0.02), min(max(ys) + 0.03, 1.05))
        zoom.set_title("zoom on the adaptive methods")
    else:
        zoom.set_axis_off()
    return save_figure(fig, path)


def _draw_cost_benefit(ax: Any, summaries: dict[str, dict[str, Any]]) -> None:
    fixed = [m for m in summaries if is_fixed(m)]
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
            fmt="s" if is_fixed(m) else "o",
            color="tab:gray" if is_fixed(m) else "tab:blue",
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


def _plot_horizon_over_time(
    path: Path, episodes: Sequence[dict[str, Any]], summaries: dict[str, dict[str, Any]]
) -> Path:
    adaptive = [m for m, s in summaries.items() if s["adaptive"]]
    chosen = horizon_episode(episodes, adaptive) if adaptive else None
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
