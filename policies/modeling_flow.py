"""The reference flow-matching chunk policy, :class:`FlowMatchingPolicy` (LeRobot's modeling split).

``predict(obs)`` returns a :class:`~geoaac_gym.ChunkPrediction` with the chunk, the velocity at
every step, the flow times and the starting noise (all in action units), and on request N
stochastic samples (MS) and the attention (SA). Noise comes from NumPy generators, so a
prediction is a pure function of the observation, the weights and the generator's seed. The
network is in :mod:`geoaac_gym.policies.flow_network`, the samplers in
:mod:`geoaac_gym.policies.flow_sampling`, real-time chunking's guidance in
:mod:`geoaac_gym.policies.flow_guidance`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from geoaac_gym.guidance import RTCOptions
from geoaac_gym.policies.configuration_flow import FlowPolicyConfig
from geoaac_gym.policies.devices import resolve_device
from geoaac_gym.policies.flow_guidance import prefix_guide
from geoaac_gym.policies.flow_network import FlowActionHead
from geoaac_gym.policies.flow_sampling import FastSampler, fast_sample, reference_sample
from geoaac_gym.policies.processing_flow import pad_observations
from geoaac_gym.seeding import as_generator, row_generators
from geoaac_gym.tasks import split_name
from geoaac_gym.types import ActionPrefix, ChunkBatch, ChunkPrediction
from geoaac_gym.utils.validation import check_int

__all__ = [
    "DEFAULT_ATTENTION_STEP",
    "SAMPLERS",
    "FastSampler",
    "FlowActionHead",
    "FlowMatchingPolicy",
]

#: The denoising step (1-indexed) whose attention is recorded by default: SA's default.
DEFAULT_ATTENTION_STEP = 3

#: How :meth:`FlowMatchingPolicy.predict_batch` integrates the flow: :class:`FastSampler`, or
#: :meth:`FlowActionHead.forward` step by step (the readable definition; the tests' oracle).
SAMPLERS = ("fast", "reference")


class FlowMatchingPolicy:
    """A flow-matching chunk policy: observation in, :class:`~geoaac_gym.ChunkPrediction` out.

    Args:
        model: the velocity network (weights and normalisation statistics).
        task: for a multi-task model, the task used when ``predict`` gets none (any name of
            ``config.tasks``; an ``@perturbation`` suffix is ignored). Settable later.
        seed: seeds the policy's own noise generator (used when ``predict`` gets no ``rng``).
        sampler: how to integrate the flow, one of :data:`SAMPLERS`: ``"fast"`` (default,
            :class:`FastSampler`) or ``"reference"`` (:meth:`FlowActionHead.forward` T times).
            Settable later.
        device: where the network runs (``"cpu"``, ``"cuda"``, ``"cuda:1"``; default: where
            ``model`` is). Observations and noise go there, predictions come back as NumPy
            arrays on the CPU; the noise is drawn on the CPU, so a seed gives the same noise
            on every device.
        rtc: the options of guided generation (real-time chunking) for predictions that get a
            ``prefix`` (default :class:`~geoaac_gym.guidance.RTCOptions`: the paper's β = 5
            and exponential mask). Settable later.

    Example:
        >>> import numpy as np
        >>> from geoaac_gym.policies import FlowMatchingPolicy, FlowPolicyConfig
        >>> policy = FlowMatchingPolicy.init(FlowPolicyConfig(obs_dim=3, action_dim=2, d_model=32))
        >>> pred = policy.predict(np.zeros(3), num_samples=4, record_attention=True, rng=0)
        >>> pred.actions.shape, pred.velocities.shape, pred.samples.shape, pred.attention.shape
        ((16, 2), (8, 16, 2), (4, 16, 2), (16, 16))
        >>> pred.times.tolist()
        [0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875]
    """

    def __init__(
        self,
        model: FlowActionHead,
        *,
        task: str | None = None,
        seed: int = 0,
        sampler: str = "fast",
        device: str | torch.device | None = None,
        rtc: RTCOptions | None = None,
    ) -> None:
        self.rtc = RTCOptions() if rtc is None else rtc
        if device is not None:
            model = model.to(resolve_device(device))
        self.model = model.eval()
        self.sampler = sampler
        self._fast: FastSampler | None = None
        self.config = model.config
        if task is None and len(self.config.tasks) == 1:
            task = self.config.tasks[0]  # a single-task model needs no task argument
        self.task = task
        self.metadata: dict[str, Any] = {}
        self.reset(seed)

    @classmethod
    def init(cls, config: FlowPolicyConfig, *, seed: int = 0, **kwargs: Any) -> FlowMatchingPolicy:
        """A policy with freshly initialised weights (``torch.manual_seed(seed)`` first)."""
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            model = FlowActionHead(config)
        return cls(model, seed=seed, **kwargs)

    # --- the policy protocol ------------------------------------------------------------------

    @property
    def chunk_size(self) -> int:
        return self.config.chunk_size

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    @property
    def tasks(self) -> tuple[str, ...]:
        return self.config.tasks

    @property
    def denoising_steps(self) -> int:
        return self.config.denoising_steps

    @property
    def task(self) -> str | None:
        return self._task

    @task.setter
    def task(self, name: str | None) -> None:
        self._task = None if name is None else self._task_name(name, "task")

    @property
    def sampler(self) -> str:
        """The sampler ``predict`` / ``predict_batch`` use: one of :data:`SAMPLERS`."""
        return self._sampler

    @sampler.setter
    def sampler(self, name: str) -> None:
        if name not in SAMPLERS:
            raise ValueError(f"sampler must be one of {list(SAMPLERS)}, got {name!r}")
        self._sampler = name

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode; with ``seed``, reseed the policy's noise generator."""
        if seed is not None:
            self._rng = as_generator(seed, "seed")

    def predict(
        self,
        obs: Any,
        *,
        task: str | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = DEFAULT_ATTENTION_STEP,
        rng: np.random.Generator | int | None = None,
        prefix: ActionPrefix | None = None,
    ) -> ChunkPrediction:
        """One generation for one observation (obs_dim,) (or shorter, with ``config.pad_obs``).

        Args:
            obs: the observation (NumPy or torch, any float dtype).
            task: the task name, for a multi-task model (default: ``self.task``).
            num_samples: N; with N > 1 the N chunks are integrated in one batched pass and
                returned as ``samples`` (N, H, D); the chunk, trace and noise are sample 0's.
            record_attention: also return the (H, H) action self-attention at
                ``attention_step`` (1-indexed, clipped to T), as SA needs.
            rng: the noise generator (or a seed); default the policy's own.
            prefix: what the previous chunk still runs (real-time chunking): the generation
                is guided towards it with :attr:`rtc`, and the recorded velocities are the
                guided ones (they still integrate to the chunk). ``None``: plain sampling.
        """
        obs_array = self._obs(obs, batched=False)
        if rng is not None:
            rng = as_generator(rng, "rng")
        batch = self.predict_batch(
            obs_array[None],
            tasks=None if task is None else [task],
            num_samples=num_samples,
            record_attention=record_attention,
            attention_step=attention_step,
            rngs=None if rng is None else [rng],
            prefixes=None if prefix is None else [prefix],
        )
        return batch[0]

    @torch.no_grad()
    def predict_batch(
        self,
        obs: Any,
        *,
        tasks: str | Sequence[str | None] | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = DEFAULT_ATTENTION_STEP,
        rngs: Sequence[np.random.Generator | int] | None = None,
        prefixes: Sequence[ActionPrefix | None] | None = None,
    ) -> ChunkBatch:
        """B generations, one per row of ``obs`` (B, obs_dim), in one forward pass per step.

        Row b's noise comes from ``rngs[b]`` exactly as ``predict(obs[b], rng=rngs[b])``
        would draw it, so a batched call gives the one-by-one results: bit for bit with the
        ``"fast"`` sampler, up to float rounding with ``"reference"``. ``tasks``: one name for
        all rows, or one per row.
        ``prefixes``: one :class:`~geoaac_gym.ActionPrefix` (or ``None``: unguided) per row,
        as ``predict(prefix=...)``; a row's guidance does not touch the others.
        """
        obs_array = self._obs(obs, batched=True)
        batch = obs_array.shape[0]
        n = check_int(num_samples, "num_samples", 1)
        if not isinstance(record_attention, bool):
            raise ValueError(f"record_attention must be a bool, got {record_attention!r}")
        step_index = min(
            check_int(attention_step, "attention_step", 1), self.config.denoising_steps
        )
        task_ids = self._task_ids(tasks, batch)
        generators = row_generators(rngs, batch, self._rng)
        horizon, dim = self.config.chunk_size, self.config.action_dim
        noise = np.stack([g.standard_normal((n, horizon, dim)) for g in generators])  # (B, N, H, D)
        obs_t = torch.as_tensor(obs_array, dtype=torch.float32)
        noise_t = torch.as_tensor(noise.reshape(batch * n, horizon, dim))
        attention_index = step_index - 1 if record_attention else None
        model = self.model
        std = model.action_std.detach().cpu().double()
        mean = model.action_mean.detach().cpu().double()
        guide = prefix_guide(
            prefixes,
            batch=batch,
            horizon=horizon,
            dim=dim,
            mean=mean.numpy(),
            std=std.numpy(),
            rtc=self.rtc,
        )
        guide = None if guide is None else guide.repeat(n)
        if self.sampler == "fast":
            x, trace, attention = fast_sample(
                self._fast_sampler(), obs_t, task_ids, noise_t, n, attention_index, guide
            )
        else:
            x, trace, attention = reference_sample(
                model, obs_t, task_ids, noise_t, n, attention_index, guide
            )
        steps = self.config.denoising_steps
        chunks = (mean + std * x).reshape(batch, n, horizon, dim).numpy()
        trace = (trace * std).reshape(batch, n, steps, horizon, dim)
        start = (mean + std * torch.as_tensor(noise)).numpy()
        fields: dict[str, Any] = {
            "actions": chunks[:, 0],
            "velocities": trace[:, 0].numpy(),
            "times": np.arange(steps, dtype=np.float64) / steps,
            "noise": start[:, 0],
        }
        if n > 1:
            fields["samples"] = chunks
        if attention is not None:
            fields["attention"] = (
                attention.reshape(batch, n, horizon, horizon)[:, 0].double().numpy()
            )
        return ChunkBatch(**fields)

    def _fast_sampler(self) -> FastSampler:
        """The :class:`FastSampler` of the model's current weights."""
        sampler = self._fast
        if sampler is None or not sampler.is_current(self.model):
            sampler = self._fast = FastSampler(self.model)  # the weights changed (or first use)
        return sampler

    # --- argument checks ----------------------------------------------------------------------

    def _obs(self, obs: Any, batched: bool) -> np.ndarray:
        if hasattr(obs, "detach") and hasattr(obs, "cpu"):
            obs = obs.detach().cpu().double().numpy()
        try:
            array = np.asarray(obs, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"obs must be a numeric array, got {type(obs).__name__}") from exc
        expected = ("B", self.config.obs_dim) if batched else (self.config.obs_dim,)
        if self.config.pad_obs and array.ndim == len(expected):
            array = pad_observations(array, self.config.obs_dim)  # as in training
        if (
            array.ndim != len(expected)
            or array.shape[-1] != self.config.obs_dim
            or 0 in array.shape
        ):
            shown = ", ".join(map(str, expected)) + ("" if batched else ",")
            raise ValueError(
                f"obs must have shape ({shown}), got {array.shape}{self._env_hint(array, len(expected))}"
            )
        if not np.isfinite(array).all():
            raise ValueError(
                f"obs must be finite, got non-finite entries at {np.argwhere(~np.isfinite(array))[0].tolist()}"
            )
        return array

    def _env_hint(self, array: np.ndarray, ndim: int) -> str:
        """Where an observation of the wrong size likely came from: another env than the
        policy's (only for an array of the right rank)."""
        if array.ndim != ndim or 0 in array.shape:
            return ""
        tasks = list(self.config.tasks)
        trained = (
            f"its tasks are {', '.join(tasks[:3])}{', ...' if len(tasks) > 3 else ''}"
            if tasks
            else "it is single-task"
        )
        return (
            f": {array.shape[-1]} numbers per observation, where this policy takes "
            f"{self.config.obs_dim} ({trained}); is the env one it was trained on? "
            "(geoaac_gym.policies.available() lists the bundled policies, e.g. fetch for Fetch)"
        )

    def _task_name(self, name: Any, label: str) -> str:
        if not self.config.tasks:
            raise ValueError(f"this policy is single-task: it takes no {label}, got {name!r}")
        if not isinstance(name, str):
            raise ValueError(f"{label} must be a task name, got {name!r}")
        base, _ = split_name(name)  # perturbations change the env, not the task
        if base not in self.config.tasks:
            raise ValueError(
                f"{label} {name!r} is not one of this policy's tasks: {', '.join(self.config.tasks)}"
            )
        return base

    def _task_ids(self, tasks: Any, batch: int) -> torch.Tensor | None:
        if not self.config.tasks:
            if tasks is not None and any(t is not None for t in _as_list(tasks, batch)):
                raise ValueError(f"this policy is single-task: it takes no tasks, got {tasks!r}")
            return None
        names = _as_list(tasks, batch)
        if len(names) != batch:
            raise ValueError(
                f"tasks must be one name or {batch} names (one per observation), got {len(names)}"
            )
        ids = []
        for i, name in enumerate(names):
            if name is None:
                if self._task is None:
                    raise ValueError(
                        "this policy is multi-task; pass task=... (or set policy.task) with one of: "
                        + ", ".join(self.config.tasks)
                    )
                name = self._task
            ids.append(self.config.tasks.index(self._task_name(name, f"tasks[{i}]")))
        return torch.as_tensor(ids, dtype=torch.long)


def _as_list(tasks: Any, batch: int) -> list[Any]:
    if tasks is None or isinstance(tasks, str):
        return [tasks] * batch
    return list(tasks)
