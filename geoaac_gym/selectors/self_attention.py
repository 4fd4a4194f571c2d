"""SA: the action self-attention soft pointer (Wang et al., "VLA Knows Its Limits", arXiv 2602.21445)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from geoaac_gym.execution import DecisionStep
from geoaac_gym.selectors.base import HorizonSelector, decisions
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int

__all__ = ["SelfAttention", "soft_pointer", "soft_pointers"]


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
    mu, stop = soft_pointers(
        np.asarray(attention)[None], hold_threshold, run_length, entropy_quantile
    )
    return mu[0], int(stop[0])


def _row_quantiles(values: np.ndarray, q: float) -> np.ndarray:
    """``np.quantile(values, q, axis=-1)`` (linear interpolation) of (B, n), with NumPy's
    arithmetic step by step (the same bits): index ``(n - 1)·q``; a + (b - a)·t below t = ½,
    b - (b - a)·(1 - t) from there on."""
    count = values.shape[-1]
    index = (count - 1) * q
    if index >= count - 1:
        return values.max(axis=-1)
    low = math.floor(index)
    weight = index - low
    ordered = np.sort(values, axis=-1)
    below, above = ordered[:, low], ordered[:, low + 1]
    gap = above - below
    if weight >= 0.5:
        return above - gap * (1 - weight)
    return below + gap * weight


def soft_pointers(
    attention: np.ndarray,
    hold_threshold: float = 0.3,
    run_length: int = 1,
    entropy_quantile: float = 0.9,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`soft_pointer` of B maps at once: attention (B, H, H) -> μ (B, H), stop rows (B,).

    Every step is per row (a row-wise reduction, one vector-matrix product per map, the
    quantile along a row), so a map gives the same bits alone and in a batch."""
    batch, size = attention.shape[0], attention.shape[-1]
    rows = attention / (attention.sum(axis=-1, keepdims=True) + 1e-12)
    mu = np.maximum.accumulate(rows @ np.arange(size, dtype=np.float64), axis=-1)
    clipped = np.maximum(rows, 1e-12)
    entropy = -(rows * np.log(clipped)).sum(axis=-1) / np.log(size)
    reliable = entropy <= _row_quantiles(entropy, min(entropy_quantile, 0.999))[:, None]
    step = np.empty_like(mu)  # Δμ_0 = μ_0, Δμ_i = μ_i - μ_{i-1}
    step[:, 0] = mu[:, 0]
    np.subtract(mu[:, 1:], mu[:, :-1], out=step[:, 1:])
    holding = reliable & (step < hold_threshold)
    if run_length > size:  # no run of run_length rows fits in H rows: none, stop = H - 1
        return mu, np.full(batch, size - 1)
    if run_length > 1:  # rows i..i+run_length-1 all holding
        holding = np.lib.stride_tricks.sliding_window_view(holding, run_length, axis=-1).all(
            axis=-1
        )
    return mu, np.where(holding.any(axis=-1), np.argmax(holding, axis=-1), size - 1)


class SelfAttention(HorizonSelector):
    """SA ("AutoHorizon"): the horizon from a bidirectional soft pointer over action attention.

    Input: ``attention`` (H, H), post-softmax action-to-action self-attention of the action
    expert (rows = queries), averaged over heads then layers, at one denoising step
    (``attention_step``, 1-indexed, default the 3rd evaluation, clipped to T by the policy).

    Rule: forward ``(μ_f, stop_f) = Pointer(A)``, ``N_f = clamp(⌊μ_f[stop_f]⌋ + 1, 1, H)``;
    backward on A flipped on both axes, mapped back ``μ_b = reverse(H - 1 - μ')`` and
    ``N_b = clamp(⌊μ_b[max(H - 1 - stop', 0)]⌋ + 1, 1, H)``; if ``N_f + N_b >= H`` and some row
    has ``μ_b - μ_f <= 1`` the horizon is H, otherwise N_f; H = 1 gives 1. μ_b, already in
    forward order, is indexed with ``H - 1 - stop'`` as the authors' ``bidir_soft_pointer`` does.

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

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        # One decision is a batch of one through the batched rule: the same bits by design.
        if pred.horizon == 1:
            return self._single_action()
        return self._decide(pred.require("attention")[None])[0]

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        if batch.horizon == 1:
            return [self._single_action() for _ in range(len(batch))]
        return self._decide(batch.require("attention"))

    @staticmethod
    def _single_action() -> Decision:
        return Decision(1, {"reason": "H=1: a single action"})

    def _decide(self, attention: np.ndarray) -> list[Decision]:
        """The rule for B maps (B, H, H) at once, H >= 2."""
        size = attention.shape[-1]
        args = (self.hold_threshold, self.run_length, self.entropy_quantile)
        mu_f, stop_f = soft_pointers(attention, *args)
        n_f = np.clip(np.floor(mu_f[np.arange(len(mu_f)), stop_f]).astype(np.int64) + 1, 1, size)
        mu_rev, stop_rev = soft_pointers(attention[:, ::-1, ::-1], *args)
        mu_b = (size - 1 - mu_rev)[:, ::-1]
        at = np.maximum(size - 1 - stop_rev, 0)
        n_b = np.clip(np.floor(mu_b[np.arange(len(mu_b)), at]).astype(np.int64) + 1, 1, size)
        meet = np.any(mu_b - mu_f <= 1.0, axis=-1)
        horizon = np.where((n_f + n_b >= size) & meet, size, n_f)
        rows = zip(
            mu_f, mu_b, n_f.tolist(), n_b.tolist(), stop_f.tolist(), stop_rev.tolist(), strict=True
        )
        diagnostics = [
            {"mu_f": f, "mu_b": b, "N_f": nf, "N_b": nb, "stop_f": sf, "stop_b": sb}
            for f, b, nf, nb, sf, sb in rows
        ]
        return decisions(horizon.tolist(), diagnostics)

    def _repr_args(self) -> str:
        return (
            f"hold_threshold={self.hold_threshold}, run_length={self.run_length}, "
            f"entropy_quantile={self.entropy_quantile}, attention_step={self.attention_step}"
        )
