"""``geoaac-gym analyze calibration``: prefix geometry against sampling uncertainty (Figs. 3, 5).

The paper (Sec. III-A/B) checks on GR00T N1.5 / LIBERO that the prefix-wise denoising
geometry U_k tracks the predictive uncertainty of the prefix A_{1:k}, that the stage-wise
local variation is less informative late in denoising, and that the temporal weight of
Eq. 4 improves the agreement. This module repeats those three measurements on a policy of
ours (default the bundled ``metaworld-mt10``) and writes the numbers and the figures.

**Observations.** ``observations`` decision points (default 200) spread evenly over the tasks
(default ``metaworld-mt10``: 20 per task). Per task, seeded rollouts of the policy with a
fixed horizon (``fixed-8`` by default) are run exactly as :func:`geoaac_gym.harness.evaluation.evaluate`
runs them (episode e reset with ``episode_seed(seed, e)``, policy noise from
``policy_rng(reset seed)``, ended at the first success; default ``seed = 3000``, apart from the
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

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.geometry import (
    EPS,
    local_variation,
    prefix_geometry,
    prefix_velocity_norms,
    temporal_weights,
)
from geoaac_gym.utils.validation import check_int

__all__ = [
    "DEFAULT_OUT",
    "FIGURES",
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
    "run_calibration",
    "select_decisions",
    "spearman_by_column",
    "summary_table",
]

#: Version of ``calibration.json`` and of the trace cache.
FORMAT_VERSION = 1
DEFAULT_OUT = "results/calibration"
RESULT_FILE = "calibration.json"
CACHE_DIR = "cache"
#: The figures, by key: file names in ``out``.
FIGURES = {
    "fig3": "fig3_prefix_correlation.png",
    "fig5a": "fig5a_stagewise.png",
    "fig5b": "fig5b_temporal_correction.png",
}
#: SeedSequence tags: generation noise and bootstrap resamples get streams of their own.
_GENERATION_TAG = 0xCA1B
_BOOTSTRAP_TAG = 0xB007
#: The prefixes of the printed summary table.
SUMMARY_K = (1, 4, 8, 16)
#: Elements of one bootstrap block (resamples × observations × columns), ~8 MB of float64:
#: blocks that stay in cache run 2x faster than larger ones.
_BLOCK_ELEMENTS = 1_000_000


# --- reference uncertainty -------------------------------------------------------------------


def pooled_scale(actions: np.ndarray) -> np.ndarray:
    """σ_d: the population std of each action dim over every other axis; 0 becomes 1.

    ``actions`` (..., D) -> (D,).

    >>> pooled_scale(np.array([[[0.0, 2.0], [2.0, 2.0]]]))
    array([1., 1.])
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim < 1 or actions.shape[-1] < 1 or actions.size == 0:
        raise ValueError(f"actions must have shape (..., D) with D >= 1, got {actions.shape}")
    scale = actions.reshape(-1, actions.shape[-1]).std(axis=0)
    return np.where(scale > 0.0, scale, 1.0)


def leave_one_out_variance(actions: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """R_k^{(o,i)}: the per-element variance of the other N − 1 samples' prefixes, (O, N, H).

    ``actions`` (O, N, H, D): N samples of each of O observations; ``scale`` (D,) the σ that
    standardises them (default :func:`pooled_scale` of ``actions``). For sample i and prefix
    k, ``R = Σ_{j≠i} ‖P_j − mean_{j≠i} P_j‖² / ((N − 1)·k·D)`` with ``P_j = vec(A_j[:k] / σ)``.
    Needs N >= 3 (two others make the smallest variance).

    Computed without the N × N loop: with m̄ the mean of all N samples (per chunk step and
    dim) and S the sum of their squared deviations from it, removing sample i leaves
    ``S − N/(N−1)·‖Ã_i − m̄‖²``; prefix sums over the chunk steps give every k at once.
    """
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 4:
        raise ValueError(f"actions must have shape (O, N, H, D), got {actions.shape}")
    count, horizon, dim = actions.shape[1:]
    if count < 3:
        raise ValueError(f"leave-one-out variance needs N >= 3 samples, got N={count}")
    scale = pooled_scale(actions) if scale is None else np.asarray(scale, dtype=np.float64)
    if scale.shape != (dim,) or not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError(f"scale must hold {dim} positive finite numbers, got {scale!r}")
    standard = actions / scale
    deviation = standard - standard.mean(axis=1, keepdims=True)
    own = np.einsum("onhd,onhd->onh", deviation, deviation)  # ‖Ã_i,h − m̄_h‖², (O, N, H)
    total = own.sum(axis=1, keepdims=True)  # S_h, (O, 1, H)
    others = np.cumsum(total - count / (count - 1) * own, axis=-1)  # prefix sums over h ≤ k
    others = np.maximum(others, 0.0)  # rounding can leave -1e-17 where the others coincide
    elements = (count - 1) * dim * np.arange(1, horizon + 1, dtype=np.float64)
    return others / elements


# --- rank statistics -------------------------------------------------------------------------


def average_ranks(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Average ranks (1-based, ties share their mean rank) along ``axis``, by NumPy alone.

    The fallback of :func:`rank_columns` where SciPy is missing; equals
    ``scipy.stats.rankdata(x, axis=axis)``.

    >>> average_ranks(np.array([3.0, 1.0, 3.0, 2.0]))
    array([3.5, 1. , 3.5, 2. ])
    """
    x = np.moveaxis(np.asarray(x, dtype=np.float64), axis, 0)
    size = x.shape[0]
    order = np.argsort(x, axis=0, kind="stable")
    ordered = np.take_along_axis(x, order, axis=0)
    position = np.broadcast_to(
        np.arange(size, dtype=np.float64).reshape((size,) + (1,) * (x.ndim - 1)), x.shape
    )
    first = np.ones(x.shape, dtype=bool)
    first[1:] = ordered[1:] != ordered[:-1]
    last = np.ones(x.shape, dtype=bool)
    last[:-1] = first[1:]
    start = np.maximum.accumulate(np.where(first, position, 0.0), axis=0)
    end = np.flip(
        np.minimum.accumulate(np.flip(np.where(last, position, size - 1.0), 0), axis=0), 0
    )
    ranks = np.empty_like(x)
    np.put_along_axis(ranks, order, (start + end) / 2.0 + 1.0, axis=0)
    return np.moveaxis(ranks, 0, axis)


def _scipy_rankdata() -> Callable[..., np.ndarray] | None:
    try:
        from scipy.stats import rankdata
    except ImportError:  # pragma: no cover - scipy is a dependency; the fallback is tested
        return None
    return rankdata


def rank_columns(x: np.ndarray) -> np.ndarray:
    """Average ranks along axis 0: ``scipy.stats.rankdata(x, axis=0)``, or :func:`average_ranks`."""
    rankdata = _scipy_rankdata()
    x = np.asarray(x, dtype=np.float64)
    return average_ranks(x, 0) if rankdata is None else rankdata(x, axis=0).astype(np.float64)


def _pearson(rx: np.ndarray, ry: np.ndarray, axis: int, weights: Any = None) -> np.ndarray:
    """Pearson's r along ``axis``, weighted by ``weights`` (broadcast against the ranks) when
    given; NaN where either side is constant."""
    if weights is None:
        total = np.float64(np.broadcast_shapes(rx.shape, ry.shape)[axis])
        dx = rx - rx.mean(axis=axis, keepdims=True)
        dy = ry - ry.mean(axis=axis, keepdims=True)
        weighted_dx, weighted_dy = dx, dy
    else:
        total = np.sum(weights, axis=axis, keepdims=True)
        dx = rx - np.sum(weights * rx, axis=axis, keepdims=True) / total
        dy = ry - np.sum(weights * ry, axis=axis, keepdims=True) / total
        weighted_dx, weighted_dy = weights * dx, weights * dy
        total = np.squeeze(total, axis=axis)
    cov = np.sum(weighted_dx * dy, axis=axis)
    var_x = np.sum(weighted_dx * dx, axis=axis)
    var_y = np.sum(weighted_dy * dy, axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = cov / np.sqrt(var_x * var_y)
    # Constant ranks give 0/0, or after rounding a tiny variance instead: NaN for both. (The
    # variance of n distinct ranks is ~n³/12.)
    floor = 1e-12 * total**3
    undefined = (var_x <= floor) | (var_y <= floor)
    return np.where(undefined, np.nan, np.clip(rho, -1.0, 1.0))


def spearman_by_column(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman's ρ along axis 0 for every column: x (O, ...) and y (O, ...) broadcast.

    Average ranks for ties, then Pearson's r of the ranks; NaN for a constant column (as
    ``scipy.stats.spearmanr``).

    >>> x = np.array([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    >>> spearman_by_column(x, np.array([[1.0, 9.0], [4.0, 8.0], [9.0, 7.0]]))
    array([ 1., -1.])
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim < 1 or y.ndim < 1 or x.shape[0] != y.shape[0]:
        raise ValueError(f"x and y need the same axis 0 (observations), got {x.shape}, {y.shape}")
    return _pearson(rank_columns(x), rank_columns(y), axis=0)


def bootstrap_counts(observations: int, resamples: int, seed: int) -> np.ndarray:
    """How often each observation is drawn in each bootstrap resample: (resamples, observations).

    Resample b draws ``observations`` indices with replacement from
    ``default_rng(SeedSequence([seed, 0xB007]))``; every row sums to ``observations``.

    >>> counts = bootstrap_counts(5, 3, seed=0)
    >>> counts.shape, counts.sum(axis=1).tolist()
    ((3, 5), [5, 5, 5])
    """
    for value, name in ((observations, "observations"), (resamples, "resamples")):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _BOOTSTRAP_TAG]))
    draws = rng.integers(0, observations, size=(resamples, observations))
    offsets = (np.arange(resamples) * observations)[:, None]
    flat = np.bincount((draws + offsets).ravel(), minlength=resamples * observations)
    return flat.reshape(resamples, observations)


def _rank_plan(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What :func:`_resampled_ranks` needs of x (O, ...) for any resample, as flat indices:
    the sort of each of its C columns along axis 0 and, for each element, where its tie group
    starts and ends (exclusive) in that order."""
    size = x.shape[0]
    columns = x.reshape(size, -1)
    width = columns.shape[1]
    order = np.argsort(columns, axis=0, kind="stable")
    ordered = np.take_along_axis(columns, order, axis=0)
    position = np.broadcast_to(np.arange(size)[:, None], columns.shape)
    first = np.ones(columns.shape, dtype=bool)
    first[1:] = ordered[1:] != ordered[:-1]
    last = np.ones(columns.shape, dtype=bool)
    last[:-1] = first[1:]
    start = np.maximum.accumulate(np.where(first, position, 0), axis=0)
    end = np.flip(np.minimum.accumulate(np.flip(np.where(last, position, size - 1), 0), 0), 0)
    inverse = np.empty_like(order)
    np.put_along_axis(inverse, order, position, axis=0)  # sorted position of each element
    # Flat indices: the sort as (C, O) rows, the group bounds into (C, O + 1) prefix sums.
    offset = np.arange(width) * (size + 1)
    start = np.take_along_axis(start, inverse, axis=0) + offset
    end = np.take_along_axis(end, inverse, axis=0) + 1 + offset
    return order.T.ravel(), start.ravel(), end.ravel()


def _resampled_ranks(
    plan: tuple[np.ndarray, ...], counts: np.ndarray, shape: tuple[int, ...]
) -> np.ndarray:
    """Average ranks of every observation within each resample (B, O) of counts: (B, *shape).

    In a resample where observation o appears c_o times, an element's average rank is
    (copies strictly below its tie group) + (copies in its group + 1) / 2: two prefix sums
    of the counts taken in the original sort order. ``shape`` is x's (O, ...).
    """
    order, start, end = plan
    blocks, size = counts.shape
    width = order.size // size
    # Each column's counts in its sort order, summed along it (the last, contiguous axis).
    running = np.zeros((blocks, width, size + 1))
    in_order = np.take(counts, order, axis=1).reshape(blocks, width, size)
    np.cumsum(in_order, axis=-1, out=running[..., 1:])
    running = running.reshape(blocks, -1)
    below = np.take(running, start, axis=1)
    upto = np.take(running, end, axis=1)
    upto -= below
    upto += 1.0
    upto *= 0.5
    upto += below
    return upto.reshape(blocks, *shape)


def bootstrap_spearman(
    x: np.ndarray, y: np.ndarray, counts: np.ndarray, block_elements: int = _BLOCK_ELEMENTS
) -> np.ndarray:
    """Spearman's ρ along axis 0 of every column, in each bootstrap resample: (B, ...).

    ``x`` (O, ...) and ``y`` (O, ...) broadcast (as in :func:`spearman_by_column`);
    ``counts`` (B, O) from :func:`bootstrap_counts`. Resample b is the list in which
    observation o appears ``counts[b, o]`` times; its ρ is computed exactly (duplicates are
    ties and share their average rank) but without sorting it: the ranks come from the one
    sort of the original columns (:func:`_resampled_ranks`), and Pearson's r of a list with
    duplicates is the count-weighted r. ``spearman_by_column(x[idx], y[idx])`` of the drawn
    indices gives the same numbers (tested). Resamples are processed in blocks of about
    ``block_elements`` numbers.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    counts = np.asarray(counts)
    if x.ndim < 1 or y.ndim < 1 or x.shape[0] != y.shape[0]:
        raise ValueError(f"x and y need the same axis 0 (observations), got {x.shape}, {y.shape}")
    if counts.ndim != 2 or counts.shape[1] != x.shape[0]:
        raise ValueError(
            f"counts must have shape (B, O={x.shape[0]}), got {getattr(counts, 'shape', None)}"
        )
    columns = np.broadcast_shapes(x.shape[1:], y.shape[1:])
    plan_x, plan_y = _rank_plan(x), _rank_plan(y)
    per_resample = x.shape[0] * max(1, math.prod(columns))
    block = max(1, int(block_elements) // per_resample)
    out = np.empty((counts.shape[0], *columns))
    for first in range(0, counts.shape[0], block):
        part = counts[first : first + block]
        weights = part.astype(np.float64).reshape(*part.shape, *(1,) * len(columns))
        out[first : first + block] = _pearson(
            _resampled_ranks(plan_x, part, x.shape),
            _resampled_ranks(plan_y, part, y.shape),
            1,
            weights,
        )
    return out


def bootstrap_mean(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """The mean over observations (axis 0) of ``values`` in each resample: (B, ...).

    >>> bootstrap_mean(np.array([1.0, 3.0]), np.array([[2, 0], [1, 1]]))
    array([1., 2.])
    """
    values = np.asarray(values, dtype=np.float64)
    counts = np.asarray(counts, dtype=np.float64)
    flat = values.reshape(values.shape[0], -1)
    return (counts @ flat / counts.sum(axis=1, keepdims=True)).reshape(
        counts.shape[0], *values.shape[1:]
    )


def percentile_ci(boot: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """The percentile interval of bootstrap values (B, ...) along axis 0, NaNs left out.

    >>> low, high = percentile_ci(np.arange(101.0))
    >>> round(float(low), 6), round(float(high), 6)
    (2.5, 97.5)
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    tail = 50.0 * (1.0 - level)
    boot = np.asarray(boot, dtype=np.float64)
    with warnings_ignored():
        low, high = np.nanpercentile(boot, [tail, 100.0 - tail], axis=0)
    return low, high


@contextlib.contextmanager
def warnings_ignored() -> Any:
    """Silence NumPy's "All-NaN slice" and "Mean of empty slice" warnings (NaN is the answer)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


# --- geometry and fidelity -------------------------------------------------------------------


def normalized_local_variation(
    velocities: np.ndarray, times: Any = None, eps: float = EPS
) -> np.ndarray:
    """c_k^{(t)} = T·b_k^{(t)} / (Σ_{t'} ‖v^{(t')}_{1:k}‖ + ε): (..., T−1, H).

    The terms of Eq. 3: ``c.sum(axis=-2)`` is U_k and ``(w[:, None] * c).sum(axis=-2)`` is Ũ_k
    (up to rounding). ``velocities`` (..., T, H, D); ``times`` as for
    :func:`~geoaac_gym.geometry.local_variation`.

    >>> v = np.zeros((2, 1, 1)); v[1] = 1.0      # b = 1 / (1/2) = 2, Σ‖v‖ = 1
    >>> normalized_local_variation(v, eps=0.0)   # 2 · 2 / 1 = U_1
    array([[4.]])
    """
    velocities = np.asarray(velocities, dtype=np.float64)
    if velocities.ndim < 3:
        raise ValueError(f"velocities must have shape (..., T, H, D), got {velocities.shape}")
    steps = velocities.shape[-3]
    change = local_variation(velocities, times, eps)  # (..., T-1, H)
    magnitude = prefix_velocity_norms(velocities).sum(axis=-2)  # (..., H)
    return steps * change / (magnitude + eps)[..., None, :]


def chunk_fidelity_errors(batch: Any) -> np.ndarray:
    """Max abs difference between each chunk and the re-integration of its trace: (B,).

    ``batch`` a :class:`~geoaac_gym.types.ChunkBatch` with ``velocities`` and ``noise``; see
    :func:`geoaac_gym.policies.adapters.reintegrate`.
    """
    from geoaac_gym.policies.adapters import reintegrate

    return np.abs(reintegrate(batch) - batch.actions).max(axis=(-2, -1))


def _trace_errors(
    actions: np.ndarray, velocities: np.ndarray, times: np.ndarray, noise: np.ndarray
) -> np.ndarray:
    """The fidelity error of each observation (the max over its N chunks) from arrays: (O,)."""
    from geoaac_gym.types import ChunkBatch

    obs, count = actions.shape[:2]
    batch = ChunkBatch(
        actions.reshape(obs * count, *actions.shape[2:]),
        velocities=velocities.reshape(obs * count, *velocities.shape[2:]),
        times=times,
        noise=noise.reshape(obs * count, *noise.shape[2:]),
    )
    return chunk_fidelity_errors(batch).reshape(obs, count).max(axis=1)


# --- the analysis ----------------------------------------------------------------------------


def _interval(point: np.ndarray, boot: np.ndarray) -> dict[str, Any]:
    low, high = percentile_ci(boot)
    return {"value": point, "ci_low": low, "ci_high": high}


def analyze_traces(
    actions: np.ndarray,
    velocities: np.ndarray,
    times: Any = None,
    *,
    bootstrap: int = 1000,
    seed: int = 3000,
    eps: float = EPS,
    scale: np.ndarray | None = None,
    groups: Sequence[Any] | None = None,
) -> dict[str, Any]:
    """Figs. 3, 5a and 5b from N generations of each of O observations.

    Args:
        actions: (O, N, H, D) the chunks.
        velocities: (O, N, T, H, D) their velocity traces, in evaluation order.
        times: (T,) the flow times (default ``t / T``).
        bootstrap: resamples of the observations for the 95 % intervals.
        seed: seeds the resamples (:func:`bootstrap_counts`).
        eps: the ε of the geometry.
        scale: σ (D,); default :func:`pooled_scale` of ``actions``.
        groups: a label per observation (its task): adds ``within_group``, ρ_k computed
            within each group of at least 3 observations (``per_group``) and averaged over
            the groups (``U``, ``U_tilde``, ``difference``; point estimates), which no
            difference between the groups' levels can produce.

    Returns a dict of NumPy arrays and numbers: ``scale``, ``temporal_weights``, ``fig3``
    (``U``, ``U_tilde``: ``value``/``ci_low``/``ci_high`` (H,) each, their means over k, and
    the spread of the per-generation ρ), ``fig5a`` (``mean_c_H`` and ``rho_at_H``,
    ``rho_mean_over_k``: (T−1,) with intervals; ``mean_c``, ``rho``: (T−1, H)), ``fig5b``
    (``difference`` (H,) and ``difference_mean_over_k`` with paired intervals), ``reference``
    (mean and median R_k) and ``bootstrap`` (resamples, undefined ones).
    """
    actions = np.asarray(actions, dtype=np.float64)
    velocities = np.asarray(velocities, dtype=np.float64)
    if actions.ndim != 4:
        raise ValueError(f"actions must have shape (O, N, H, D), got {actions.shape}")
    obs, count, horizon, dim = actions.shape
    if (
        velocities.ndim != 5
        or velocities.shape[:2] != (obs, count)
        or velocities.shape[3:]
        != (
            horizon,
            dim,
        )
    ):
        raise ValueError(
            f"velocities must have shape (O, N, T, H, D) = ({obs}, {count}, T, {horizon}, "
            f"{dim}), got {velocities.shape}"
        )
    steps = velocities.shape[2]
    if steps < 2:
        raise ValueError(f"the traces need T >= 2 steps for any geometry, got T={steps}")
    if obs < 3:
        raise ValueError(f"a rank correlation across observations needs O >= 3, got O={obs}")
    if isinstance(bootstrap, bool) or not isinstance(bootstrap, (int, np.integer)) or bootstrap < 1:
        raise ValueError(f"bootstrap must be an integer >= 1, got {bootstrap!r}")
    scale = pooled_scale(actions) if scale is None else np.asarray(scale, dtype=np.float64)
    weights = temporal_weights(steps)

    reference = leave_one_out_variance(actions, scale)  # (O, N, H)
    raw = prefix_geometry(velocities, times, None, eps)  # (O, N, H)
    corrected = prefix_geometry(velocities, times, weights, eps)
    stages = normalized_local_variation(velocities, times, eps)  # (O, N, T-1, H)
    counts = bootstrap_counts(obs, int(bootstrap), seed)

    rho = {}
    boot = {}
    spread = {}
    for name, geometry in (("U", raw), ("U_tilde", corrected)):
        per_generation = spearman_by_column(geometry, reference)  # (N, H)
        rho[name] = per_generation.mean(axis=0)
        spread[name] = per_generation.std(axis=0)
        with warnings_ignored():
            boot[name] = np.nanmean(bootstrap_spearman(geometry, reference, counts), axis=1)
    stage_rho = spearman_by_column(stages, reference[:, :, None, :]).mean(axis=0)  # (T-1, H)
    with warnings_ignored():
        stage_boot = np.nanmean(
            bootstrap_spearman(stages, reference[:, :, None, :], counts), axis=1
        )  # (B, T-1, H)
    per_observation_c_h = stages[..., -1].mean(axis=1)  # (O, T-1)

    fig3 = {}
    for name in ("U", "U_tilde"):
        fig3[name] = {**_interval(rho[name], boot[name]), "generation_std": spread[name]}
        fig3[f"{name}_mean_over_k"] = _interval(rho[name].mean(), boot[name].mean(axis=1))
    difference = rho["U_tilde"] - rho["U"]
    difference_boot = boot["U_tilde"] - boot["U"]
    extra = {}
    if groups is not None:
        extra["within_group"] = _within_groups(groups, raw, corrected, reference)
    return {
        "observations": obs,
        "samples": count,
        "horizon": horizon,
        "action_dim": dim,
        "denoising_steps": steps,
        "scale": scale,
        "temporal_weights": weights,
        "fig3": fig3,
        "fig5a": {
            "mean_c_H": _interval(
                per_observation_c_h.mean(axis=0), bootstrap_mean(per_observation_c_h, counts)
            ),
            "mean_c": stages.mean(axis=(0, 1)),  # (T-1, H)
            "rho_at_H": _interval(stage_rho[:, -1], stage_boot[:, :, -1]),
            "rho_mean_over_k": _interval(stage_rho.mean(axis=1), stage_boot.mean(axis=2)),
            "rho": stage_rho,  # (T-1, H)
        },
        "fig5b": {
            "difference": _interval(difference, difference_boot),
            "difference_mean_over_k": _interval(difference.mean(), difference_boot.mean(axis=1)),
            "resamples_with_improvement_over_k": float(np.mean(difference_boot.mean(axis=1) > 0.0)),
        },
        "reference": {
            "mean_R": reference.mean(axis=(0, 1)),
            "median_R": np.median(reference, axis=(0, 1)),
        },
        "bootstrap": {
            "resamples": int(bootstrap),
            "undefined_U": int(np.isnan(boot["U"]).any(axis=1).sum()),
            "undefined_U_tilde": int(np.isnan(boot["U_tilde"]).any(axis=1).sum()),
        },
        **extra,
    }


def _within_groups(
    groups: Sequence[Any], raw: np.ndarray, corrected: np.ndarray, reference: np.ndarray
) -> dict[str, Any]:
    """ρ_k of U and Ũ within each group (>= 3 observations), and their mean over the groups."""
    labels = list(groups)
    if len(labels) != raw.shape[0]:
        raise ValueError(f"groups must label the {raw.shape[0]} observations, got {len(labels)}")
    per_group: dict[str, dict[str, np.ndarray]] = {}
    for label in dict.fromkeys(labels):
        rows = np.array([g == label for g in labels])
        if rows.sum() >= 3:
            per_group[str(label)] = {
                name: spearman_by_column(values[rows], reference[rows]).mean(axis=0)
                for name, values in (("U", raw), ("U_tilde", corrected))
            }
    if not per_group:
        return {"groups": 0, "per_group": {}}
    with warnings_ignored():
        mean = {
            name: np.nanmean([g[name] for g in per_group.values()], axis=0)
            for name in ("U", "U_tilde")
        }
    return {
        "groups": len(per_group),
        "U": mean["U"],
        "U_tilde": mean["U_tilde"],
        "difference": mean["U_tilde"] - mean["U"],
        "per_group": per_group,
    }


# --- the configuration -----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """What :func:`run_calibration` measures.

    Attributes:
        policy: a bundled policy name or a checkpoint directory.
        tasks: the tasks the observations come from (e.g. ``suite_tasks("metaworld-mt10")``).
        observations: O, spread evenly over ``tasks`` (the first tasks take the remainder).
        samples: N, generations per observation (>= 3: the leave-one-out variance needs two
            others).
        episodes: rollouts per task at least (more run if they hold too few decisions).
        rollout_horizon: the rollouts execute this many actions of each chunk (fixed-h).
        max_episode_steps: the rollouts' episode limit; ``None``: the task's.
        seed: seeds the rollouts (as ``evaluate(seed=...)``), the generations and the bootstrap.
        bootstrap: resamples for the 95 % intervals.
        fidelity_tol: the gate: max abs error of a re-integrated chunk.

    >>> CalibrationConfig("metaworld-mt10", ["metaworld/reach-v3"], observations=2)
    Traceback (most recent call last):
    ...
    ValueError: observations must be an integer >= 3, got 2
    """

    policy: str
    tasks: tuple[str, ...]
    observations: int = 200
    samples: int = 32
    episodes: int = 4
    rollout_horizon: int = 8
    max_episode_steps: int | None = None
    seed: int = 3000
    bootstrap: int = 1000
    fidelity_tol: float = 1e-9

    def __post_init__(self) -> None:
        if isinstance(self.policy, os.PathLike):
            object.__setattr__(self, "policy", os.fspath(self.policy))
        if not isinstance(self.policy, str) or not self.policy:
            raise ValueError(
                f"policy must be a bundled name or a checkpoint directory, got {self.policy!r}"
            )
        if isinstance(self.tasks, str) or not isinstance(self.tasks, Sequence) or not self.tasks:
            raise ValueError(f"tasks must be a non-empty list of task names, got {self.tasks!r}")
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"tasks must not repeat a name, got {list(self.tasks)!r}")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        check_int(self.observations, "observations", 3)
        if self.observations < len(self.tasks):
            raise ValueError(
                f"observations must be at least the number of tasks ({len(self.tasks)}), one "
                f"per task, got {self.observations!r}"
            )
        check_int(self.samples, "samples", 3)
        check_int(self.episodes, "episodes", 1)
        check_int(self.rollout_horizon, "rollout_horizon", 1)
        if self.max_episode_steps is not None:
            check_int(self.max_episode_steps, "max_episode_steps", 1)
        check_int(self.seed, "seed", 0)
        check_int(self.bootstrap, "bootstrap", 1)
        tol = self.fidelity_tol
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 <= tol < math.inf):
            raise ValueError(f"fidelity_tol must be a finite number >= 0, got {tol!r}")

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["tasks"] = list(self.tasks)
        return data

    def generation_settings(self) -> dict[str, Any]:
        """The settings the traces depend on (the cache key), besides the checkpoint."""
        data = self.to_dict()
        for analysis_only in ("bootstrap", "fidelity_tol"):
            del data[analysis_only]
        return data


def observations_per_task(total: int, tasks: int) -> list[int]:
    """``total`` observations shared by ``tasks`` tasks as evenly as possible.

    >>> observations_per_task(200, 10)[:2], observations_per_task(7, 3)
    ([20, 20], [3, 2, 2])
    """
    base, extra = divmod(check_int(total, "total", 1), check_int(tasks, "tasks", 1))
    return [base + (i < extra) for i in range(tasks)]


def select_decisions(lengths: Sequence[int], count: int) -> list[tuple[int, int]]:
    """``count`` (episode, decision) pairs spread over episodes of ``lengths`` decisions.

    The quota goes round robin to the episodes that still have decisions left; an episode
    with L decisions and quota q gives decisions ``⌊(j + ½)·L / q⌋``, j = 0..q−1 (distinct,
    since L / q >= 1): early, middle and late phases alike.

    >>> select_decisions([9, 2, 20], 7)
    [(0, 1), (0, 4), (0, 7), (1, 0), (1, 1), (2, 5), (2, 15)]
    """
    lengths = [check_int(n, "lengths[]", 1) for n in lengths]
    count = check_int(count, "count", 0)
    if count > sum(lengths):
        raise ValueError(f"count {count} exceeds the {sum(lengths)} decisions of the episodes")
    quota = [0] * len(lengths)
    left = count
    while left:
        for e, length in enumerate(lengths):
            if left and quota[e] < length:
                quota[e] += 1
                left -= 1
    return [
        (e, math.floor((j + 0.5) * length / q))
        for e, (length, q) in enumerate(zip(lengths, quota, strict=True))
        for j in range(q)
    ]


def generation_rngs(seed: int, observation: int, samples: int) -> list[np.random.Generator]:
    """The N noise generators of observation ``observation``: ``SeedSequence([seed, 0xCA1B, o, i])``."""
    return [
        np.random.default_rng(np.random.SeedSequence([seed, _GENERATION_TAG, observation, i]))
        for i in range(samples)
    ]


# --- collecting the traces -------------------------------------------------------------------


def _rollout_observations(
    policy: Any, task: str, count: int, config: CalibrationConfig
) -> tuple[np.ndarray, list[dict[str, Any]], list[dict[str, Any]]]:
    """Seeded fixed-horizon rollouts of ``task``; ``count`` of their decision observations.

    Episode e is reset with ``episode_seed(config.seed, e)`` and its noise drawn from
    ``policy_rng`` of that seed, as :func:`geoaac_gym.harness.evaluation.evaluate` does (so the
    episodes are those of ``evaluate(policy, task, f"fixed-{h}", seed=config.seed)``).
    Returns (obs (count, obs_dim), one dict per chosen decision, one dict per episode).
    """
    from geoaac_gym.envs.registry import episode_seed, task_layout, task_spec
    from geoaac_gym.harness.evaluation import _denoising_steps, policy_rng
    from geoaac_gym.make import make

    kwargs: dict[str, Any] = {"chunk_size": policy.chunk_size, "layout": task_layout(task)}
    steps = _denoising_steps(policy)
    if steps is not None:
        kwargs["denoising_steps"] = steps
    if config.max_episode_steps is not None:
        kwargs["max_episode_steps"] = config.max_episode_steps
    if task_spec(task).dict_obs:  # the flat observations evaluate() gives too
        kwargs["flat_obs"] = True
    task_arg = task if tuple(getattr(policy, "tasks", ()) or ()) else None
    env = make(task, selector=f"fixed-{config.rollout_horizon}", **kwargs)
    observations: list[list[np.ndarray]] = []
    episodes: list[dict[str, Any]] = []
    try:
        while len(episodes) < config.episodes or sum(map(len, observations)) < count:
            index = len(episodes)
            seed = episode_seed(config.seed, index)
            rng = policy_rng(seed)
            if hasattr(policy, "reset"):
                policy.reset()
            obs, _ = env.reset(seed=seed)
            seen: list[np.ndarray] = []
            length, success, done = 0, False, False
            while not done:
                obs = np.asarray(obs, dtype=np.float64)
                seen.append(obs)
                batch = policy.predict_batch(obs[None], tasks=task_arg, rngs=[rng])
                obs, _, terminated, truncated, info = env.step(batch[0])
                length += int(info["env_steps"])
                success = success or bool(info.get("success", False))
                done = terminated or truncated or success  # evaluate's stop_on_success
            observations.append(seen)
            episodes.append(
                {
                    "episode": index,
                    "seed": seed,
                    "decisions": len(seen),
                    "length": length,
                    "success": success,
                }
            )
    finally:
        env.close()
    chosen = select_decisions([len(o) for o in observations], count)
    records = [
        {
            "episode": e,
            "episode_seed": episodes[e]["seed"],
            "decision": d,
            "decisions_in_episode": episodes[e]["decisions"],
            "phase": d / max(1, episodes[e]["decisions"] - 1),
        }
        for e, d in chosen
    ]
    return np.stack([observations[e][d] for e, d in chosen]), records, episodes


def _generate(
    policy: Any, task: str, obs: np.ndarray, first_index: int, samples: int, seed: int,
    on_observation: Callable[[], None] | None = None,
) -> dict[str, np.ndarray]:  # fmt: skip
    """N generations of each observation: actions, velocities, noise (O, N, ...), times (T,)."""
    task_arg = task if tuple(getattr(policy, "tasks", ()) or ()) else None
    parts: dict[str, list[np.ndarray]] = {"actions": [], "velocities": [], "noise": []}
    times = None
    for j, row in enumerate(obs):
        batch = policy.predict_batch(
            np.repeat(row[None], samples, axis=0),
            tasks=task_arg,
            rngs=generation_rngs(seed, first_index + j, samples),
        )
        for name, values in parts.items():
            values.append(getattr(batch, name))
        row_times = batch.flow_times()
        if not (row_times == row_times[0]).all():
            raise ValueError(f"{task}: the generations of one observation have different times")
        if times is not None and not np.array_equal(times, row_times[0]):
            raise ValueError(f"{task}: the flow times differ between observations")
        times = np.array(row_times[0])
        if on_observation is not None:
            on_observation()
    arrays = {name: np.stack(values) for name, values in parts.items()}
    arrays["times"] = times
    return arrays


def _cache_key(config: CalibrationConfig, fingerprint: str) -> str:
    settings = {"format": FORMAT_VERSION, "policy_sha256": fingerprint}
    settings.update(config.generation_settings())
    settings["policy"] = None  # the checkpoint's content counts, not where it was read from
    text = json.dumps(settings, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _task_file(directory: Path, index: int, task: str) -> Path:
    return directory / f"{index:02d}-{re.sub(r'[^A-Za-z0-9._-]+', '_', task)}.npz"


def _save_task(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    with open(staging, "wb") as f:
        np.savez(f, meta=np.array(json.dumps(meta)), **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(staging, path)


def _load_task(path: Path, expected: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict] | None:
    """The cached traces of a task if the file is whole and was made for ``expected``."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            arrays = {k: data[k] for k in ("obs", "actions", "velocities", "noise", "times")}
    except (OSError, KeyError, ValueError, EOFError):
        return None
    if any(meta.get(k) != v for k, v in expected.items()):
        return None
    return arrays, meta


# --- the run ---------------------------------------------------------------------------------


def _versions() -> dict[str, str]:
    from geoaac_gym.envs.collect import _versions as base_versions

    versions = base_versions()
    for dist in ("torch", "scipy", "matplotlib"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[dist] = metadata.version(dist)
    return versions


def _jsonable(value: Any) -> Any:
    """Arrays to lists, NumPy scalars to Python, NaN/inf to ``None`` (valid JSON)."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


class _Progress:
    """A tqdm bar over the observations (postfix: the task), or nothing when quiet."""

    def __init__(self, total: int, quiet: bool) -> None:
        self.bar = None
        if not quiet:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, unit="obs", desc="calibration", file=sys.stderr)

    def task(self, label: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(label)

    def update(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_calibration(
    config: CalibrationConfig,
    out: str | os.PathLike = DEFAULT_OUT,
    *,
    quiet: bool = True,
    command: Sequence[str] | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Collect (or load from the cache) the traces of ``config``, analyse them, write ``out``.

    Returns the content of ``out/calibration.json`` (JSON types). Raises ``ValueError`` for a
    missing checkpoint, a task the policy does not know, a rollout horizon outside [1, H],
    or when fewer than 3 observations pass the fidelity gate.
    """
    from geoaac_gym.envs.collect import _git_commit, _write_json
    from geoaac_gym.harness.sweep import check_policy_tasks
    from geoaac_gym.policies.pretrained import fingerprint, load, resolve_checkpoint

    if not isinstance(config, CalibrationConfig):
        raise ValueError(f"config must be a CalibrationConfig, got {type(config).__name__}")
    started = time.perf_counter()
    checkpoint = resolve_checkpoint(config.policy)
    policy_sha = fingerprint(config.policy)
    policy = load(config.policy)
    check_policy_tasks(policy, config.tasks)
    horizon = int(policy.chunk_size)
    if config.rollout_horizon > horizon:
        raise ValueError(
            f"rollout_horizon must be in [1, H={horizon}] (the policy's chunk), got "
            f"{config.rollout_horizon!r}"
        )
    out = Path(out)
    key = _cache_key(config, policy_sha)
    cache = out / CACHE_DIR / key
    quotas = observations_per_task(config.observations, len(config.tasks))
    offsets = np.concatenate([[0], np.cumsum(quotas)[:-1]]).astype(int).tolist()

    timings = {"rollouts_s": 0.0, "generation_s": 0.0}
    cached: list[str] = []
    per_task: list[tuple[dict[str, np.ndarray], dict[str, Any]]] = []
    bar = _Progress(config.observations, quiet)
    try:
        for index, task in enumerate(config.tasks):
            path = _task_file(cache, index, task)
            expected = {"key": key, "task": task, "first_index": offsets[index]}
            bar.task(task)
            loaded = _load_task(path, expected)
            if loaded is not None:
                cached.append(task)
                per_task.append(loaded)
                bar.update(quotas[index])
                continue
            tick = time.perf_counter()
            obs, records, episodes = _rollout_observations(policy, task, quotas[index], config)
            timings["rollouts_s"] += time.perf_counter() - tick
            tick = time.perf_counter()
            arrays = _generate(
                policy, task, obs, offsets[index], config.samples, config.seed, bar.update
            )
            timings["generation_s"] += time.perf_counter() - tick
            arrays["obs"] = obs
            meta = {**expected, "records": records, "episodes": episodes}
            _save_task(path, arrays, meta)
            per_task.append((arrays, meta))
    finally:
        bar.close()

    tick = time.perf_counter()
    actions = np.concatenate([a["actions"] for a, _ in per_task])
    velocities = np.concatenate([a["velocities"] for a, _ in per_task])
    noise = np.concatenate([a["noise"] for a, _ in per_task])
    times = per_task[0][0]["times"]
    if any(not np.array_equal(a["times"], times) for a, _ in per_task):
        raise ValueError("the flow times of the tasks' traces differ")
    errors = _trace_errors(actions, velocities, times, noise)
    timings["fidelity_s"] = time.perf_counter() - tick
    listed: list[dict[str, Any]] = []
    for (_, meta), task in zip(per_task, config.tasks, strict=True):
        for j, record in enumerate(meta["records"]):
            listed.append({"index": meta["first_index"] + j, "task": task, **record})
    kept = errors <= config.fidelity_tol
    for entry, error, ok in zip(listed, errors, kept, strict=True):
        entry["fidelity_error"] = float(error)
        entry["refused"] = not bool(ok)
    refused = [
        {"index": e["index"], "task": e["task"], "fidelity_error": e["fidelity_error"]}
        for e in listed
        if e["refused"]
    ]
    if kept.sum() < 3:
        raise ValueError(
            f"only {int(kept.sum())} of {len(kept)} observations passed the fidelity gate "
            f"(fidelity_tol={config.fidelity_tol}, max error {errors.max():.3g}); need 3"
        )

    tick = time.perf_counter()
    analysis = analyze_traces(
        actions[kept],
        velocities[kept],
        times,
        bootstrap=config.bootstrap,
        seed=config.seed,
        groups=[e["task"] for e, ok in zip(listed, kept, strict=True) if ok],
    )
    timings["analysis_s"] = time.perf_counter() - tick

    result: dict[str, Any] = {
        "format": FORMAT_VERSION,
        "command": list(sys.argv if command is None else command),
        "config": config.to_dict(),
        "policy": {
            "name": config.policy,
            "checkpoint": str(checkpoint),
            "config_sha256": policy_sha,
            "chunk_size": horizon,
            "denoising_steps": int(velocities.shape[2]),
            "action_dim": int(actions.shape[-1]),
        },
        "git": _git_commit(),
        "versions": _versions(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "rank_method": "scipy.stats.rankdata" if _scipy_rankdata() else "numpy average_ranks",
        "cache": {"key": key, "directory": str(cache), "tasks_loaded": cached},
        "k": list(range(1, horizon + 1)),
        "t": list(range(int(velocities.shape[2]) - 1)),
        "flow_times": times,
        "counts": {
            "observations_requested": config.observations,
            "observations_used": int(kept.sum()),
            "observations_refused": len(refused),
            "generations_used": int(kept.sum()) * config.samples,
            "per_task": dict(zip(config.tasks, quotas, strict=True)),
        },
        "fidelity": {
            "tol": config.fidelity_tol,
            "max_error": float(errors.max()),
            "max_error_kept": float(errors[kept].max()),
            "refused": refused,
        },
        **{k: v for k, v in analysis.items() if k not in ("observations", "samples")},
        "rollouts": {
            task: meta["episodes"] for (_, meta), task in zip(per_task, config.tasks, strict=True)
        },
        "observations": listed,
        "timings": timings,
    }
    result = _jsonable(result)
    out.mkdir(parents=True, exist_ok=True)
    if plots:
        tick = time.perf_counter()
        result["figures"] = {k: str(p) for k, p in write_figures(result, out).items()}
        timings["plots_s"] = time.perf_counter() - tick
    timings["total_s"] = time.perf_counter() - started
    result["timings"] = _jsonable(timings)
    _write_json(out / RESULT_FILE, result)
    return result


# --- figures ---------------------------------------------------------------------------------


def _array(values: Sequence[Any]) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def _band(ax: Any, x: Sequence[float], entry: dict[str, Any], label: str, **style: Any) -> None:
    """A line with its 95 % interval as a shaded band."""
    (line,) = ax.plot(x, _array(entry["value"]), marker="o", markersize=3, label=label, **style)
    ax.fill_between(
        x, _array(entry["ci_low"]), _array(entry["ci_high"]), color=line.get_color(), alpha=0.2,
        linewidth=0,
    )  # fmt: skip


def _title(result: dict[str, Any]) -> str:
    counts = result["counts"]
    return (
        f"{result['policy']['name']}: {counts['observations_used']} observations × "
        f"{result['config']['samples']} samples"
    )


def write_figures(result: dict[str, Any], out: str | os.PathLike) -> dict[str, Path]:
    """Figs. 3, 5a and 5b of a :func:`run_calibration` result (PNG, Agg) in ``out``."""
    from geoaac_gym.harness.plotting import new_figure, save_figure

    out = Path(out)
    k = result["k"]
    t = result["t"]
    fig3, fig5a, fig5b = result["fig3"], result["fig5a"], result["fig5b"]
    paths = {}

    fig = new_figure(6.4, 4.0)
    ax = fig.add_subplot()
    _band(ax, k, fig3["U"], r"$U_k$ (Eq. 3)", color="tab:blue")
    _band(ax, k, fig3["U_tilde"], r"$\tilde U_k$ (Eq. 5)", color="tab:orange", linestyle="--")
    within = result.get("within_group") or {}
    if within.get("groups"):
        ax.plot(
            k, _array(within["U"]), color="tab:blue", linestyle=":", linewidth=1,
            label=rf"$U_k$ within task (mean of {within['groups']})",
        )  # fmt: skip
    ax.axhline(0.5, color="red", linestyle="--", linewidth=1, label=r"$\rho = 0.5$")
    ax.axhline(0.0, color="gray", linewidth=0.5)
    ax.set_xlabel("prefix length k")
    ax.set_ylabel(r"Spearman $\rho$ with $R_k$")
    ax.set_title(f"Prefix geometry vs leave-one-out variance\n{_title(result)}", fontsize=9)
    ax.set_xticks(k)
    ax.legend(fontsize=8)
    paths["fig3"] = save_figure(fig, out / FIGURES["fig3"])

    fig = new_figure(6.4, 6.0)
    top, bottom = fig.subplots(2, 1, sharex=True)
    _band(top, t, fig5a["mean_c_H"], r"mean $c_H^{(t)}$", color="tab:green")
    top.set_ylabel(r"local variation $c_H^{(t)}$")
    top.set_title(f"Stage-wise geometric reliability\n{_title(result)}", fontsize=9)
    top.legend(fontsize=8)
    _band(bottom, t, fig5a["rho_at_H"], r"$\rho(c_H^{(t)}, R_H)$", color="tab:purple")
    _band(
        bottom, t, fig5a["rho_mean_over_k"], r"$\rho(c_k^{(t)}, R_k)$, mean over k",
        color="tab:brown", linestyle="--",
    )  # fmt: skip
    bottom.axhline(0.0, color="gray", linewidth=0.5)
    bottom.set_xlabel("denoising transition t (t → t+1)")
    bottom.set_ylabel(r"Spearman $\rho$")
    bottom.set_xticks(t)
    bottom.legend(fontsize=8)
    paths["fig5a"] = save_figure(fig, out / FIGURES["fig5a"])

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
    paths["fig5b"] = save_figure(fig, out / FIGURES["fig5b"])
    return paths


# --- summary and command line ----------------------------------------------------------------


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
