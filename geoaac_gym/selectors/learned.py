"""A learned horizon rule: a small MLP over the features of one generation, run in NumPy.

A rule trained on the horizon-selection MDP (``geoaac-gym train-horizon``, SB3 PPO) is
exported to a folder (:func:`save_export`, :func:`load_export`; nothing is unpickled) and
used as the selector ``learned[path=DIR]``, with neither torch nor SB3. The rule is
``h = argmax(logits) + 1`` (the first of equal logits).

The features (:func:`horizon_features`, float32, every entry in [0, 1], ``2H + 6`` of them):
``0 .. H-1`` Ũ_k / max Ũ (Eq. 5); ``H .. 2H-1`` F_k (Eq. 9); ``2H`` k̂ / H; ``2H + 1`` k50 / H;
``2H + 2`` q = min(M / s, 1) with s = :func:`max_chunk_motion`; ``2H + 3`` d / H; ``2H + 4``
1 under async or rtc with d > 0; ``2H + 5`` t / L clipped to 1. ``geometry_features=False``
(the ablation) zeroes entries ``0 .. 2H+2`` and keeps the size; a trace with T = 1 has
entries ``0 .. 2H+1`` at 0. ``docs/learned.md`` describes the features and the export.

>>> import numpy as np
>>> from geoaac_gym import ActionLayout, ChunkPrediction
>>> v = np.ones((8, 16, 4)); v[:, 10:] *= np.linspace(1, 3, 8)[:, None, None]
>>> x = horizon_features(ChunkPrediction(np.zeros((16, 4)), velocities=v), ActionLayout(),
...                      inference_delay=4, delay_mode="async", step=125, max_steps=500)
>>> x.shape, float(x[33]), float(x[35]), float(x[36]), float(x[37])   # k50 = 11; d/H; async; t/L
((38,), 0.6875, 0.25, 1.0, 0.25)
"""

from __future__ import annotations

import difflib
import json
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym import geometry
from geoaac_gym.execution import DecisionStep, ExecutionContext
from geoaac_gym.planner import DELAY_MODES
from geoaac_gym.selectors.base import HorizonSelector
from geoaac_gym.selectors.methods import MethodKind
from geoaac_gym.types import ActionLayout, ChunkPrediction, Decision
from geoaac_gym.utils.io_utils import atomic_write_bytes, write_json
from geoaac_gym.utils.validation import check_int

__all__ = [
    "ACTIVATIONS",
    "CONFIG_FILE",
    "FORMAT",
    "FORMAT_VERSION",
    "WEIGHTS_FILE",
    "LearnedExport",
    "LearnedHorizon",
    "bundled_exports",
    "feature_names",
    "feature_size",
    "horizon_features",
    "load_export",
    "mlp_logits",
    "max_chunk_motion",
    "save_export",
]

#: The ``format`` marker of an export's ``config.json``.
FORMAT = "geoaac-gym-learned-horizon"
#: The ``format_version`` :func:`save_export` writes and :func:`load_export` reads.
FORMAT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"

#: The hidden layers' activations an export may name (SB3's ``activation_fn``, lower case).
ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "tanh": np.tanh,
    "relu": lambda x: np.maximum(x, np.float32(0.0)),
}

#: Where named exports that ship with the package live (``learned[path=<name>]``).
BUNDLED_DIR = Path(__file__).with_name("learned_rules")


# --- the features ---------------------------------------------------------------------------


def feature_size(horizon: int) -> int:
    """Entries of the feature vector of a chunk of ``horizon`` actions: ``2H + 6``."""
    return 2 * check_int(horizon, "horizon", low=1) + 6


def feature_names(horizon: int) -> list[str]:
    """The names of the entries, in order (what ``config.json`` records).

    >>> feature_names(2)
    ['profile_1', 'profile_2', 'F_1', 'F_2', 'k_hat', 'k50', 'q', 'delay', 'async', 'time']
    """
    size = check_int(horizon, "horizon", low=1)
    return [
        *(f"profile_{k}" for k in range(1, size + 1)),
        *(f"F_{k}" for k in range(1, size + 1)),
        "k_hat",
        "k50",
        "q",
        "delay",
        "async",
        "time",
    ]  # fmt: skip  # the six scalar features on one line


def max_chunk_motion(layout: ActionLayout, horizon: int) -> float:
    """The scale s of the motion feature: the largest net motion M (Eq. 11) that a chunk of
    ``horizon`` actions within ``layout``'s bounds can have, ``H · ‖max(|low|, |high|)‖``
    over the translation dims plus π with rotation dims (an angle is at most π).

    Dims without finite bounds count as 1 (a unit action); a layout without translation and
    rotation has M = 0 always, and s = 1.

    >>> max_chunk_motion(ActionLayout(translation=(0, 1, 2), low=-np.ones(4), high=np.ones(4)), 16)
    27.712812921102035
    """
    horizon = check_int(horizon, "horizon", low=1)
    trans = list(layout.translation)
    scale = 0.0
    if trans:
        if layout.bounds is not None:
            low, high = layout.bounds
            reach = np.maximum(np.abs(low[trans]), np.abs(high[trans]))
            reach = np.where(np.isfinite(reach), reach, 1.0)
        else:
            reach = np.ones(len(trans))
        scale += horizon * float(np.sqrt(np.sum(reach**2)))
    if layout.rotation:
        scale += math.pi
    return scale if scale > 0 else 1.0


def horizon_features(
    pred: ChunkPrediction,
    layout: ActionLayout,
    *,
    inference_delay: int,
    delay_mode: str = "hold",
    step: int,
    max_steps: int,
    geometry_features: bool = True,
    scale: float | None = None,
) -> np.ndarray:
    """The feature vector (float32, ``2H + 6``, every entry in [0, 1]) of one generation:
    the module docstring lists the entries.

    Args:
        pred: the prediction; with ``geometry_features`` its velocity trace is read.
        layout: the env's action layout (the motion's dims and bounds).
        inference_delay: d, control steps one inference takes.
        delay_mode: ``"hold"``, ``"async"`` or ``"rtc"``.
        step: control steps already run in the episode.
        max_steps: the episode limit L (>= 1).
        geometry_features: ``False``: the ablation, entries ``0 .. 2H+2`` are 0.
        scale: the motion scale s; ``None``: :func:`max_chunk_motion` of ``layout``.
    """
    horizon = pred.horizon
    delay = check_int(inference_delay, "inference_delay")
    if delay_mode not in DELAY_MODES:
        raise ValueError(f"delay_mode must be one of {list(DELAY_MODES)}, got {delay_mode!r}")
    limit = check_int(max_steps, "max_steps", low=1)
    out = np.zeros(feature_size(horizon), dtype=np.float64)
    if geometry_features:
        velocities = pred.velocities
        if velocities is None:
            raise ValueError(
                "the geometry features need the prediction's velocity trace (velocities, "
                "(T, H, D)); use geometry_features=False for the latency-and-time ablation"
            )
        steps = velocities.shape[0]
        if steps > 1:
            profile = geometry.prefix_geometry(
                velocities, pred.times, geometry.temporal_weights(steps)
            )
            k50, k_hat, cdf = geometry.boundary(profile)
            top = float(profile.max())
            out[:horizon] = profile / top if top > 0 else 0.0
            out[horizon : 2 * horizon] = cdf
            out[2 * horizon] = k_hat / horizon
            out[2 * horizon + 1] = k50 / horizon
        s = max_chunk_motion(layout, horizon) if scale is None else float(scale)
        out[2 * horizon + 2] = geometry.motion_level(geometry.chunk_motion(pred.actions, layout), s)
    out[2 * horizon + 3] = delay / horizon
    out[2 * horizon + 4] = 1.0 if delay and delay_mode != "hold" else 0.0
    out[2 * horizon + 5] = min(max(int(step), 0) / limit, 1.0)
    return np.clip(out, 0.0, 1.0).astype(np.float32)


# --- the export -----------------------------------------------------------------------------


class LearnedExport:
    """A loaded export: the layers (float32), the config, and the NumPy forward pass."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], config: dict[str, Any]):
        self.layers, self.config = layers, config
        self.chunk_size = int(config["chunk_size"])
        self.geometry = bool(config["features"]["geometry"])
        scale = config["features"].get("motion_scale")
        self.motion_scale = None if scale is None else float(scale)
        self.activation = config["network"]["activation"]
        self.max_episode_steps = config.get("max_episode_steps")
        training = config.get("training") or {}
        data, settings = training.get("data") or {}, training.get("settings") or {}
        policy = data.get("policy") or settings.get("policy")
        #: The policy whose chunks the rule was trained on (its training metadata), if named.
        self.trained_policy = None if policy is None else str(policy)

    def logits(self, features: np.ndarray) -> np.ndarray:
        """(..., 2H + 6) features -> (..., H) logits."""
        return mlp_logits(self.layers, self.activation, features)


def mlp_logits(
    layers: list[tuple[np.ndarray, np.ndarray]], activation: str, features: np.ndarray
) -> np.ndarray:
    """The MLP in float32: ``act(W x + b)`` for every layer but the last, then ``W x + b``
    (SB3's ``mlp_extractor.policy_net`` followed by ``action_net``)."""
    act = ACTIVATIONS[activation]
    h = np.asarray(features, dtype=np.float32)
    for weight, bias in layers[:-1]:
        h = act(h @ weight.T + bias)
    weight, bias = layers[-1]
    return h @ weight.T + bias


def _layer_names(hidden: int) -> list[tuple[str, str]]:
    return [*((f"W{i}", f"b{i}") for i in range(hidden)), ("W_out", "b_out")]


def save_export(
    directory: str | os.PathLike[str],
    layers: list[tuple[np.ndarray, np.ndarray]],
    *,
    chunk_size: int,
    geometry_features: bool,
    activation: str,
    scale: float | None = None,
    max_episode_steps: int | None = None,
    training: Mapping[str, Any] | None = None,
) -> Path:
    """Write an export (``model.safetensors`` then ``config.json``, each atomically) of the
    MLP ``layers`` [(W (out, in), b (out,)), ...] to ``directory``; returns it."""
    from safetensors.numpy import save

    directory = Path(directory)
    horizon = check_int(chunk_size, "chunk_size", low=1)
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    names = _layer_names(len(layers) - 1)
    tensors = {}
    for (w_name, b_name), (weight, bias) in zip(names, layers, strict=True):
        tensors[w_name] = np.ascontiguousarray(weight, dtype=np.float32)
        tensors[b_name] = np.ascontiguousarray(bias, dtype=np.float32)
    config = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "chunk_size": horizon,
        "features": {
            "geometry": bool(geometry_features),
            "size": feature_size(horizon),
            "motion_scale": None if scale is None else float(scale),
            "names": feature_names(horizon),
        },
        "network": {
            "hidden": [int(w.shape[0]) for w, _ in layers[:-1]],
            "activation": activation,
            "tensors": {k: list(v.shape) for k, v in tensors.items()},
        },
        "max_episode_steps": None if max_episode_steps is None else int(max_episode_steps),
        "training": dict(training or {}),
    }
    _check_layers([(tensors[w], tensors[b]) for w, b in names], config, directory / WEIGHTS_FILE)
    directory.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(directory / WEIGHTS_FILE, save(tensors))
    write_json(directory / CONFIG_FILE, config)
    return directory


def _check_layers(layers: list[tuple[np.ndarray, np.ndarray]], config: dict, where: Path) -> None:
    """Shapes chain from the features (2H + 6) to the logits (H); finite values."""
    inputs, horizon = config["features"]["size"], config["chunk_size"]
    width = inputs
    for i, (weight, bias) in enumerate(layers):
        last = i == len(layers) - 1
        out = horizon if last else None
        name = "W_out" if last else f"W{i}"
        if (
            weight.ndim != 2
            or weight.shape[1] != width
            or (out is not None and weight.shape[0] != out)
        ):
            expected = f"({out if out is not None else 'n'}, {width})"
            raise ValueError(f"{where}: {name} must have shape {expected}, got {weight.shape}")
        if bias.shape != (weight.shape[0],):
            raise ValueError(
                f"{where}: the bias of {name} must have shape ({weight.shape[0]},), got {bias.shape}"
            )
        if not (np.isfinite(weight).all() and np.isfinite(bias).all()):
            raise ValueError(f"{where}: {name} or its bias holds NaN or infinity")
        width = weight.shape[0]


def resolve_export(path: str | os.PathLike[str]) -> Path:
    """The export folder ``path`` names: a directory, or the name of a bundled export."""
    directory = Path(path).expanduser()
    if not directory.is_dir() and (BUNDLED_DIR / str(path)).is_dir():
        directory = BUNDLED_DIR / str(path)
    if not directory.is_dir():
        bundled = bundled_exports()
        close = difflib.get_close_matches(str(path), bundled, n=2)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(
            f"learned horizon export {str(path)!r} is neither a directory (a folder with "
            f"{CONFIG_FILE} and {WEIGHTS_FILE}, written by geoaac-gym train-horizon) nor a "
            f"bundled rule; the bundled rules: {', '.join(bundled) or 'none'}.{hint}"
        )
    return directory


def bundled_exports() -> list[str]:
    """The names of the exports that ship with the package (``learned[path=<name>]``).

    >>> bundled_exports()
    ['mt10', 'mt10-nogeometry']
    """
    return sorted(p.name for p in BUNDLED_DIR.iterdir() if (p / CONFIG_FILE).is_file())


def load_export(path: str | os.PathLike[str]) -> LearnedExport:
    """Read and check an export folder (see the module docstring); a ``ValueError`` names
    the file and what was expected."""
    directory = resolve_export(path)
    config_path, weights_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    for required in (config_path, weights_path):
        if not required.is_file():
            raise ValueError(
                f"{required} is missing: a learned horizon export holds {CONFIG_FILE} and "
                f"{WEIGHTS_FILE} (written by geoaac-gym train-horizon)"
            )
    try:
        config = json.loads(config_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{config_path}: not a JSON file ({exc})") from None
    if not isinstance(config, dict) or config.get("format") != FORMAT:
        found = config.get("format") if isinstance(config, dict) else type(config).__name__
        raise ValueError(f"{config_path}: expected format {FORMAT!r}, got {found!r}")
    if config.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{config_path}: format_version {config.get('format_version')!r} is not the one "
            f"this version reads ({FORMAT_VERSION})"
        )
    try:
        horizon = check_int(config["chunk_size"], "chunk_size", low=1)
        features, network = config["features"], config["network"]
        hidden = [check_int(n, "network.hidden[]", low=1) for n in network["hidden"]]
        geometry_flag, size = features["geometry"], features["size"]
        activation = network["activation"]
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(
            f"{config_path}: expected chunk_size, features (geometry, size, motion_scale) and "
            f"network (hidden, activation); {type(exc).__name__}: {exc}"
        ) from None
    if not isinstance(geometry_flag, bool) or size != feature_size(horizon):
        raise ValueError(
            f"{config_path}: features must have geometry true/false and size 2H + 6 = "
            f"{feature_size(horizon)} for chunk_size {horizon}, got {geometry_flag!r}, {size!r}"
        )
    if activation not in ACTIVATIONS:
        raise ValueError(
            f"{config_path}: network.activation must be one of {sorted(ACTIVATIONS)}, got "
            f"{activation!r}"
        )
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    try:
        tensors = load_file(weights_path)
    except (SafetensorError, OSError, ValueError) as exc:
        raise ValueError(f"{weights_path}: not a safetensors file ({exc})") from None
    names = _layer_names(len(hidden))
    expected = [n for pair in names for n in pair]
    missing = [n for n in expected if n not in tensors]
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{weights_path}: expected the tensors {expected} (network.hidden = {hidden} in "
            f"{CONFIG_FILE}); missing {missing}, unexpected {unexpected}"
        )
    layers = [(tensors[w].astype(np.float32), tensors[b].astype(np.float32)) for w, b in names]
    _check_layers(layers, config, weights_path)
    for i, width in enumerate(hidden):
        if layers[i][0].shape[0] != width:
            raise ValueError(
                f"{weights_path}: W{i} has {layers[i][0].shape[0]} rows, {CONFIG_FILE} says "
                f"network.hidden[{i}] = {width}"
            )
    return LearnedExport(layers, config)


# --- the selector ---------------------------------------------------------------------------


class LearnedHorizon(HorizonSelector):
    """The horizon a trained export picks: ``h = argmax(logits) + 1``, the logits of its MLP
    over :func:`horizon_features` (the first of equal logits).

    Args:
        path: the export folder (``model.safetensors`` + ``config.json``, written by
            ``geoaac-gym train-horizon``), or the name of an export bundled with the package.
            The label shows the folder's name: ``learned[path=<name>]``.

    The latency (``inference_delay``, ``delay_mode``) and the episode limit come from the
    wrapper's context (:meth:`bind`), the control steps run so far from each decision's
    ``step``. Without a wrapper it assumes no latency, the export's ``max_episode_steps`` and
    the episode's first decision. Diagnostics: ``margin`` (the top logit minus the
    runner-up), ``step`` (t), and with geometry ``k50``.
    """

    name = "learned"
    kind = MethodKind.LEARNED

    def __init__(self, path: str) -> None:
        if isinstance(path, int) and not isinstance(path, bool):
            path = str(path)  # a folder named by digits, parsed from a selector name
        if not isinstance(path, (str, os.PathLike)) or not str(path).strip():
            raise ValueError(f"path must be an export folder, got {path!r}")
        self.path = str(path)
        self.export = load_export(path)
        #: A geometry-free export reads the chunk's actions only.
        self.required_fields = ("velocities",) if self.export.geometry else ()

    @classmethod
    def _label_options(cls, options: Mapping[str, Any]) -> dict[str, Any]:
        """The folder's name, not its path: ``learned[path=<name>]``."""
        shown = dict(options)
        if "path" in shown:
            shown["path"] = Path(str(shown["path"])).name
        return shown

    @property
    def trained_policy(self) -> str | None:
        """The policy whose chunks the rule was trained on, as its export records it
        (``None`` when it names none): run on another, the rule is a transfer.

        >>> LearnedHorizon("mt10").trained_policy
        'metaworld-mt10'
        """
        return self.export.trained_policy

    def bind(self, context: ExecutionContext) -> None:
        if context.chunk_size != self.export.chunk_size:
            raise ValueError(self._size_error(context.chunk_size))
        super().bind(context)

    def _size_error(self, horizon: int) -> str:
        return (
            f"{self.label} was trained for chunks of H = {self.export.chunk_size} actions "
            f"(chunk_size in {Path(self.path) / CONFIG_FILE}), got H = {horizon}"
        )

    def features(
        self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep | None = None
    ) -> np.ndarray:
        """The input of the decision at ``step`` (what the env's observation would be)."""
        if pred.horizon != self.export.chunk_size:
            raise ValueError(self._size_error(pred.horizon))
        context = self.context
        limit = self.export.max_episode_steps if context is None else context.max_episode_steps
        if limit is None:
            raise ValueError(
                f"{self.label} needs the episode limit for its time feature: use it in a "
                "ChunkedExecutionWrapper whose env has max_episode_steps (geoaac_gym.make does)"
            )
        return horizon_features(
            pred,
            layout,
            inference_delay=0 if context is None else context.inference_delay,
            delay_mode="hold" if context is None else context.delay_mode,
            step=0 if step is None else step.env_steps,
            max_steps=limit,
            geometry_features=self.export.geometry,
            scale=self.export.motion_scale,
        )

    def _select(self, pred: ChunkPrediction, layout: ActionLayout, step: DecisionStep) -> Decision:
        x = self.features(pred, layout, step)
        logits = self.export.logits(x)
        choice = int(np.argmax(logits))
        ranked = np.sort(logits)
        margin = float(ranked[-1] - ranked[-2]) if len(ranked) > 1 else 0.0
        diagnostics: dict[str, Any] = {"margin": margin, "step": step.env_steps}
        if self.export.geometry:
            diagnostics["k50"] = int(round(float(x[2 * pred.horizon + 1]) * pred.horizon))
        return Decision(choice + 1, diagnostics)

    def _repr_args(self) -> str:
        return f"path={self.path!r}"
