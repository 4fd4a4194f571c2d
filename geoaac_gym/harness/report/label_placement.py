"""Where the cost-benefit figure's labels go: each beside its own point, clear of the others.

A point is a :class:`LabelPoint`: its label, its data position, its colour, its error bar
and the ``shift`` (in points, to the right) its marker is drawn at when it is moved off a
point another method's marker shares (:func:`shifted`). :func:`place_labels` tries the
positions of :func:`_candidates`, nearest first, in display coordinates (limits and layout
final).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple

from geoaac_gym.harness.plotting import renderer

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.backend_bases import RendererBase
    from matplotlib.text import Annotation, Text
    from matplotlib.transforms import Bbox, Transform

__all__ = ["LABEL_SIZE", "LabelPoint", "label_box", "place_labels", "place_named", "shifted"]

#: The labels' font size (pt).
LABEL_SIZE = 8
#: A name set further than this from its point (in points) reads as another's: numbers then.
_FAR_LABEL = 42.0


class LabelPoint(NamedTuple):
    """A point to label: ``label`` at (``x``, ``y``) in ``color``, its error bar from ``low``
    to ``high``, its marker drawn ``shift`` points right of it."""

    label: str
    x: float
    y: float
    color: str
    low: float
    high: float
    shift: float = 0.0


def shifted(ax: Axes, shift: float) -> Transform:
    """``ax``'s data coordinates, moved ``shift`` points to the right."""
    from matplotlib.transforms import ScaledTranslation

    return ax.transData + ScaledTranslation(shift / 72.0, 0.0, ax.figure.dpi_scale_trans)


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
    points: Sequence[Sequence[Any]],
    others: Sequence[Sequence[Any]] = (),
    avoid: Sequence[Bbox] = (),
) -> list[Annotation]:
    """Annotate each point of ``ax`` (a :class:`LabelPoint`, or its fields as a tuple:
    ``(label, x, y, colour, low, high)``; limits and layout final) where the text lies inside
    the axes and overlaps no label placed before it, if possible also clear of every marker
    and error bar (those of ``others``, points of the same form drawn without a label here,
    included) and of the display boxes ``avoid``, and nearer its own marker than any other;
    a label set further out gets a leader line. Returns the annotations, in the order of
    ``points``."""
    return place_named(ax, points, others, avoid)[0]


def place_named(
    ax: Axes,
    points: Sequence[Sequence[Any]],
    others: Sequence[Sequence[Any]],
    avoid: Sequence[Bbox],
) -> tuple[list[Annotation], bool]:
    """:func:`place_labels`, and whether every label is *clean*: inside the axes, clear of
    the labels before it and of every marker, nearer its own marker or error-bar end than
    any other method's, and at most :data:`_FAR_LABEL` points from its point."""
    from matplotlib.transforms import Bbox

    mine = [LabelPoint(*p) for p in points]
    every = [*mine, *(LabelPoint(*p) for p in others)]
    agg = renderer(ax.figure)
    frame = ax.get_window_extent(agg)

    def display(p: LabelPoint, y: float) -> Any:
        return shifted(ax, p.shift).transform((p.x, y))

    centres = [display(p, p.y) for p in every]
    markers = [Bbox.from_bounds(px - 5, py - 5, 10, 10) for px, py in centres]
    bars = [Bbox([display(p, p.low), display(p, p.high)]).padded(2.0) for p in every]
    caps = [
        [
            Bbox.from_bounds(cx - 4, cy - 1, 8, 2)
            for cx, cy in (display(p, p.low), display(p, p.high))
        ]
        for p in every
    ]
    # where a reader looks for a label's point: its marker and its error bar's two ends
    ends = [[marker, *cap] for marker, cap in zip(markers, caps, strict=True)]
    placed: list[Any] = []
    labels = []
    clean = True
    for k, p in enumerate(mine):
        anchors = {"point": (p.x, p.y), "top": (p.x, p.high), "bottom": (p.x, p.low)}
        where = shifted(ax, p.shift)
        best = None
        for rank, (anchor, dx, dy, ha, va) in enumerate(_candidates()):
            probe = ax.annotate(p.label, anchors[anchor], xycoords=where, xytext=(dx, dy),
                                textcoords="offset points", ha=ha, va=va, fontsize=LABEL_SIZE)  # fmt: skip  # a probe in two lines
            box = label_box(probe, agg).padded(1.0)
            probe.remove()
            inside = frame.x0 <= box.x0 and box.x1 <= frame.x1
            inside = inside and frame.y0 <= box.y0 and box.y1 <= frame.y1
            hard = (not inside) + sum(box.overlaps(b) for b in placed)
            covers = sum(box.overlaps(b) for b in markers)
            soft = 10 * covers
            soft += sum(box.overlaps(b) for j, b in enumerate(bars) if j != k)
            soft += 3 * sum(box.overlaps(b) for b in avoid)
            # a label as near another method's marker or bar end as its own reads as that one's
            own = min(_nearness(box, b) for b in ends[k])
            theirs = min((_nearness(box, b) for j, e in enumerate(ends) if j != k for b in e),
                         default=(math.inf, math.inf))  # fmt: skip  # the nearest of the others'
            soft += 5 * (theirs[0] < own[0] + 6)
            cost = (hard, theirs <= own, soft, rank)
            if best is None or cost < best[0]:
                best = (cost, anchor, dx, dy, ha, va, covers)
            if hard == 0 and soft == 0:
                break
        assert best is not None
        (hard, ambiguous, _, _), anchor, dx, dy, ha, va, covers = best
        clean = clean and not (hard or ambiguous or covers) and max(abs(dx), abs(dy)) <= _FAR_LABEL
        far = abs(dx) > 8 or abs(dy) > 8
        text = ax.annotate(
            p.label, anchors[anchor], xycoords=where, xytext=(dx, dy), textcoords="offset points",
            ha=ha, va=va, fontsize=LABEL_SIZE, color=p.color,
            arrowprops={"arrowstyle": "-", "color": p.color, "lw": 0.6, "shrinkA": 1, "shrinkB": 4}
            if far else None,
        )  # fmt: skip  # the leader line's options together
        placed.append(label_box(text, agg).padded(1.0))
        labels.append(text)
    return labels, clean


def _nearness(box: Bbox, other: Bbox) -> tuple[float, float]:
    """How near a label's box is to a point's box: the gap between them (to 0.1 pixel),
    then the distance between their centres (a label centred over its own bar end is
    nearer it than a bar end its edge reaches as well)."""
    centre = math.dist(
        ((box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2),
        ((other.x0 + other.x1) / 2, (other.y0 + other.y1) / 2),
    )
    return round(_distance(box, other), 1), centre


def _distance(box: Bbox, other: Bbox) -> float:
    """The gap between two display boxes (0 when they touch or overlap)."""
    dx = max(box.x0 - other.x1, 0.0, other.x0 - box.x1)
    dy = max(box.y0 - other.y1, 0.0, other.y0 - box.y1)
    return math.hypot(dx, dy)
