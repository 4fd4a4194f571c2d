"""Values a study sets from its own tuning runs, read back from their episodes: each selector's
best configuration (:func:`tuned_configurations`) and the median chunk motion of a method
(:func:`median_chunk_motion`, the ``alpha`` of ``geoaac-scaled``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

__all__ = ["median_chunk_motion", "tuned_configurations"]


def tuned_configurations(run_dir: str | Path, families: Sequence[str]) -> dict[str, str]:
    """Per selector of ``families`` (``"ms"``), its best configuration (a method of that base
    with options) in the tuning run ``run_dir``: the highest success pooled over tasks, on a
    tie the fewer inferences per episode, then the one the report lists first.

    Raises:
        ValueError: ``run_dir`` holds no configuration of one of ``families``.
    """
    from geoaac_gym.harness.report import load_episodes, method_summaries, success_table
    from geoaac_gym.selectors import describe_label

    episodes = load_episodes(run_dir)
    overall = success_table(episodes)["overall"]
    cost = {m: s["mean_inferences"] for m, s in method_summaries(episodes).items()}
    specs = {m: describe_label(m) for m in overall}
    chosen = {}
    for family in families:
        grid = [m for m in overall if specs[m].base == family and specs[m].options]
        if not grid:
            raise ValueError(f"{run_dir} holds no configuration of {family}")
        chosen[family] = max(grid, key=lambda m: (overall[m]["rate"], -cost[m], -grid.index(m)))
    return chosen


def median_chunk_motion(run_dir: str | Path, method: str) -> float:
    """The median chunk motion M (GeoAAC's ``motion`` diagnostic, Eq. 11) over every decision
    of ``method`` in ``run_dir``, rounded to 0.1: the ``alpha`` of ``geoaac-scaled``.

    Raises:
        ValueError: ``run_dir`` holds no decision of ``method`` with its motion.
    """
    import numpy as np

    from geoaac_gym.harness.report import load_episodes

    motion = [
        m
        for e in load_episodes(run_dir)
        if e["method"] == method
        for m in e["diagnostics"].get("motion", [])
    ]
    if not motion:
        raise ValueError(f"{run_dir} holds no decision of {method!r} with its motion M")
    return round(float(np.median(motion)), 1)
