"""The report's figures, read back from what Matplotlib drew (Agg, display coordinates): every
method's marker visible, each label in its method's colour and nearest its own marker, a
control drawn unlike its method, legends clear of the data."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_report import _drawn, _key, _study_summaries, _undisplay

from geoaac_gym.harness.report import method_order, method_summaries, plots
from geoaac_gym.harness.report.plots import (
    cost_benefit_figure,
    horizon_over_time_figure,
    label_box,
    method_colors,
    method_marker,
    write_plots,
)
from geoaac_gym.harness.stats import wilson_interval

#: A user's sweep under ``@delay-4`` (hold latency), pooled over 500 episodes:
#: ``geoaac-latency`` is GeoAAC there, record for record, so both sit at one point; GeoAAC's
#: control is drawn in GeoAAC's colour.
SHARED = {
    "fixed-1": (358, 77.83), "fixed-2": (411, 43.51), "fixed-4": (456, 21.88),
    "fixed-8": (490, 10.53), "fixed-12": (485, 7.74), "fixed-16": (484, 5.94),
    "ms": (491, 10.23), "sa": (484, 9.91), "geoaac": (495, 10.74), "geoaac-latency": (495, 10.74),
    "shuffled[of=geoaac]": (483, 11.27), "shuffled[of=ms]": (486, 10.07),
}  # fmt: skip  # a table of points
#: Many methods at one point (no room for their names: numbered), fixed horizons alike too.
PILED = {
    "fixed-1": (460, 23.47), "fixed-2": (460, 23.47), "fixed-4": (460, 23.47),
    "fixed-8": (432, 17.76), "geoaac": (405, 22.5), "geoaac-latency": (405, 22.5),
    "geoaac-nomotion": (405, 22.5), "shuffled[of=geoaac]": (405, 22.5), "ms": (419, 18.0),
    "sa": (453, 15.97), "phase-reference[far=4,near=12]": (405, 22.5),
    "geoaac[alpha=16.0,k_min=4]": (405, 22.5), "sa[attention_step=1]": (449, 16.2),
    "geoaac-scaled[alpha=15.1]": (410, 19.6),
}  # fmt: skip  # a table of points


def _summaries(points: dict[str, tuple[int, float]]) -> dict[str, dict]:
    rows = {
        m: {"rate": k / 500, "ci95": wilson_interval(k, 500), "mean_inferences": x,
            "adaptive": not m.startswith("fixed-")}
        for m, (k, x) in points.items()
    }  # fmt: skip  # one summary a line
    return {m: rows[m] for m in method_order(rows)}


def _hex(color) -> str:
    from matplotlib.colors import to_hex

    return to_hex(color)


def _markers(ax, summaries: dict[str, dict]) -> dict[str, tuple[float, float]]:
    """Each method's marker in ``ax``, in display coordinates: a line drawn with the
    method's marker and colour at the method's point (wherever a transform moved it)."""
    colors = method_colors(list(summaries))
    out = {}
    for m, s in summaries.items():
        for line in ax.lines:
            data = line.get_xydata()
            same = line.get_marker() == method_marker(m) and _hex(line.get_color()) == _hex(
                colors[m]
            )
            if same and len(data) == 1 and tuple(data[0]) == (s["mean_inferences"], s["rate"]):
                out.setdefault(m, tuple(line.get_transform().transform(data)[0]))
    return out


def _gap(box, point) -> tuple[float, float]:
    """How near a text box is to a display point: the gap between them (0 inside it), to 0.1
    pixel, then the distance from the box's centre (a tie of gaps goes to the point the text
    is centred on)."""
    dx = max(box.x0 - point[0], 0.0, point[0] - box.x1)
    dy = max(box.y0 - point[1], 0.0, point[1] - box.y1)
    centre = ((box.x0 + box.x1) / 2 - point[0], (box.y0 + box.y1) / 2 - point[1])
    return round((dx * dx + dy * dy) ** 0.5, 1), (centre[0] ** 2 + centre[1] ** 2) ** 0.5


def _ends(ax, summaries: dict[str, dict], markers: dict[str, tuple]) -> dict[str, list[tuple]]:
    """The display points a label may sit by: each method's marker and its error bar's ends."""
    out = {}
    for m, (x, y) in markers.items():
        s = summaries[m]
        low, high = min(s["ci95"][0], s["rate"]), max(s["ci95"][1], s["rate"])
        ends = [ax.transData.transform((s["mean_inferences"], v))[1] for v in (low, high)]
        out[m] = [(x, y), *((x, e) for e in ends)]
    return out


def _labels(ax, key: dict[str, list[str]]) -> list[tuple]:
    """``(text, methods)`` of each label of a data panel (a number of the key, or names)."""
    if key:
        return [(t, key[t.get_text()]) for t in ax.texts]
    return [(t, [_undisplay(n) for n in t.get_text().split(", ")]) for t in ax.texts]


@pytest.mark.parametrize("points", [SHARED, PILED, "hold-4", "async-4", "crowded"])
def test_every_method_shows_its_own_marker_and_its_label_sits_by_it_in_its_colour(
    points, tmp_path: Path
) -> None:
    """In each panel, for the methods labelled there: no marker covers another method's
    drawn unlike it (centres at least 0.75 of a marker apart), every label is in the colour
    of the methods it names (one colour), and the nearest marker or error-bar end to it is
    one of theirs."""
    summaries = _study_summaries(points) if isinstance(points, str) else _summaries(points)
    colors = method_colors(list(summaries))
    looks = {m: (colors[m], method_marker(m)) for m in summaries}
    fig = cost_benefit_figure(summaries)
    renderer = _drawn(fig, tmp_path)
    key = _key(fig)
    size = 0.75 * 5.0 * fig.dpi / 72  # 0.75 of the smallest marker, in pixels
    labelled = []
    for ax in [a for a in fig.axes if a.axison]:
        markers = _markers(ax, summaries)
        ends = _ends(ax, summaries, markers)
        named = _labels(ax, key)
        here = [m for _, ms in named for m in ms]
        labelled += here
        assert set(here) <= set(markers), set(here) - set(markers)
        for i, a in enumerate(here):
            for b in here[i + 1 :]:
                if looks[a] != looks[b]:
                    (ax_, ay), (bx, by) = markers[a], markers[b]
                    assert max(abs(ax_ - bx), abs(ay - by)) >= size, (a, b, markers[a])
        for text, methods in named:
            assert {colors[m] for m in methods} == {colors[methods[0]]}, methods
            assert _hex(text.get_color()) == _hex(colors[methods[0]]), (text.get_text(), methods)
            box = label_box(text, renderer)
            own = min(_gap(box, p) for m in methods for p in ends[m])
            nearest = min((*_gap(box, p), m) for m in ends if m not in methods for p in ends[m])
            assert own < nearest[:2], (text.get_text(), own, nearest)
    assert sorted(labelled) == sorted(summaries)  # each method labelled once


def _episode(method: str, horizons: list[int]) -> dict:
    task = "metaworld/button-press-topdown-v3@delay-4@shift-0.3"  # a long title
    return {"task": task, "method": method, "episode": 0, "seed": 1726529716,
            "success": True, "horizons": horizons, "inferences": len(horizons)}  # fmt: skip


def test_a_control_is_drawn_unlike_its_method_over_an_episode_and_no_two_methods_share_a_colour(
    tmp_path: Path,
) -> None:
    methods = ["ms", "geoaac", "sa", "geoaac-nomotion", "geoaac-uncorrected",
               "geoaac[alpha=16.0,k_min=4]", "geoaac-scaled[alpha=15.1]", "sa[attention_step=1]",
               "ms[move_threshold=3.0]", "learned[path=mt10]", "learned[path=mt10-nogeometry]",
               "phase-reference[far=4,near=12]", "shuffled[of=geoaac]", "shuffled[of=ms]",
               "shuffled[of=learned[path=mt10]]"]  # fmt: skip
    episodes = [_episode(m, [4 + k % 5, 12, 6]) for k, m in enumerate(methods)]
    fig = horizon_over_time_figure(episodes, method_summaries(episodes))
    renderer = _drawn(fig, tmp_path)
    (ax,) = fig.axes
    for box in (ax.title.get_window_extent(renderer), ax.get_legend().get_window_extent(renderer)):
        assert fig.bbox.x0 <= box.x0 and box.x1 <= fig.bbox.x1, box  # the title whole
    steps = {
        line.get_label().rsplit(" (", 1)[0]: line for line in ax.lines if line.get_label()[0] != "_"
    }
    assert set(steps) == set(methods)
    own = [m for m in methods if not m.startswith("shuffled")]
    assert len({_hex(steps[m].get_color()) for m in own}) == len(own)  # a colour each
    for control, method in (("shuffled[of=geoaac]", "geoaac"), ("shuffled[of=ms]", "ms")):
        assert _hex(steps[control].get_color()) == _hex(steps[method].get_color())
        assert steps[control].get_linestyle() != steps[method].get_linestyle(), control


def _by_primitive(methods: list[str]) -> dict[str, dict[str, dict]]:
    shares = {"reach": 0.7, "align": 0.05, "grasp/release": 0.02, "transport": 0.22, "place": 0.01}
    return {
        m: {p: {"decisions": 100, "share": share, "mean_horizon": 6.0 + (k + j) % 10,
                "sem": 0.3} for j, (p, share) in enumerate(shares.items())}
        for k, m in enumerate(methods)
    }  # fmt: skip  # one method's stats a line


@pytest.mark.parametrize("count", [4, 9, 15])
def test_the_primitive_figure_keeps_its_legend_off_the_bars_and_hatches_a_control(
    count: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The figure as the report writes it (its ``save_figure`` captured): the legend's box
    overlaps no bar and lies inside the figure; a control's bars are hatched, its method's
    not."""
    methods = ["ms", "geoaac", "sa", "geoaac-nomotion", "geoaac-uncorrected", "geoaac[alpha=16.0,k_min=4]",
               "sa[attention_step=1]", "learned[path=mt10]", "learned[path=mt10-nogeometry]",
               "geoaac-scaled[alpha=15.1]", "ms[move_threshold=3.0]", "geoaac[alpha=8.0,k_min=6]",
               "sa[attention_step=2]"][: count - 2] + ["shuffled[of=geoaac]", "shuffled[of=ms]"]  # fmt: skip
    by_primitive = _by_primitive(methods)
    summaries = {m: {} for m in methods}
    drawn = {}
    monkeypatch.setattr(
        plots, "save_figure", lambda fig, path: drawn.setdefault(path.name, fig) and path
    )
    monkeypatch.setattr(plots, "success_figure", lambda *a, **k: None)
    monkeypatch.setattr(plots, "cost_benefit_figure", lambda *a, **k: None)
    monkeypatch.setattr(plots, "horizon_over_time_figure", lambda *a, **k: None)
    monkeypatch.setattr(plots, "horizon_distribution_figure", lambda *a, **k: None)
    write_plots(tmp_path, [], summaries, by_primitive)
    fig = drawn["horizon_by_primitive.png"]
    renderer = _drawn(fig, tmp_path)
    (ax,) = fig.axes
    legend = ax.get_legend().get_window_extent(renderer)
    bars = {m: c for c in ax.containers if (m := c.get_label()) in methods}
    assert set(bars) == set(methods)
    for method, container in bars.items():
        for bar in container.patches:
            assert not legend.overlaps(bar.get_window_extent(renderer)), method
    figure = fig.bbox
    assert (
        figure.x0 <= legend.x0
        and legend.x1 <= figure.x1
        and figure.y0 <= legend.y0 <= legend.y1 <= figure.y1
    )
    for control, method in (("shuffled[of=geoaac]", "geoaac"), ("shuffled[of=ms]", "ms")):
        assert all(bar.get_hatch() for bar in bars[control].patches), control
        assert not any(bar.get_hatch() for bar in bars[method].patches), method
        assert _hex(bars[control].patches[0].get_edgecolor()) == _hex(
            bars[method].patches[0].get_facecolor()
        )
