"""How every figure of a report draws a method: its colour, its marker, how a control is told
from the method it shuffles, and the percent axes (Matplotlib imported only when drawing).

Fixed horizons are gray; every other method gets a colour of its own, in report order, and a
shuffled control the colour of the method it shuffles, drawn unlike it: a cross in the
cost-benefit figure, a dashed line over time, hatched bars per primitive.

>>> colors = method_colors(["fixed-8", "ms", "geoaac", "shuffled[of=geoaac]"])
>>> colors["fixed-8"], colors["shuffled[of=geoaac]"] == colors["geoaac"] != colors["ms"]
('tab:gray', True)
>>> method_marker("shuffled[of=geoaac]"), is_control("shuffled[of=geoaac]"), is_control("ms")
('X', True, False)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from geoaac_gym.harness.report.records import label_specs
from geoaac_gym.harness.report.taxonomy import method_kind, spec_of
from geoaac_gym.selectors import MethodKind, MethodSpec

if TYPE_CHECKING:
    from matplotlib.axis import Axis

__all__ = [
    "CONTROL_HATCH",
    "CONTROL_LINESTYLE",
    "FIXED_COLOR",
    "MARKERS",
    "PALETTE",
    "is_control",
    "method_colors",
    "method_marker",
    "percent_axis",
]

#: The colour of the fixed horizons.
FIXED_COLOR = "tab:gray"
#: The colours of the other methods, in report order (a control takes its method's).
PALETTE = (
    "tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
    "tab:olive", "tab:cyan", "black", "goldenrod", "teal", "navy", "magenta", "yellowgreen",
    "maroon",
)  # fmt: skip  # a palette, not one colour a line
#: The marker of each method kind in the cost-benefit figure.
MARKERS = {"fixed": "s", "adaptive": "o", "ours": "D", "control": "X", "privileged": "*"}
#: A control's line along an episode (its method's is solid) and its bars' hatch.
CONTROL_LINESTYLE = "--"
CONTROL_HATCH = "////"


def method_colors(
    methods: Sequence[str], *, specs: Mapping[str, MethodSpec] | None = None
) -> dict[str, str]:
    """Gray for the fixed horizons, a colour of its own for each other method (in order),
    a shuffled control the colour of the method it shuffles (when that one is drawn too):
    the same in every figure of a report."""
    run = label_specs(methods, specs)
    # the controls of a drawn method: the method each shuffles
    sources = {m: of for m, s in run.items() if (of := s.control_of) is not None and of in run}
    own = [m for m in methods if not run[m].kind.is_fixed and m not in sources]
    colors = {m: PALETTE[i % len(PALETTE)] for i, m in enumerate(own)}
    return {
        m: FIXED_COLOR if run[m].kind.is_fixed else colors.get(m) or colors[sources[m]]
        for m in methods
    }


def method_marker(method: str | MethodSpec) -> str:
    """The cost-benefit marker of a method: its kind's (:data:`MARKERS`)."""
    return MARKERS[method_kind(method)]


def is_control(method: str | MethodSpec) -> bool:
    """A null control: drawn in its method's colour, and unlike it."""
    return spec_of(method).kind is MethodKind.CONTROL


def percent_axis(axis: Axis) -> None:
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
