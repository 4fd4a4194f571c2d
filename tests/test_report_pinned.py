"""The committed reports, regenerated: ``report.md``, ``table.csv`` and ``comparisons.csv`` of
every evaluation regime of the study, byte for byte from its committed episodes.

Each regime's report is written again with :func:`~geoaac_gym.harness.report.write_report`
from ``results/study/<regime>/episodes.jsonl.gz``, as the study writes it
(``write_report(run_dir, run_dir / "report", reference=regime.reference)``; the reference of
every evaluation regime is ``geoaac``, which each of them ran), and compared with
``results/study/<regime>/report/``. The PNG figures are not compared; drawing them is most
of a report's time, so they are drawn for the smallest regime only (``fetch``, which runs
:func:`write_report` end to end) and left out elsewhere (the report then names the same
files). The nine regimes together take seconds without the figures.

Two things are not compared:

* the episodes file's path in the header, which the committed reports give as the absolute
  path the study ran in (:data:`COMMITTED_ROOT`): a checkout elsewhere names its own;
* the tuning and motion-scale regimes (``tuning-*``, ``scale-*``): complete regimes keep the
  report they were written with, and theirs were written by an earlier wording of the report
  (a relative path, another sentence on the Holm families).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from geoaac_gym.harness import report

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results" / "study"
#: The checkout the committed reports were written in (their header names it).
COMMITTED_ROOT = "/work/main"
#: The study's evaluation regimes, whose committed reports the current code writes.
EVALUATION_REGIMES = (
    "clean", "hold-4", "async-4", "multimodal", "multimodal-hold-4", "fetch", "shift-0.2",
    "shift-0.3", "shift-0.4",
)  # fmt: skip  # the regimes as a paragraph
#: The regime whose figures are drawn (the smallest).
DRAWN = "fetch"
COMPARED = ("report.md", "table.csv", "comparisons.csv")


def _figure_paths(
    out: Path, episodes: Any, summaries: Any, by_primitive: dict[str, Any], **_: Any
) -> dict[str, Path]:
    """The paths :func:`~geoaac_gym.harness.report.plots.write_plots` returns, undrawn."""
    names = ["success", "cost_benefit", "horizon_over_time", "horizon_distribution"]
    names += ["horizon_by_primitive"] if by_primitive else []
    return {name: out / f"{name}.png" for name in names}


@pytest.mark.parametrize("regime", EVALUATION_REGIMES)
def test_the_committed_report_is_regenerated_byte_for_byte(regime, tmp_path, monkeypatch):
    run_dir = RESULTS / regime
    committed = run_dir / "report"
    if regime != DRAWN:
        monkeypatch.setattr(report, "write_plots", _figure_paths)
    paths = report.write_report(run_dir, tmp_path, reference="geoaac")
    if regime == DRAWN:
        assert all(paths[name].is_file() for name in ("success", "cost_benefit"))
    for name in COMPARED:
        written = (tmp_path / name).read_bytes()
        if name == "report.md":
            written = written.replace(str(REPO).encode(), COMMITTED_ROOT.encode(), 1)
        assert written == (committed / name).read_bytes(), f"{regime}/report/{name} differs"
