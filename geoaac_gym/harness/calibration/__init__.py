"""``geoaac-gym analyze calibration``: prefix geometry against sampling uncertainty (Figs. 3, 5).

The package: :mod:`~geoaac_gym.harness.calibration.analysis` (the mathematics, on arrays;
the rank statistics and the bootstrap are :mod:`geoaac_gym.harness.stats`'),
:mod:`~geoaac_gym.harness.calibration.run` (configuration, rollouts, generations, cache,
:func:`run_calibration`), :mod:`~geoaac_gym.harness.calibration.figures` (figures, summary) and
:mod:`~geoaac_gym.harness.calibration.check` (``geoaac-gym analyze calibration-check``: the
between-observation share of k50's variance and ρ of one generation's k50 with the reference
boundary, per setting, against a pre-registered criterion; the statistics are
:mod:`~geoaac_gym.harness.calibration.check_statistics`').

The paper (Sec. III-A/B) checks on GR00T N1.5 / LIBERO that the prefix-wise denoising
geometry U_k tracks the predictive uncertainty of the prefix A_{1:k}, that the stage-wise
local variation is less informative late in denoising, and that the temporal weight of
Eq. 4 improves the agreement. This module repeats those three measurements on a policy of
ours (default the bundled ``metaworld-mt10``) and writes the numbers and the figures.

**Observations.** ``observations`` decision points (default 200) spread evenly over the tasks
(default ``metaworld-mt10``: 20 per task). Per task, seeded rollouts of the policy with a
fixed horizon (``fixed-8`` by default) are run by the loop of
:func:`geoaac_gym.harness.evaluation.evaluate` (:func:`~geoaac_gym.harness.evaluation.rollout`;
episode e reset with ``episode_seed(seed, e)``, policy noise from ``policy_rng(reset seed)``,
ended at the first success; default ``seed = 3000``, apart from the
evaluation seed 1000 and the demonstration seed 0). At least ``episodes`` episodes run (default
4), more while they hold fewer decisions than the task needs. The task's quota is shared
round robin between the episodes (never more than an episode's decisions), and an episode
with L decisions and quota q gives decisions ``⌊(j + ½)·L / q⌋``, j = 0..q−1: the midpoints of
q equal segments, so early, middle and late phases are all represented.

**Generations.** For observation o (its global index, task by task) the observation is
repeated N = ``samples`` (default 32) times in one ``predict_batch`` call, row i drawing its
noise from ``default_rng(SeedSequence([seed, 0xCA1B, o, i]))``: N independent chunks
A^{(o,i)} (H, D) with their velocity traces v^{(o,i)} (T, H, D).

**Fidelity gate.** ``reintegrate`` re-runs the Euler sampler from each trace; an observation
any of whose N chunks differs from its re-integration by more than ``fidelity_tol`` (default
1e-9, max abs) is refused: listed in the JSON and left out of everything below.

**Reference uncertainty R_k (leave-one-out prefix variance).** Actions are standardised per
dimension with a pooled scale, σ_d = std of dimension d over all kept observations, samples
and chunk steps (population std; σ_d = 0 gives σ_d = 1): Ã = A / σ. For sample i and prefix k,
with P_j = vec(Ã^{(o,j)}_{1:k}) (kD numbers) for the N − 1 samples j ≠ i and m their mean,

    R_k^{(o,i)} = 1 / ((N − 1)·k·D) · Σ_{j≠i} ‖P_j − m‖²,

the per-element variance of the other samples' prefixes. Vectorised with the identity
``Σ_{j≠i} ‖P_j − m_{−i}‖² = S − N/(N − 1)·‖P_i − m̄‖²`` (S the sum of squares of all N prefixes
about their mean m̄), accumulated over the chunk steps: see :func:`leave_one_out_variance`.

**Geometry.** Of every generation, on the raw velocities and with the recorded flow times,
exactly as the GeoAAC selector computes them (:mod:`geoaac_gym.geometry`): U_k (Eq. 3) and
Ũ_k (Eq. 5, the weights w_t of Eq. 4), and the normalised stage-wise local variation

    c_k^{(t)} = T · b_k^{(t)} / (Σ_{t'=0}^{T−1} ‖v^{(t')}_{1:k}‖ + ε),   t = 0..T−2,

so that Σ_t c_k^{(t)} = U_k and Σ_t w_t c_k^{(t)} = Ũ_k (b of Eq. 2).

**Statistics.** For every prefix k, ρ_k = (1/N) Σ_i Spearman_o(U_k^{(o,i)}, R_k^{(o,i)}): the
rank correlation across observations of generation i's geometry with its own leave-one-out
reference, averaged over the N generations (Fig. 3; the same for Ũ). Fig. 5a: the mean of
c_H^{(t)} over all generations, and ρ^{(t)}_k = mean_i Spearman_o(c_k^{(t)}, R_k) at k = H and
averaged over k. Fig. 5b: Δρ_k = ρ_k(Ũ) − ρ_k(U) and its mean over k. Every interval is a 95 %
percentile bootstrap over observations (``bootstrap`` resamples, default 1000, seeded by
``SeedSequence([seed, 0xB007])``), the same resamples for every statistic, so Δρ's interval
is paired. σ is held at its full-sample value within the bootstrap (R is a fixed label of
each generation). As a check that the pooled ρ is not made by differences between the
tasks' levels alone, ρ_k is also computed within each task and averaged over the tasks
(``within_group``, point estimates). The bootstrap needs no sorting per resample: a resample is a vector of
counts per observation, its average ranks follow from the one sort of the original values
(:func:`bootstrap_spearman`), and Pearson's r of the duplicated list is the count-weighted r.

**Outputs** in ``out`` (default ``results/calibration``): ``calibration.json`` (config,
command, commit, versions, every per-k and per-t array with its interval, the refused and
the used observations, timings) and ``fig3_prefix_correlation.png``, ``fig5a_stagewise.png``,
``fig5b_temporal_correction.png``. The traces are cached per task in
``out/cache/<key>/`` (``key`` a hash of the generation settings and the checkpoint), so a
rerun or an interrupted run regenerates no finished task; the bootstrap and the gate's
tolerance are not part of the key.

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
