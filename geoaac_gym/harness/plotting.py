"""Matplotlib figures without pyplot (no global state, no display): the reports' and the
analyses' one way to make and save a figure."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from matplotlib.backends.backend_agg import RendererAgg
    from matplotlib.figure import Figure, SubFigure

__all__ = ["new_figure", "renderer", "save_figure"]


def new_figure(width: float = 6.4, height: float = 4.0) -> Figure:
    """A figure on its own Agg canvas: no pyplot, no global backend switch."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    return fig


def renderer(fig: Figure | SubFigure) -> RendererAgg:
    """The renderer of a :func:`new_figure`'s Agg canvas (for measuring text in display
    coordinates)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas
    if not isinstance(canvas, FigureCanvasAgg):
        raise TypeError(f"a figure of new_figure() has an Agg canvas, got {type(canvas).__name__}")
    return canvas.get_renderer()


def save_figure(fig: Figure, path: Path) -> Path:
    """Lay out ``fig`` and save it to ``path``; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path)
    return path
