"""``geoaac_gym.harness.stats.holm``: Holm–Bonferroni adjusted p-values, by hand and against
the step-down procedure it stands for."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from geoaac_gym.harness.stats import holm


@pytest.mark.parametrize(
    ("raw", "adjusted"),
    [
        # sorted 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1: 0.02, 0.03, 0.06, 0.04 -> 0.06
        ([0.01, 0.04, 0.03, 0.005], [0.03, 0.06, 0.06, 0.02]),
        ([0.5], [0.5]),  # one test: no adjustment
        ([0.02, 0.02], [0.04, 0.04]),  # ties share their value
        ([0.3, 0.4, 0.001], [0.6, 0.6, 0.003]),  # 0.4 * 1 < 0.3 * 2: monotone
        ([0.6, 0.9], [1.0, 1.0]),  # capped at 1
        ([0.0, 1.0], [0.0, 1.0]),
        ([], []),
    ],
)
def test_holm_by_hand(raw: list[float], adjusted: list[float]) -> None:
    assert holm(raw) == pytest.approx(adjusted, abs=1e-15)


def test_holm_passes_none_and_nan_through_and_does_not_count_them() -> None:
    out = holm([0.01, None, float("nan"), 0.02])
    # m = 2: 0.01 * 2, then max(0.02, 0.02 * 1)
    assert out[0] == pytest.approx(0.02) and out[3] == pytest.approx(0.02)
    assert out[1] is None and math.isnan(out[2])
    assert holm([None, None]) == [None, None]


@pytest.mark.parametrize("bad", [-0.1, 1.5, True])
def test_holm_rejects_what_is_not_a_p_value(bad: object) -> None:
    with pytest.raises(ValueError, match=r"p_values\[1\] must be a p-value in \[0, 1\]"):
        holm([0.5, bad])  # type: ignore[list-item]


def _step_down_rejects(p_values: list[float], alpha: float) -> set[int]:
    """Holm's procedure itself: walk the sorted p-values, rejecting while
    ``(m - rank) p <= alpha``; stop at the first that is not."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    rejected: set[int] = set()
    for rank, i in enumerate(order):
        if (len(p_values) - rank) * p_values[i] > alpha:
            break
        rejected.add(i)
    return rejected


# p-values and levels on a dyadic grid: every product (m - rank) * p is exact in floats, so
# "adjusted <= alpha" and the procedure's comparisons cannot disagree by a rounding.
_P = st.integers(0, 1024).map(lambda k: k / 1024)


@settings(max_examples=200, deadline=None)
@given(st.lists(_P, min_size=1, max_size=12), st.integers(1, 256).map(lambda k: k / 512))
def test_holm_invariants_and_the_procedure(raw: list[float], alpha: float) -> None:
    adjusted = holm(raw)
    assert all(p <= a <= 1.0 for p, a in zip(raw, adjusted, strict=True))  # never below raw
    for i, p in enumerate(raw):  # the order of the raw p-values is kept (ties equal)
        for j, q in enumerate(raw):
            if p < q:
                assert adjusted[i] <= adjusted[j]
            elif p == q:
                assert adjusted[i] == adjusted[j]
    # adjusted p <= alpha exactly for the hypotheses the step-down procedure rejects
    assert {i for i, a in enumerate(adjusted) if a <= alpha} == _step_down_rejects(raw, alpha)
