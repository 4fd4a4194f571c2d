"""GeoAAC: the horizon from the geometry of one flow-matching generation (paper Sec. III)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from geoaac_gym import geometry
from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.selectors.base import HorizonSelector, decisions
from geoaac_gym.selectors.methods import MethodKind
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int, check_number

if TYPE_CHECKING:
    from geoaac_gym.tasks import Latency

__all__ = ["GeoAAC", "GeoAACLatency", "GeoAACScaled"]

# Without the motion bound the keys stay (NaN), so every decision has the same diagnostics.
_NO_MOTION = {"k_motion": math.nan, "motion": math.nan, "q": math.nan}


class GeoAAC(HorizonSelector):
    """Geometry-aware adaptive action chunking, exactly as ``docs/method.md`` fixes it.

    From the velocity trace: the prefix profile Ũ (Eqs. 2-6); k50 = ⌊k̂ + ½⌋, where the
    cumulative positive relative growth F of Ũ crosses ½ (Eqs. 7-10); the motion bound
    ``k_motion = ⌊k_min + (1 - q)(H - k_min) + ½⌋`` with ``q = min(M / α, 1)`` (Eqs. 11-13).
    The horizon is ``max(k50, k_motion)`` (Eq. 13); with T = 1 (no transition) it is H.

    Args:
        k_min: the shortest horizon the motion bound allows (Eq. 13), clamped to [1, H].
        alpha: the motion scale (Eq. 12) in the env's delta-action units: a chunk whose net
            motion reaches α may be cut at k_min. ``docs/method.md`` gives the defaults' reasons.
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
                profile,
                cdf,
                k_hat.tolist(),
                k50.tolist(),
                k_motion.tolist(),
                motions,
                levels,
                strict=True,
            )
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
    """Ours, not the paper's: GeoAAC on the part of the chunk that runs under async latency.

    With ``delay_mode`` ``"async"`` or ``"rtc"`` and a delay of d control steps (from the
    wrapper's context, :meth:`bind`), the horizon is GeoAAC's decision on the executable part
    ``a_{d+1..H}`` alone (the profile, k50 and the motion bound over its H - d actions), so
    execution ends at action d + k', that part's boundary; the wrapper's clamp
    ``d + 1 <= h <= H - d`` still applies. With no delay or ``delay_mode="hold"`` it is
    :class:`GeoAAC` exactly. Options as for GeoAAC; ``docs/method.md`` gives the reasons.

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

    def same_rule_as(self, latency: Latency | None) -> str | None:
        """GeoAAC's label with these options without async latency (no latency, a delay of
        0, or ``hold``): no action runs during an inference, the executable part is the whole
        chunk, and the decision is GeoAAC's.

        >>> from geoaac_gym.tasks import Latency
        >>> rule = GeoAACLatency(k_min=6)
        >>> rule.same_rule_as(Latency(4, "hold")), rule.same_rule_as(None)
        ('geoaac[k_min=6]', 'geoaac[k_min=6]')
        >>> rule.same_rule_as(Latency(4, "async")) is None
        True
        """
        if latency is not None and latency.delay and latency.mode != "hold":
            return None
        return GeoAAC.describe(self.spec.option_dict).label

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
    """Ours, not the paper's: GeoAAC with Eq. 12's α set to the suite's median chunk motion M
    on tuning seeds (``geoaac_gym.harness.study_tuning.median_chunk_motion``). ``alpha`` has
    no default: it is part of the label (``geoaac-scaled[alpha=14.9]``). Options as for
    :class:`GeoAAC`."""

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
