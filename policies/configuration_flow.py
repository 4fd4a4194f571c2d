"""Configuration of the reference flow-matching chunk policy (LeRobot's configuration split).

A :class:`FlowPolicyConfig` says everything needed to rebuild the network: it is stored as the
``config`` of a checkpoint's ``config.json`` and checked on load.

>>> cfg = FlowPolicyConfig(obs_dim=39, action_dim=4, tasks=("metaworld/reach-v3",))
>>> cfg.chunk_size, cfg.denoising_steps, cfg.d_model
(16, 8, 128)
>>> FlowPolicyConfig.from_dict(cfg.to_dict()) == cfg
True
>>> FlowPolicyConfig(obs_dim=39, action_dim=4, num_heads=3)
Traceback (most recent call last):
...
ValueError: d_model (128) must be divisible by num_heads (3)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from geoaac_gym.utils.validation import check_int, check_known_keys

__all__ = ["TIME_SAMPLING", "FlowPolicyConfig"]

#: How training draws the flow time τ (GR00T convention: 0 = noise, 1 = data).
#: ``"beta"``: GR00T N1.5's schedule τ = (0.999 − u) / 0.999 with u ~ Beta(1.5, 1), which puts
#: more weight on the noisy end; ``"uniform"``: τ ~ U(0, 1).
TIME_SAMPLING = ("beta", "uniform")


@dataclasses.dataclass(frozen=True)
class FlowPolicyConfig:
    """Shape and hyper-parameters of :class:`~geoaac_gym.policies.FlowMatchingPolicy`.

    Attributes:
        obs_dim: size of the (flat) observation vector.
        action_dim: D, size of one action.
        chunk_size: H, actions per chunk (default 16, as the paper).
        denoising_steps: T, Euler steps per generation (default 8, as the paper).
        tasks: task names the policy is conditioned on (a learned embedding each); empty for a
            single-task policy, which then takes no ``task`` argument.
        d_model: width of the action transformer.
        num_layers: transformer blocks.
        num_heads: attention heads per block.
        ff_mult: width of the feed-forward layer, in multiples of ``d_model``.
        obs_hidden: width of the observation encoder's hidden layer.
        time_sampling: how training draws τ: one of :data:`TIME_SAMPLING`.
        pad_obs: observations shorter than ``obs_dim`` are zero-padded at the end
            (:func:`~geoaac_gym.policies.processing_flow.pad_observations`), for a policy over
            tasks of different observation sizes; ``False``: they must be ``obs_dim`` long.
    """

    obs_dim: int
    action_dim: int
    chunk_size: int = 16
    denoising_steps: int = 8
    tasks: tuple[str, ...] = ()
    d_model: int = 128
    num_layers: int = 4
    num_heads: int = 4
    ff_mult: int = 2
    obs_hidden: int = 256
    time_sampling: str = "beta"
    pad_obs: bool = False

    def __post_init__(self) -> None:
        for name in (
            "obs_dim",
            "action_dim",
            "chunk_size",
            "denoising_steps",
            "d_model",
            "num_layers",
            "num_heads",
            "ff_mult",
            "obs_hidden",
        ):
            object.__setattr__(self, name, check_int(getattr(self, name), name, 1))
        if self.d_model % self.num_heads:
            raise ValueError(
                f"d_model ({self.d_model}) must be divisible by num_heads ({self.num_heads})"
            )
        if isinstance(self.tasks, str):
            raise ValueError(
                f"tasks must be a sequence of task names, got the string {self.tasks!r}"
            )
        tasks = tuple(self.tasks)
        if not all(isinstance(t, str) and t for t in tasks):
            raise ValueError(f"tasks must be non-empty strings, got {list(tasks)!r}")
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"tasks has repeated names: {list(tasks)!r}")
        object.__setattr__(self, "tasks", tasks)
        if self.time_sampling not in TIME_SAMPLING:
            raise ValueError(
                f"time_sampling must be one of {list(TIME_SAMPLING)}, got {self.time_sampling!r}"
            )
        if not isinstance(self.pad_obs, bool):
            raise ValueError(f"pad_obs must be a bool, got {self.pad_obs!r}")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict (``tasks`` as a list)."""
        out = dataclasses.asdict(self)
        out["tasks"] = list(self.tasks)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FlowPolicyConfig:
        """The config of a ``to_dict`` result; unknown or missing keys are an error."""
        check_known_keys(data, "FlowPolicyConfig", (f.name for f in dataclasses.fields(cls)))
        required = {"obs_dim", "action_dim"} - set(data)
        if required:
            raise ValueError(f"FlowPolicyConfig needs {sorted(required)}")
        values = dict(data)
        if "tasks" in values:
            values["tasks"] = tuple(values["tasks"])
        return cls(**values)
