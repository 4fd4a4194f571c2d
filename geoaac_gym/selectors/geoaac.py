"""GeoAAC: the horizon from the geometry of one flow-matching generation (paper Sec. III)."""

from __future__ import annotations

import numpy as np

from geoaac_gym import geometry
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision

__all__ = ["GeoAAC"]


class GeoAAC(HorizonSelector):
    """Geometry-aware adaptive action chunking, exactly as ``shared/specs/geoaac.md`` fixes it.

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
    (M) and ``q``; with T = 1, ``reason`` says why the horizon is H.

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

    def __init__(
        self,
        k_min: int = 4,
        alpha: float = 3.0,
        temporal_correction: bool = True,
        motion_bound: bool = True,
        eps: float = geometry.EPS,
    ) -> None:
        if isinstance(k_min, bool) or int(k_min) != k_min or k_min < 1:
            raise ValueError(f"k_min must be an integer >= 1, got {k_min!r}")
        if not (np.isfinite(alpha) and alpha > 0):
            raise ValueError(f"alpha must be a finite number > 0, got {alpha!r}")
        if not (np.isfinite(eps) and eps >= 0):
            raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
        self.k_min = int(k_min)
        self.alpha = float(alpha)
        self.temporal_correction = bool(temporal_correction)
        self.motion_bound = bool(motion_bound)
        self.eps = float(eps)

    @property
    def label(self) -> str:
        suffix = ("" if self.temporal_correction else "-uncorrected") + (
            "" if self.motion_bound else "-nomotion"
        )
        return self.name + suffix

    def _missing_hint(self, missing: list[str]) -> str:
        return "record the velocity at every integration step (see geoaac_gym.policies.trace_euler)"

    def _horizons(
        self, actions: np.ndarray, velocities: np.ndarray, times, horizon: int, layout: ActionLayout
    ) -> tuple[np.ndarray, dict]:
        """Vectorised core: leading axes of actions (..., H, D) and velocities (..., T, H, D)."""
        steps = velocities.shape[-3]
        weights = geometry.temporal_weights(steps) if self.temporal_correction else None
        profile = geometry.prefix_geometry(velocities, times, weights, self.eps)
        k50, k_hat, cdf = geometry.boundary(profile, self.eps)
        if self.motion_bound:
            motion = np.asarray(geometry.chunk_motion(actions, layout))
            q = geometry.motion_level(motion, self.alpha)
            k_motion = np.asarray(
                geometry.motion_lower_bound(motion, horizon, self.k_min, self.alpha)
            )
            chosen = np.maximum(k50, k_motion)
        else:
            motion = q = k_motion = np.full(np.shape(k50), np.nan)
            chosen = k50
        return np.clip(chosen, 1, horizon), {
            "profile": profile,
            "F": cdf,
            "k_hat": k_hat,
            "k50": k50,
            "k_motion": k_motion,
            "motion": motion,
            "q": q,
        }

    def _no_geometry(self, horizon: int) -> Decision:
        return Decision(
            horizon, {"reason": "T=1: one velocity, no denoising transition, no geometry"}
        )

    def _select(self, pred: ChunkPrediction, layout: ActionLayout) -> Decision:
        if pred.denoising_steps == 1:
            return self._no_geometry(pred.horizon)
        chosen, diag = self._horizons(
            pred.actions, pred.velocities, pred.times, pred.horizon, layout
        )
        return Decision(int(chosen), _scalars(diag))

    def _select_batch(self, batch: ChunkBatch, layout: ActionLayout) -> list[Decision]:
        if batch.velocities.shape[1] == 1:
            return [self._no_geometry(batch.horizon) for _ in range(len(batch))]
        chosen, diag = self._horizons(
            batch.actions, batch.velocities, batch.times, batch.horizon, layout
        )
        return [
            Decision(int(chosen[i]), _scalars({k: v[i] for k, v in diag.items()}))
            for i in range(len(batch))
        ]

    def _repr_args(self) -> str:
        return (
            f"k_min={self.k_min}, alpha={self.alpha}, temporal_correction={self.temporal_correction}, "
            f"motion_bound={self.motion_bound}, eps={self.eps}"
        )


def _scalars(diag: dict) -> dict:
    """Zero-dimensional entries as Python numbers; arrays stay arrays."""
    out = {}
    for key, value in diag.items():
        if np.ndim(value) == 0:
            value = (
                float(value) if key in ("k_hat", "motion", "q") or np.isnan(value) else int(value)
            )
        out[key] = value
    return out
