"""MS: multi-sampling action entropy (Liang et al., CVPR 2026, arXiv 2604.04161)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from geoaac_gym import geometry
from geoaac_gym.execution import DecisionStep
from geoaac_gym.selectors.base import HorizonSelector, decisions
from geoaac_gym.types import ActionLayout, ChunkBatch, ChunkPrediction, Decision
from geoaac_gym.utils.validation import check_int, check_number

__all__ = ["MultiSample", "gaussian_entropy", "bernoulli_entropy", "step_entropy"]

_LOG_2PI_E = float(np.log(2.0 * np.pi * np.e))


def gaussian_entropy(values: np.ndarray, ridge: float = 1e-6) -> np.ndarray:
    """Differential entropy of a Gaussian fitted per step: values (..., N, H, d) -> (..., H).

    ``½[d·ln(2πe) + ln det(Σ + ridge·I)]`` with Σ the sample covariance (ddof = 1);
    a non-positive determinant gives -inf. Leading axes are a batch: one row gives bit for
    bit what it gives alone (every step is element by element or one LAPACK call per
    matrix).

    >>> x = np.array([[[0.0]], [[2.0]]])          # N=2, H=1, d=1: variance 2
    >>> gaussian_entropy(x, ridge=0.0).round(6)   # ½(ln 2πe + ln 2)
    array([1.765512])
    """
    count, dim = values.shape[-3], values.shape[-1]
    centred = values - values.mean(axis=-3, keepdims=True)
    cov = np.einsum("...nhi,...nhj->...hij", centred, centred) / (count - 1)
    cov += ridge * np.eye(dim)
    sign, logdet = np.linalg.slogdet(cov)
    return np.where(sign > 0, 0.5 * (dim * _LOG_2PI_E + logdet), -np.inf)


def bernoulli_entropy(gripper: np.ndarray) -> np.ndarray:
    """Entropy in nats of p = fraction of samples with gripper > 0: (..., N, H) -> (..., H).

    >>> bernoulli_entropy(np.array([[1.0], [-1.0]])).round(6)   # p = ½: ln 2
    array([0.693147])
    """
    p = np.clip((gripper > 0).mean(axis=-2), 1e-9, 1.0 - 1e-9)
    return -(p * np.log(p) + (1.0 - p) * np.log(1.0 - p))


def _group(samples: np.ndarray, indices: tuple[int, ...]) -> np.ndarray:
    """``samples[..., indices]`` as a C-contiguous array: the layout of a fancy index depends
    on the leading axes, and the covariance's sums must not (a row alone = a row in a batch)."""
    return np.ascontiguousarray(samples[..., list(indices)])


def step_entropy(
    samples: np.ndarray, layout: ActionLayout, weights: tuple[float, float, float] = (1.0, 1.0, 1.0)
) -> np.ndarray:
    """MS step 2: ``H_t = w_pos·G(trans) + w_rot·G(rot) + w_grip·B(gripper)`` for t = 1..H.

    ``samples`` (..., N, H, D), already normalised. Groups absent from the layout contribute 0.
    """
    entropy = np.zeros(samples.shape[:-3] + samples.shape[-2:-1])
    w_pos, w_rot, w_grip = weights
    if layout.translation:
        entropy = entropy + w_pos * gaussian_entropy(_group(samples, layout.translation))
    if layout.rotation:
        entropy = entropy + w_rot * gaussian_entropy(_group(samples, layout.rotation))
    if layout.gripper is not None:
        entropy = entropy + w_grip * bernoulli_entropy(samples[..., layout.gripper])
    return entropy


def _normalise(samples: np.ndarray, layout: ActionLayout) -> np.ndarray:
    """Map to [-1, 1] with the layout's bounds where they are finite (MS step 1)."""
    if layout.bounds is None:
        return samples
    low, high = layout.bounds
    finite = np.isfinite(low) & np.isfinite(high)
    if not finite.any():
        return samples
    out = samples.copy()
    out[..., finite] = (
        2.0 * (samples[..., finite] - low[finite]) / (high[finite] - low[finite]) - 1.0
    )
    return out


def _nearest_to_mean(samples: np.ndarray) -> np.ndarray:
    """(..., N, H, D) -> (...): the sample nearest (L2 over the chunk) to the mean chunk."""
    count = samples.shape[-3]
    gaps = samples - samples.mean(axis=-3, keepdims=True)
    return np.argmin(np.linalg.norm(gaps.reshape(*samples.shape[:-3], count, -1), axis=-1), axis=-1)


def _first_true(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Along the last axis of (..., K): (index of the first True, whether there is one);
    K may be 0."""
    if mask.shape[-1] == 0:
        return np.zeros(mask.shape[:-1], dtype=np.int64), np.zeros(mask.shape[:-1], dtype=bool)
    return np.argmax(mask, axis=-1), np.asarray(mask.any(axis=-1))


class MultiSample(HorizonSelector):
    """MS: the horizon from the entropy of N stochastic chunks, floored by movement.

    The exact rule of ``docs/method.md`` (MS) (the authors' "gaussian_bernoulli"):

    1. normalise the N samples to [-1, 1] with the layout's finite bounds;
    2. per step, Gaussian entropy of the translational and rotational groups plus the
       Bernoulli entropy of the gripper; 3. prefix means Ē_k;
    4. ``k_ent = max(argmax_{k=1..H-1}(Ē_{k+1} - Ē_k), 2)`` — just before the largest rise;
    5. ``k_move`` = first k >= 2 whose executed prefix has moved more than
       ``move_threshold`` (translation + rotation angle + ``toggle_weight`` once the gripper
       has toggled within the prefix),
       else H; 6. ``horizon = max(k_move, k_ent)``, within [1, H].

    Args:
        move_threshold: the movement floor's threshold in env action units (default 3.0).
        num_samples: N, the stochastic chunks a policy draws per decision (default 20);
            the wrapper shapes its ``samples`` field with it. Cost: N samples per decision.
        executed_sample: ``"first"`` executes the prediction's ``actions`` (by convention
            ``samples[0]``); ``"mean"`` executes the sample nearest (L2) to the mean chunk;
            ``"backward"`` the sample nearest, by 0.99-discounted L2, to the unexecuted tail of
            the previous chunk (the wrapper's ``step.tail``; sample 0 at an episode's first
            decision). The chosen sample is returned in :attr:`Decision.actions`.
        weights: (w_pos, w_rot, w_grip) of step 2.
        toggle_weight: movement added in step 5 to a prefix in which the binarised gripper
            toggles at least once (an indicator: two toggles add it once).

    Non-finite entropy rises (only possible if a covariance degenerates despite the ridge)
    are never the argmax. With H = 1 the horizon is 1. N < 2 is an error (no covariance).

    Example:
        >>> import numpy as np
        >>> from geoaac_gym import ActionLayout, ChunkPrediction
        >>> rng = np.random.default_rng(0)
        >>> spread = np.r_[np.full(6, 0.01), np.full(10, 0.5)][None, :, None]  # diverge at 7
        >>> samples = spread * rng.standard_normal((20, 16, 4))
        >>> executed = np.zeros((16, 4)); executed[:, 0] = 0.5     # 0.5 per step along x
        >>> d = MultiSample().select(ChunkPrediction(executed, samples=samples),
        ...                          ActionLayout(gripper=3))
        >>> d.diagnostics["k_ent"], d.diagnostics["k_move"], d.horizon   # 0.5·7 > 3.0
        (6, 7, 7)
    """

    name = "ms"
    required_fields = ("samples",)

    def __init__(
        self,
        move_threshold: float = 3.0,
        num_samples: int = 20,
        executed_sample: str = "first",
        weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
        toggle_weight: float = 0.2,
    ) -> None:
        check_number(move_threshold, "move_threshold", 0.0)
        check_int(num_samples, "num_samples (a covariance needs two)", low=2)
        if executed_sample not in ("first", "mean", "backward"):
            raise ValueError(
                f"executed_sample must be 'first', 'mean' or 'backward', got {executed_sample!r}"
            )
        if len(weights) != 3 or not all(np.isfinite(w) for w in weights):
            raise ValueError(
                f"weights must be three finite numbers (pos, rot, grip), got {weights!r}"
            )
        self.move_threshold = float(move_threshold)
        self.num_samples = int(num_samples)
        self.executed_sample = executed_sample
        w_pos, w_rot, w_grip = (float(w) for w in weights)
        self.weights = (w_pos, w_rot, w_grip)
        self.toggle_weight = float(toggle_weight)

    @classmethod
    def _samples(cls, options: Mapping[str, Any]) -> int:
        return int(options.get("num_samples", 20))

    def _missing_hint(self, missing: list[str]) -> str:
        return f"draw N >= 2 chunks per observation (e.g. policy.predict(obs, num_samples={self.num_samples}))"

    def check(self, pred: ChunkPrediction | ChunkBatch) -> None:
        super().check(pred)
        count = pred.require("samples").shape[-3]
        if count < 2:
            raise ValueError(
                f"MultiSample needs samples with N >= 2 chunks for a covariance, got N={count}"
            )

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        # The batched rule on one row: every step works on the trailing axes alone, so a
        # decision has the same bits alone and inside a batch (tests hold them equal).
        samples, index, executed = pred.require("samples"), None, pred.actions
        if self.executed_sample == "backward":
            index = _nearest_to_tail(samples, step.tail)
        elif self.executed_sample == "mean":
            index = int(_nearest_to_mean(samples))
        if index is not None:
            executed = samples[index]
        entropy, prefix, movement, k_ent, k_move, chosen = self._rule(samples, executed, layout)
        diag: dict[str, Any] = {} if index is None else {"executed_sample": index}
        diag.update(
            entropy=entropy,
            prefix_entropy=prefix,
            movement=movement,
            k_ent=int(k_ent),
            k_move=int(k_move),
        )
        return Decision(int(chosen), diag, None if index is None else executed)

    def _select_batch(
        self, batch: ChunkBatch, layout: ActionLayout, steps: Sequence[DecisionStep]
    ) -> list[Decision]:
        samples, executed, indices = batch.require("samples"), batch.actions, None
        if self.executed_sample == "mean":
            indices = _nearest_to_mean(samples)
        elif self.executed_sample == "backward":
            indices = np.array([_nearest_to_tail(samples[i], s.tail) for i, s in enumerate(steps)])
        if indices is not None:
            executed = samples[np.arange(len(batch)), indices]
        entropy, prefix, movement, k_ent, k_move, chosen = self._rule(samples, executed, layout)
        rows = zip(entropy, prefix, movement, k_ent.tolist(), k_move.tolist(), strict=True)
        if indices is None:
            diagnostics = [
                {"entropy": e, "prefix_entropy": p, "movement": m, "k_ent": ke, "k_move": km}
                for e, p, m, ke, km in rows
            ]
            return decisions(chosen.tolist(), diagnostics)
        diagnostics = [
            {
                "executed_sample": i,
                "entropy": e,
                "prefix_entropy": p,
                "movement": m,
                "k_ent": ke,
                "k_move": km,
            }
            for i, (e, p, m, ke, km) in zip(indices.tolist(), rows, strict=True)
        ]
        return decisions(chosen.tolist(), diagnostics, list(executed))

    def _rule(
        self, samples: np.ndarray, executed: np.ndarray, layout: ActionLayout
    ) -> tuple[np.ndarray, ...]:
        """Steps 1-5 on samples (..., N, H, D) and the executed chunks (..., H, D): entropy,
        prefix entropy and movement (..., H); k_ent, k_move and the horizon (...)."""
        horizon = samples.shape[-2]
        entropy = step_entropy(_normalise(samples, layout), layout, self.weights)
        prefix = np.cumsum(entropy, axis=-1) / np.arange(1, horizon + 1)
        with np.errstate(invalid="ignore"):  # inf - inf where a covariance degenerated
            rise = np.diff(prefix, axis=-1)
        rise[np.isnan(rise)] = -np.inf  # never the argmax
        if horizon > 1:
            k_ent = np.minimum(np.maximum(np.argmax(rise, axis=-1) + 1, 2), horizon)
        else:
            k_ent = np.ones(samples.shape[:-3], dtype=np.int64)
        movement = geometry.prefix_motion(executed, layout, self.toggle_weight)
        first, moved = _first_true(movement[..., 1:] > self.move_threshold)
        k_move = np.where(moved, first + 2, horizon)
        chosen = np.minimum(np.maximum(k_move, k_ent), horizon)
        return entropy, prefix, movement, k_ent, k_move, chosen

    def _repr_args(self) -> str:
        return (
            f"move_threshold={self.move_threshold}, num_samples={self.num_samples}, "
            f"executed_sample={self.executed_sample!r}"
        )


def _nearest_to_tail(samples: np.ndarray, tail: np.ndarray | None) -> int:
    """The sample whose first actions are nearest the previous chunk's unexecuted tail:
    ``argmin_i Σ_k 0.99^k ‖s_i[k] - tail[k]‖`` over the overlap; sample 0 without a tail."""
    if tail is None or len(tail) == 0:
        return 0
    overlap = min(len(tail), samples.shape[1])
    gaps = np.linalg.norm(samples[:, :overlap] - tail[:overlap], axis=-1)  # (N, k)
    return int(np.argmin(gaps @ (0.99 ** np.arange(overlap))))
