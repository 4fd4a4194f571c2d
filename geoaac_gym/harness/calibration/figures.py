"""The calibration's figures (Figs. 3, 5a, 5b, PNG) and its printed summary table.

Both read a :func:`~geoaac_gym.harness.calibration.run_calibration` result (JSON types).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from geoaac_gym.harness.plotting import new_figure, save_figure

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["FIGURES", "SUMMARY_K", "summary_table", "write_figures"]

#: The figures, by key: file names in ``out``.
FIGURES = {
    "fig3": "fig3_prefix_correlation.png",
    "fig5a": "fig5a_stagewise.png",
    "fig5b": "fig5b_temporal_correction.png",
}
#: The prefixes of the printed summary table.
SUMMARY_K = (1, 4, 8, 16)


def _array(values: Sequence[Any]) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def _band(ax: Axes, x: Sequence[float], entry: dict[str, Any], label: str, **style: Any) -> None:
    """A line with its 95 % interval as a shaded band."""
    (line,) = ax.plot(x, _array(entry["value"]), marker="o", markersize=3, label=label, **style)
    ax.fill_between(
        x,
        _array(entry["ci_low"]),
        _array(entry["ci_high"]),
        color=line.get_color(),
        alpha=0.2,
        linewidth=0,
    )


def _title(result: dict[str, Any]) -> str:
    counts = result["counts"]
    return (
        f"{result['policy']['name']}: {counts['observations_used']} observations × "
        f"{result['config']['samples']} samples"
    )


def write_figures(result: dict[str, Any], out: str | os.PathLike) -> dict[str, Path]:
    """Figs. 3, 5a and 5b of a :func:`run_calibration` result (PNG, Agg) in ``out``."""
    out = Path(out)
    return {
        name: save_figure(draw(result), out / FIGURES[name])
        for name, draw in (("fig3", _fig3), ("fig5a", _fig5a), ("fig5b", _fig5b))
    }


def _fig3(result: dict[str, Any]) -> Figure:
    k, fig3 = result["k"], result["fig3"]
    fig = new_figure(6.4, 4.0)
    ax = fig.add_subplot()
    _band(ax, k, fig3["U"], r"$U_k$ (Eq. 3)", color="tab:blue")
    _band(ax, k, fig3["U_tilde"], r"$\tilde U_k$ (Eq. 5)", color="tab:orange", linestyle="--")
    within = result.get("within_group") or {}
    if within.get("groups"):
        ax.plot(
            k,
            _array(within["U"]),
            color="tab:blue",
            linestyle=":",
            linewidth=1,
            label=rf"$U_k$ within task (mean of {within['groups']})",
        )
    ax.axhline(0.5, color="red", linestyle="--", linewidth=1, label=r"$\rho = 0.5$")
    ax.axhline(0.0, color="gray", linewidth=0.5)
    ax.set_xlabel("prefix length k")
    ax.set_ylabel(r"Spearman $\rho$ with $R_k$")
    ax.set_title(f"Prefix geometry vs leave-one-out variance\n{_title(result)}", fontsize=9)
    ax.set_xticks(k)
    ax.legend(fontsize=8)
    return fig


def _fig5a(result: dict[str, Any]) -> Figure:
    t, fig5a = result["t"], result["fig5a"]
    fig = new_figure(6.4, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True)
    _band(top, t, fig5a["mean_c_H"], r"mean $c_H^{(t)}$", color="tab:green")
    top.set_ylabel(r"local variation $c_H^{(t)}$")
    top.set_title(f"Stage-wise geometric reliability\n{_title(result)}", fontsize=9)
    top.legend(fontsize=8)
    _band(bottom, t, fig5a["rho_at_H"], r"$\rho(c_H^{(t)}, R_H)$", color="tab:purple")
    _band(
        bottom,
        t,
        fig5a["rho_mean_over_k"],
        r"$\rho(c_k^{(t)}, R_k)$, mean over k",
        color="tab:brown",
        linestyle="--",
    )
    bottom.axhline(0.0, color="gray", linewidth=0.5)
    bottom.set_xlabel("denoising transition t (t → t+1)")
    bottom.set_ylabel(r"Spearman $\rho$")
    bottom.set_xticks(t)
    bottom.legend(fontsize=8)
    return fig


def _fig5b(result: dict[str, Any]) -> Figure:
    k, fig3, fig5b = result["k"], result["fig3"], result["fig5b"]
    fig = new_figure(10.0, 4.0)
    left, right = fig.subplots(1, 2)
    _band(left, k, fig3["U"], r"$U_k$ (uncorrected)", color="tab:blue")
    _band(left, k, fig3["U_tilde"], r"$\tilde U_k$ (corrected)", color="tab:orange")
    left.set_xlabel("prefix length k")
    left.set_ylabel(r"Spearman $\rho$ with $R_k$")
    left.set_title("Effect of temporal correction", fontsize=9)
    left.set_xticks(k)
    left.legend(fontsize=8)
    _band(right, k, fig5b["difference"], r"$\rho(\tilde U_k) - \rho(U_k)$", color="tab:red")
    right.axhline(0.0, color="gray", linewidth=0.8)
    right.set_xlabel("prefix length k")
    right.set_ylabel(r"$\Delta\rho$ (paired bootstrap 95% CI)")
    right.set_title(_title(result), fontsize=9)
    right.set_xticks(k)
    right.legend(fontsize=8)
    return fig


# --- the summary table -----------------------------------------------------------------------


def _cell(entry: dict[str, Any], i: int | None = None) -> str:
    def pick(name: str) -> Any:
        value = entry[name]
        return value if i is None else value[i]

    value, low, high = pick("value"), pick("ci_low"), pick("ci_high")
    if value is None:
        return "n/a"
    bounds = "[n/a]" if low is None or high is None else f"[{low:+.3f}, {high:+.3f}]"
    return f"{value:+.3f} {bounds}"


def summary_table(result: dict[str, Any], ks: Sequence[int] = SUMMARY_K) -> str:
    """ρ_k of U and Ũ with their intervals at the prefixes ``ks`` (those within H).

    >>> entry = {"value": [0.5, 0.6], "ci_low": [0.4, 0.5], "ci_high": [0.6, 0.7]}
    >>> r = {"k": [1, 2], "fig3": {"U": entry, "U_tilde": entry},
    ...      "fig5b": {"difference_mean_over_k": {"value": 0.0, "ci_low": 0.0, "ci_high": 0.0}}}
    >>> print(summary_table(r, ks=(1, 2)))
    k  rho(U) [95% CI]          rho(U~) [95% CI]
    1  +0.500 [+0.400, +0.600]  +0.500 [+0.400, +0.600]
    2  +0.600 [+0.500, +0.700]  +0.600 [+0.500, +0.700]
    mean over k of rho(U~) - rho(U): +0.000 [+0.000, +0.000]
    """
    rows = [["k", "rho(U) [95% CI]", "rho(U~) [95% CI]"]]
    for k in ks:
        if k in result["k"]:
            i = result["k"].index(k)
            rows.append(
                [str(k), _cell(result["fig3"]["U"], i), _cell(result["fig3"]["U_tilde"], i)]
            )
    widths = [max(len(r[c]) for r in rows) for c in range(3)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    difference = _cell(result["fig5b"]["difference_mean_over_k"])
    lines.append(f"mean over k of rho(U~) - rho(U): {difference}")
    return "\n".join(lines)
