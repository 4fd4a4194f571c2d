"""Tables, paired tests and plots of an evaluation run: ``geoaac-gym report RUN_DIR``.

:func:`write_report` reads a run's episodes (:func:`load_episodes`) and writes into
``RUN_DIR/report/``: ``report.md`` (the tasks × methods success table, every adaptive method
against the best fixed horizon, fixed-8 and its own control with Holm-adjusted p-values, the
paired McNemar comparisons against a reference, cost, trade-off position, horizon per motion
primitive), ``table.csv``, ``comparisons.csv`` and the plots. Episodes are paired on
``(task, episode)``, the same reset seed. What the report says about a method comes from its
:class:`~geoaac_gym.selectors.MethodSpec` (:func:`method_specs`). Matplotlib is imported only
when plotting.

>>> mcnemar_exact(1, 9)
0.021484375
>>> method_order(["geoaac", "fixed-16", "sa", "fixed-4", "ms"])
['fixed-4', 'fixed-16', 'ms', 'sa', 'geoaac']
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.report.comparisons import (
    LEARNED_FAMILY,
    POOLED,
    baseline_comparisons,
    best_fixed,
    holm_family,
    paired_comparisons,
    write_comparisons_csv,
)
from geoaac_gym.harness.report.markdown import markdown_report
from geoaac_gym.harness.report.plots import write_plots
from geoaac_gym.harness.report.records import load_episodes, method_specs
from geoaac_gym.harness.report.summaries import (
    horizon_episode,
    horizon_histogram,
    method_summaries,
    pareto_positions,
    primitive_horizons,
)
from geoaac_gym.harness.report.tables import (
    format_summary,
    format_table,
    success_table,
    write_table_csv,
)
from geoaac_gym.harness.report.taxonomy import (
    control_of,
    display_name,
    is_adaptive,
    is_fixed,
    method_kind,
    method_order,
)
from geoaac_gym.harness.rundir import REPORT_DIR, episodes_path
from geoaac_gym.harness.stats import holm, mcnemar_exact

__all__ = [
    "LEARNED_FAMILY",
    "POOLED",
    "baseline_comparisons",
    "best_fixed",
    "control_of",
    "display_name",
    "format_summary",
    "format_table",
    "holm_family",
    "holm",
    "horizon_episode",
    "horizon_histogram",
    "is_adaptive",
    "is_fixed",
    "load_episodes",
    "mcnemar_exact",
    "method_kind",
    "method_order",
    "method_specs",
    "method_summaries",
    "paired_comparisons",
    "pareto_positions",
    "primitive_horizons",
    "success_table",
    "write_report",
    "write_report_from_episodes",
]


def write_report(
    run_dir: str | Path, out_dir: str | Path | None = None, reference: str | None = "geoaac"
) -> dict[str, Path]:
    """Write the report of a run; returns the written paths.

    Args:
        run_dir: the run directory (or its ``episodes.jsonl``).
        out_dir: where to write; default ``RUN_DIR/report/``.
        reference: the method the paired comparisons test the others against; ``None``
            leaves the comparisons out (``comparisons.csv`` is not written).

    Returns:
        ``{"report", "table", "comparisons", "success", "cost_benefit", "horizon_over_time",
        "horizon_distribution"}`` -> path (``"comparisons"`` only with a reference).

    Raises:
        FileNotFoundError, ValueError: as :func:`load_episodes`; ValueError also when
        ``reference`` is not a method of the run.
    """
    source = Path(run_dir)
    return write_report_from_episodes(load_episodes(source), source, out_dir, reference)


def write_report_from_episodes(
    episodes: Sequence[dict[str, Any]],
    source: str | Path,
    out_dir: str | Path | None = None,
    reference: str | None = "geoaac",
) -> dict[str, Path]:
    """:func:`write_report` of episodes already loaded (:func:`load_episodes`) from
    ``source``, the run directory or its episodes file."""
    source = Path(source)
    run_dir = source if source.is_dir() else source.parent
    specs = method_specs(episodes)
    comparisons = (
        None if reference is None else paired_comparisons(episodes, reference, specs=specs)
    )
    out = Path(out_dir) if out_dir is not None else run_dir / REPORT_DIR
    out.mkdir(parents=True, exist_ok=True)
    table = success_table(episodes, specs=specs)
    summaries = method_summaries(episodes, specs=specs)
    paths: dict[str, Path] = {"table": out / "table.csv"}
    write_table_csv(paths["table"], table)
    if comparisons is not None:
        paths["comparisons"] = out / "comparisons.csv"
        write_comparisons_csv(paths["comparisons"], comparisons)
    by_primitive = primitive_horizons(episodes, specs=specs)
    plots = write_plots(out, episodes, summaries, by_primitive, specs=specs)
    paths.update(plots)
    paths["report"] = out / "report.md"
    text = markdown_report(
        episodes_path(source), run_dir, episodes, table, comparisons, reference, summaries,
        plots, out, specs=specs,
    )  # fmt: skip  # the arguments in two lines, not nine
    paths["report"].write_text(text, encoding="utf-8")
    return paths
