"""GeoAAC: the horizon from the geometry of one flow-matching generation (paper Sec. III)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from geoaac_gym import geometry
from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors.base import HorizonSelector, decisions
from geoaac_gym.selectors.methods import MethodKind
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int, check_number

__all__ = ["GeoAAC", "GeoAACLatency", "GeoAACScaled"]

# Without the motion bound the keys stay (NaN), so every decision has the same diagnostics.
_NO_MOTION = {"k_motion": math.nan, "motion": math.nan, "q": math.nan}


class GeoAAC(HorizonSelector):
    """Geometry-aware adaptive action chunking, exactly as ``docs/method.md`` fixes it.

    From the velocity trace of the generation: the prefix profile Ũ (Eqs. 2-6), the median
    of the cumulative positive relative growth k50 (Eqs. 7-10), and the motion-aware lower
    bound k_motion (Eqs. 11-13); the horizon is ``max(k50, k_motion)`` (Eq. 13).

    Args:
        k_min: the shortest horizon the motion bound allows (Eq. 13), clamped to [1, H].
            Default 4 = H/4 for the paper's H = 16: the paper's GR00T runs average 7.8-10.5
            actions per chunk with fixed-8 the best fixed baseline, so a floor of 4 lets
            GeoAAC go to half the best fixed horizon on fast motion but no further — below
            4 the paper's own fixed-2/fixed-4 rows lose 2-45 points (Tables I, III).
        alpha: the motion scale (Eq. 12) in the env's delta-action units. Default 3.0: the
            movement threshold the MS authors use for the same kind of normalised delta
            actions (``move_th = 3.0``), so both adaptive rules call "the chunk has moved"
            at the same scale; a chunk whose net motion reaches α may be cut at k_min.
            On MetaWorld/Fetch (actions in [-1, 1] per step) 3.0 is three full-speed steps.
        temporal_correction: use the stage weights w_t (Eq. 5); ``False`` gives U (Eq. 3),
            the paper's uncorrected ablation.
        motion_bound: apply ``max(k50, k_motion)``; ``False`` returns k50 (ablation).
        eps: the ε of Eqs. 2, 5 and 7.

    Diagnostics: ``profile`` (H,), ``F`` (H,), ``k_hat``, ``k50``, ``k_motion``, ``motion``
    (M) and ``q`` (NaN without the motion bound); with T = 1, ``reason`` says why it is H.

    Example:
        >>> import numpy as np
        >>> from geoaac_gym import ChunkPrediction
        >>> v = np.ones((8, 16, 4)); v[:, 10:] *= np.linspace(1, 3, 8)[:, None, None]
        >>> d = GeoAAC().select(ChunkPrediction(np.zeros((16, 4)), velocities=v))
        >>> d.horizon, d.diagnostics["k50"], d.diagnostics["k_motion"]   # no motion: keep H
        (16, 11, 16)
        >>> d = GeoAAC(motion_bound=False).select(ChunkPrediction(np.zeros((16, 4)), velocities=v))
        >>> d.horizon
        11
    """

    name = "geoaac"
    required_fields = ("velocities",)
    optional_fields = ("times",)
    base_label_options = ("temporal_correction", "motion_bound")  # "geoaac-uncorrected", ...

    def __init__(
        self,
        k_min: int = 4,
        alpha: float = 3.0,
        temporal_correction: bool = True,
        motion_bound: bool = True,
        eps: float = geometry.EPS,
    ) -> None:
        self.k_min = check_int(k_min, "k_min", low=1)
        self.alpha = check_number(alpha, "alpha", 0.0, strict=True)
        check_number(eps, "eps", 0.0)
        self.temporal_correction = bool(temporal_correction)
        self.motion_bound = bool(motion_bound)
        self.eps = float(eps)

    @classmethod
    def _base_label(cls, options: Mapping[str, Any]) -> str:
        suffix = ("" if options.get("temporal_correction", True) else "-uncorrected") + (
            "" if options.get("motion_bound", True) else "-nomotion"
        )
        return cls.name + suffix

    def _missing_hint(self, missing: list[str]) -> str:
        return "record the velocity at every integration step (see geoaac_gym.policies.trace_euler)"

    def _no_geometry(self, horizon: int) -> Decision:
        return Decision(
            horizon, {"reason": "T=1: one velocity, no denoising transition, no geometry"}
        )

    def _profile(self, velocities: np.ndarray, times: np.ndarray | None) -> np.ndarray:
        steps = velocities.shape[-3]  # validated by ChunkPrediction: the cached weights directly
        weights = geometry.temporal_weights(steps) if self.temporal_correction else None
        return geometry.prefix_geometry(velocities, times, weights, self.eps)

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        # One decision sits on every chunk of every rollout: plain floats after the profile.
        horizon = pred.horizon
        if pred.denoising_steps == 1:
            return self._no_geometry(horizon)
        profile = self._profile(pred.require("velocities"), pred.times)
        k50, k_hat, cdf = geometry.boundary(profile, self.eps)
        diagnostics = {"profile": profile, "F": cdf, "k_hat": k_hat, "k50": k50, **_NO_MOTION}
        chosen = k50
        if self.motion_bound:
            motion = geometry.chunk_motion(pred.actions, layout)
            q = geometry.motion_level(motion, self.alpha)
            k_motion = geometry.level_lower_bound(q, horizon, self.k_min)
            diagnostics.update(k_motion=k_motion, motion=motion, q=q)
            chosen = max(k50, k_motion)
        return Decision(min(max(chosen, 1), horizon), diagnostics)

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        # The same arithmetic as _select, vectorised over the batch (tests hold them equal):
        # every step is one call for all envs; then one Decision per env, built cheaply.
        horizon = batch.horizon
        velocities = batch.require("velocities")
        if velocities.shape[1] == 1:
            return [self._no_geometry(horizon) for _ in range(len(batch))]
        profile = self._profile(velocities, batch.times)
        k50, k_hat, cdf = geometry.boundary(profile, self.eps)
        if self.motion_bound:
            motion = geometry.chunk_motion(batch.actions, layout)
            q = geometry.motion_level(motion, self.alpha)
            k_motion = geometry.level_lower_bound(q, horizon, self.k_min)
            chosen = np.maximum(k50, k_motion)
            motions, levels = np.asarray(motion).tolist(), np.asarray(q).tolist()
            rows = zip(
                profile, cdf, k_hat.tolist(), k50.tolist(), k_motion.tolist(), motions, levels,
                strict=True,
            )  # fmt: skip - one row per env
        else:
            chosen = k50
            nan = [math.nan] * len(batch)
            rows = zip(profile, cdf, k_hat.tolist(), k50.tolist(), nan, nan, nan, strict=True)
        diagnostics = [
            {"profile": p, "F": f, "k_hat": h, "k50": k, "k_motion": km, "motion": m, "q": lq}
            for p, f, h, k, km, m, lq in rows
        ]
        return decisions(np.clip(chosen, 1, horizon).tolist(), diagnostics)

    def _repr_args(self) -> str:
        return (
            f"k_min={self.k_min}, alpha={self.alpha}, temporal_correction={self.temporal_correction}, "
            f"motion_bound={self.motion_bound}, eps={self.eps}"
        )


class GeoAACLatency(GeoAAC):
    """Ours, not the paper's: GeoAAC that knows the inference latency.

    Under async execution (``delay_mode`` ``"async"`` or ``"rtc"`` with a delay of d control
    steps) the chunk's first d actions are never executed (they belong to time spent
    computing it), and a horizon h runs actions d .. h + d - 1: the d after h are queued and
    run while the next chunk is computed. The paper's rule reads the whole chunk and cuts at
    its boundary k, so execution runs d actions past it. This variant computes the profile,
    the boundary and the motion bound on the executable part a_{d+1..H} alone (H - d
    actions) and returns its boundary k' as the horizon: execution then ends at action
    d + k', the boundary of that part (the wrapper's clamp d + 1 <= h <= H - d still holds).
    With no delay, or ``delay_mode="hold"`` (every action runs), it is :class:`GeoAAC`
    exactly. The delay comes from the wrapper's context (:meth:`bind`); options as for GeoAAC.

    Diagnostics: GeoAAC's, over the executable part, and ``execution_start`` (d).
    """

    name = "geoaac-latency"
    kind = MethodKind.OURS
    family = "geoaac"

    def bind(self, context: ExecutionContext) -> None:
        if self.context is not None and self.context.execution_start != context.execution_start:
            raise ValueError(
                f"geoaac-latency is bound to wrappers that execute from action "
                f"{self.context.execution_start} and {context.execution_start}; give each "
                "wrapper its own selector"
            )
        super().bind(context)

    @property
    def execution_start(self) -> int:
        """d, the index of the first executed action (0 before :meth:`bind`)."""
        return 0 if self.context is None else self.context.execution_start

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        start = self.execution_start
        if not start:
            return super()._select(pred, layout, step)
        part = ChunkPrediction(
            pred.actions[start:], velocities=pred.require("velocities")[:, start:], times=pred.times
        )
        decision = super()._select(part, layout, step)
        decision.diagnostics["execution_start"] = start
        return decision

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        start = self.execution_start
        if not start:
            return super()._select_batch(batch, layout, steps)
        part = ChunkBatch(
            batch.actions[:, start:],
            velocities=batch.require("velocities")[:, :, start:],
            times=batch.times,
        )
        decided = super()._select_batch(part, layout, steps)
        for decision in decided:
            decision.diagnostics["execution_start"] = start
        return decided


class GeoAACScaled(GeoAAC):
    """Ours, not the paper's: GeoAAC with the motion scale alpha of Eq. 12 set on the suite's
    own scale, the median chunk motion M that the paper's rule sees on tuning seeds
    (``geoaac_gym.harness.study_tuning.median_chunk_motion``), rather than a constant.
    ``alpha`` has no default: the value is part of the label (``geoaac-scaled[alpha=14.9]``)
    and of the run."""

    name = "geoaac-scaled"
    kind = MethodKind.OURS
    family = "geoaac"

    def __init__(
        self,
        alpha: float,
        k_min: int = 4,
        temporal_correction: bool = True,
        motion_bound: bool = True,
        eps: float = geometry.EPS,
    ) -> None:
        super().__init__(k_min, alpha, temporal_correction, motion_bound, eps)
