"""``geoaac-gym analyze calibration``: prefix geometry against sampling uncertainty (paper
Figs. 3, 5), and ``analyze calibration-check``.

:mod:`~geoaac_gym.harness.calibration.analysis` holds the mathematics on arrays,
:mod:`~geoaac_gym.harness.calibration.run` the configuration, rollouts, generations, cache and
:func:`run_calibration`, :mod:`~geoaac_gym.harness.calibration.figures` the figures and summary,
:mod:`~geoaac_gym.harness.calibration.check` (statistics:
:mod:`~geoaac_gym.harness.calibration.check_statistics`) the calibration check. What is
computed, and the results: docs/calibration.md.

>>> import numpy as np
>>> a = np.array([0.0, 1.0, 5.0]).reshape(1, 3, 1, 1)   # 1 observation, N=3, H=1, D=1
>>> leave_one_out_variance(a, np.ones(1))[0, :, 0]  # the others: {1, 5}, {0, 5}, {0, 1}
array([4.  , 6.25, 0.25])
"""

from geoaac_gym.harness.calibration.analysis import (
    analyze_traces,
    chunk_fidelity_errors,
    leave_one_out_variance,
    normalized_local_variation,
    pooled_scale,
    trace_errors,
)
from geoaac_gym.harness.calibration.figures import FIGURES, SUMMARY_K, summary_table, write_figures
from geoaac_gym.harness.calibration.run import (
    CACHE_DIR,
    DEFAULT_OUT,
    FORMAT_VERSION,
    RESULT_FILE,
    CalibrationConfig,
    generation_rngs,
    observations_per_task,
    rollout_observations,
    run_calibration,
    select_decisions,
)
from geoaac_gym.harness.stats import (
    average_ranks,
    bootstrap_counts,
    bootstrap_mean,
    bootstrap_spearman,
    percentile_ci,
    rank_columns,
    spearman_by_column,
)

__all__ = [
    "CACHE_DIR",
    "DEFAULT_OUT",
    "FIGURES",
    "FORMAT_VERSION",
    "RESULT_FILE",
    "SUMMARY_K",
    "CalibrationConfig",
    "analyze_traces",
    "average_ranks",
    "bootstrap_counts",
    "bootstrap_mean",
    "bootstrap_spearman",
    "chunk_fidelity_errors",
    "generation_rngs",
    "leave_one_out_variance",
    "normalized_local_variation",
    "observations_per_task",
    "percentile_ci",
    "pooled_scale",
    "rank_columns",
    "rollout_observations",
    "run_calibration",
    "select_decisions",
    "spearman_by_column",
    "summary_table",
    "trace_errors",
    "write_figures",
]
