"""SA: the action self-attention soft pointer (Wang et al., "VLA Knows Its Limits", arXiv 2602.21445)."""

from __future__ import annotations

import numpy as np

from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.types import ActionLayout, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int

__all__ = ["SelfAttention", "soft_pointer"]


def soft_pointer(
    attention: np.ndarray,
    hold_threshold: float = 0.3,
    run_length: int = 1,
    entropy_quantile: float = 0.9,
) -> tuple[np.ndarray, int]:
    """Pointer(A) of ``docs/method.md`` (SA): the monotone soft pointer μ and the stop row.

    1. row-normalise A; 2. ``μ_i = Σ_j j·A_ij`` (keys 0..H-1), made non-decreasing;
    3. row entropy ``e_i = -Σ_j A_ij ln A_ij / ln H``, reliable where ``e_i`` <= its
    q-quantile (linear, q <= 0.999); 4. ``Δμ_0 = μ_0``, ``Δμ_i = μ_i - μ_{i-1}``;
    5. stop = first row that starts ``run_length`` consecutive reliable rows with
    ``Δμ < hold_threshold``; none: H - 1.

    >>> soft_pointer(np.eye(4))   # μ = 0, 1, 2, 3; Δμ_0 = μ_0 = 0 < 0.3: holds at row 0
    (array([0., 1., 2., 3.]), 0)
    >>> soft_pointer(np.eye(4)[[1, 2, 3, 3]])   # advances by 1 until rows 3, 4 share key 3
    (array([1., 2., 3., 3.]), 3)
    >>> soft_pointer(np.tile([1.0, 0, 0, 0], (4, 1)))   # all rows attend key 0: hold from row 0
    (array([0., 0., 0., 0.]), 0)
    """
    size = attention.shape[0]
    rows = attention / (attention.sum(axis=1, keepdims=True) + 1e-12)
    mu = np.maximum.accumulate(rows @ np.arange(size, dtype=np.float64))
    clipped = np.maximum(rows, 1e-12)
    entropy = -(rows * np.log(clipped)).sum(axis=1) / np.log(size)
    reliable = entropy <= np.quantile(entropy, min(entropy_quantile, 0.999))
    step = np.diff(mu, prepend=0.0)
    holding = reliable & (step < hold_threshold)
    if run_length > size:  # no run of run_length rows fits in H rows: none, stop = H - 1
        windows = np.zeros(0, dtype=bool)
    elif run_length > 1:  # rows i..i+run_length-1 all holding
        windows = np.lib.stride_tricks.sliding_window_view(holding, run_length).all(axis=1)
    else:
        windows = holding
    hits = np.flatnonzero(windows)
    return mu, int(hits[0]) if hits.size else size - 1


class SelfAttention(HorizonSelector):
    """SA ("AutoHorizon"): the horizon from a bidirectional soft pointer over action attention.

    Input: ``attention`` (H, H), post-softmax action-to-action self-attention of the action
    expert (rows = queries), averaged over heads then layers, at one denoising step
    (``attention_step``, 1-indexed, default the 3rd evaluation, clipped to T by the policy).

    Rule: forward ``(μ_f, stop_f) = Pointer(A)``, ``N_f = clamp(⌊μ_f[stop_f]⌋ + 1, 1, H)``;
    backward on A flipped on both axes, mapped back ``μ_b = reverse(H - 1 - μ')`` and
    ``N_b = clamp(⌊μ_b[max(H - 1 - stop', 0)]⌋ + 1, 1, H)``; if ``N_f + N_b >= H`` and some row
    has ``μ_b - μ_f <= 1`` the horizon is H, otherwise N_f. Note: indexing μ_b (already in
    forward order) with ``H - 1 - stop'`` is what the authors' ``bidir_soft_pointer`` does; we
    keep it so that the comparison is with their method as published.

    A policy without attention maps cannot use SA: :meth:`select` says so.

    Example:
        >>> import numpy as np
        >>> from geoaac_gym import ChunkPrediction
        >>> centre = np.minimum(np.arange(16), 9) + 2.0      # queries 10.. stop advancing
        >>> A = np.exp(-np.abs(np.arange(16)[None, :] - centre[:, None]))
        >>> d = SelfAttention().select(ChunkPrediction(np.zeros((16, 4)), attention=A))
        >>> d.diagnostics["stop_f"], d.diagnostics["N_f"], d.diagnostics["N_b"], d.horizon
        (10, 11, 11, 16)
    """

    name = "sa"
    required_fields = ("attention",)

    def __init__(
        self,
        hold_threshold: float = 0.3,
        run_length: int = 1,
        entropy_quantile: float = 0.9,
        attention_step: int = 3,
    ) -> None:
        if not np.isfinite(hold_threshold):
            raise ValueError(f"hold_threshold must be finite, got {hold_threshold!r}")
        check_int(run_length, "run_length", low=1)
        if not 0.0 <= entropy_quantile <= 1.0:
            raise ValueError(f"entropy_quantile must be in [0, 1], got {entropy_quantile!r}")
        check_int(attention_step, "attention_step (1-indexed)", low=1)
        self.hold_threshold = float(hold_threshold)
        self.run_length = int(run_length)
        self.entropy_quantile = float(entropy_quantile)
        self.attention_step = int(attention_step)

    def _missing_hint(self, missing: list[str]) -> str:
        return (
            "SA reads the policy's action self-attention (H, H); a policy that exposes no "
            "attention maps cannot use SA (request it with predict(..., record_attention=True))"
        )

    def _select(self, pred: ChunkPrediction, layout: ActionLayout) -> Decision:
        size = pred.horizon
        if size == 1:
            return Decision(1, {"reason": "H=1: a single action"})
        attention = pred.attention
        args = (self.hold_threshold, self.run_length, self.entropy_quantile)
        mu_f, stop_f = soft_pointer(attention, *args)
        n_f = min(max(int(np.floor(mu_f[stop_f])) + 1, 1), size)
        mu_rev, stop_rev = soft_pointer(attention[::-1, ::-1], *args)
        mu_b = (size - 1 - mu_rev)[::-1]
        n_b = min(max(int(np.floor(mu_b[max(size - 1 - stop_rev, 0)])) + 1, 1), size)
        meet = bool(np.any(mu_b - mu_f <= 1.0))
        horizon = size if (n_f + n_b >= size and meet) else n_f
        return Decision(
            horizon,
            {
                "mu_f": mu_f,
                "mu_b": mu_b,
                "N_f": n_f,
                "N_b": n_b,
                "stop_f": stop_f,
                "stop_b": stop_rev,
            },
        )

    def _repr_args(self) -> str:
        return (
            f"hold_threshold={self.hold_threshold}, run_length={self.run_length}, "
            f"entropy_quantile={self.entropy_quantile}, attention_step={self.attention_step}"
        )
