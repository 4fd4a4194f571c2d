"""The statistics of the reports and analyses: binomial intervals, exact paired tests and
Holm's adjustment of a family of them; Spearman's rank correlation, column by column and in bootstrap resamples, and percentile
intervals (:mod:`geoaac_gym.harness.calibration`).

Small pure functions; NumPy-free where exact integers matter.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from collections.abc import Callable, Sequence
from fractions import Fraction
from typing import Any

import numpy as np

__all__ = ["holm", "mcnemar_exact", "wilson_interval"]


def wilson_interval(
    successes: int, trials: int, z: float = 1.959963984540054
) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (default 95 %)."""
    if trials <= 0:
        return (0.0, 1.0)
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    # At 0 or n successes the interval ends at exactly 0 or 1 (the formula rounds to 1e-17 off).
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return (low, high)


def mcnemar_exact(b: int, c: int) -> float:
    """The exact two-sided McNemar p-value of ``b`` and ``c`` discordant pairs.

    Under the null each discordant pair goes either way with probability 1/2, so
    ``p = min(1, 2 P[X <= min(b, c)])`` with ``X ~ Bin(b + c, 1/2)``; ``p = 1`` without
    discordant pairs. Computed with exact integers, so small p-values are not rounded away.

    >>> mcnemar_exact(0, 5), mcnemar_exact(3, 3), mcnemar_exact(0, 0)
    (0.0625, 1.0, 1.0)
    """
    for name, value in (("b", b), ("c", c)):
        if isinstance(value, bool) or int(value) != value or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    b, c = int(b), int(c)
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(b, c) + 1))
    return float(min(Fraction(1), Fraction(2 * tail, 2**n)))


def holm(p_values: Sequence[float | None]) -> list[float | None]:
    """Holm–Bonferroni step-down adjusted p-values of one family of tests, in input order.

    With the m valid p-values sorted, ``p_(1) <= ... <= p_(m)``, the i-th adjusted value is
    ``min(1, max_{j <= i} (m - j + 1) p_(j))``: monotone in the raw p-value, never below it,
    and rejecting ``adjusted <= alpha`` controls the family-wise error rate at alpha under any
    dependence between the tests. ``None`` and NaN (a test that could not be run) pass
    through and do not count towards m.

    >>> [round(p, 6) for p in holm([0.01, 0.04, 0.03, 0.005])]
    [0.03, 0.06, 0.06, 0.02]
    >>> holm([0.5, None, float("nan")])[:2]
    [0.5, None]

    Raises:
        ValueError: a p-value outside [0, 1].
    """
    valid = []
    for i, p in enumerate(p_values):
        if p is None or (isinstance(p, float) and math.isnan(p)):
            continue
        if isinstance(p, bool) or not 0.0 <= float(p) <= 1.0:
            raise ValueError(f"p_values[{i}] must be a p-value in [0, 1] or None/NaN, got {p!r}")
        valid.append((float(p), i))
    out: list[float | None] = [
        None if p is None else float(p) for p in p_values
    ]  # the invalid ones as they came
    running = 0.0
    m = len(valid)
    for rank, (p, i) in enumerate(sorted(valid)):  # stable: ties keep their order
        running = max(running, min(1.0, (m - rank) * p))
        out[i] = running
    return out


# --- rank correlation and the bootstrap (shared by the report and the calibration) -----------

__all__ += [
    "BOOTSTRAP_TAG",
    "average_ranks",
    "bootstrap_counts",
    "bootstrap_mean",
    "bootstrap_spearman",
    "percentile_ci",
    "rank_columns",
    "scipy_rankdata",
    "spearman_by_column",
    "warnings_ignored",
]

#: SeedSequence tag of the bootstrap resamples: a stream of their own.
BOOTSTRAP_TAG = 0xB007
#: Elements of one bootstrap block (resamples × observations × columns), ~8 MB of float64:
#: blocks small enough to stay in cache run faster than larger ones.
BLOCK_ELEMENTS = 1_000_000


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


def scipy_rankdata() -> Callable[..., np.ndarray] | None:
    """``scipy.stats.rankdata``, or ``None`` where SciPy is missing."""
    try:
        from scipy.stats import rankdata
    except ImportError:  # pragma: no cover - scipy is a dependency; the fallback is tested
        return None
    return rankdata


def rank_columns(x: np.ndarray) -> np.ndarray:
    """Average ranks along axis 0: ``scipy.stats.rankdata(x, axis=0)``, or :func:`average_ranks`."""
    rankdata = scipy_rankdata()
    x = np.asarray(x, dtype=np.float64)
    return average_ranks(x, 0) if rankdata is None else rankdata(x, axis=0).astype(np.float64)


def _pearson(
    rx: np.ndarray, ry: np.ndarray, axis: int, weights: np.ndarray | None = None
) -> np.ndarray:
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
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), BOOTSTRAP_TAG]))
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
    x: np.ndarray, y: np.ndarray, counts: np.ndarray, block_elements: int = BLOCK_ELEMENTS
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
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield
