"""The reference flow-matching chunk policy (LeRobot's modeling split).

Network (:class:`FlowActionHead`): a small DiT-style transformer over the H action tokens.
The observation (an MLP), the task (a learned embedding) and the flow time (sinusoidal
features and an MLP) are summed into one conditioning vector that modulates every block
through adaptive LayerNorm (adaLN-Zero, Peebles & Xie 2023). The action tokens attend only to
each other, so the recorded H×H self-attention is a full post-softmax map: its rows sum to 1.

Flow matching (rectified flow) in the GR00T convention: τ = 0 is noise, τ = 1 is data,
``x_τ = (1 − τ)·x_0 + τ·a`` and the network regresses the velocity ``a − x_0``.
Sampling integrates T Euler steps ``x ← x + (1/T)·v(x, τ_t)`` with ``τ_t = t/T``
(the times the geometry assumes by default).

:class:`FlowMatchingPolicy` is the user-facing object: ``predict(obs)`` returns a
:class:`~geoaac_gym.ChunkPrediction` with the chunk, the velocity at every step, the flow
times and the starting noise (all in action units), and on request N stochastic samples (MS)
and the attention (SA). Noise comes from NumPy generators, so a prediction is a pure function
of the observation, the weights and the generator's seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from geoaac_gym.policies.configuration_flow import FlowPolicyConfig
from geoaac_gym.policies.processing_flow import pad_observations
from geoaac_gym.tasks import split_name
from geoaac_gym.types import ChunkBatch, ChunkPrediction
from geoaac_gym.utils.validation import check_int

__all__ = ["DEFAULT_ATTENTION_STEP", "FlowActionHead", "FlowMatchingPolicy"]

#: The denoising step (1-indexed) whose attention is recorded by default: SA's default.
DEFAULT_ATTENTION_STEP = 3

_NORM_BUFFERS = ("obs_mean", "obs_std", "action_mean", "action_std")


def timestep_features(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features (B, dim) of flow times τ ∈ [0, 1] (B,), scaled by 1000 as in DiT."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    angles = 1000.0 * tau.float()[:, None] * freqs[None, :]
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


class _Block(nn.Module):
    """One adaLN-Zero transformer block over the action tokens."""

    def __init__(self, d_model: int, num_heads: int, ff_mult: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.norm2 = nn.LayerNorm(d_model, elementwise_affine=False, eps=1e-6)
        self.ff = nn.Sequential(
            nn.Linear(d_model, ff_mult * d_model),
            nn.GELU(approximate="tanh"),
            nn.Linear(ff_mult * d_model, d_model),
        )
        self.modulation = nn.Linear(d_model, 6 * d_model)
        nn.init.zeros_(self.modulation.weight)  # adaLN-Zero: every block starts as identity
        nn.init.zeros_(self.modulation.bias)

    def forward(
        self, x: torch.Tensor, cond: torch.Tensor, want_attention: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        batch, tokens, width = x.shape
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(cond).chunk(6, dim=-1)
        h = _modulate(self.norm1(x), shift1, scale1)
        qkv = self.qkv(h).reshape(batch, tokens, 3, self.num_heads, width // self.num_heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)  # each (B, heads, H, d_head)
        # Explicit softmax (not scaled_dot_product_attention) so the weights can be recorded.
        weights = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1]), dim=-1)
        out = (weights @ v).transpose(1, 2).reshape(batch, tokens, width)
        x = x + gate1[:, None, :] * self.proj(out)
        x = x + gate2[:, None, :] * self.ff(_modulate(self.norm2(x), shift2, scale2))
        return x, (weights.mean(dim=1) if want_attention else None)


class FlowActionHead(nn.Module):
    """The velocity network ``v(x_τ, τ | obs, task)`` on normalised actions, (B, H, D) → (B, H, D).

    The normalisation statistics are buffers (``obs_mean``, ``obs_std``, ``action_mean``,
    ``action_std``), so they are saved and loaded with the weights.
    """

    def __init__(self, config: FlowPolicyConfig) -> None:
        super().__init__()
        self.config = config
        d = config.d_model
        self.obs_encoder = nn.Sequential(
            nn.Linear(config.obs_dim, config.obs_hidden),
            nn.SiLU(),
            nn.Linear(config.obs_hidden, d),
        )
        self.task_embedding = nn.Embedding(len(config.tasks), d) if config.tasks else None
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.action_in = nn.Linear(config.action_dim, d)
        self.position = nn.Parameter(torch.randn(config.chunk_size, d) * 0.02)
        self.blocks = nn.ModuleList(
            _Block(d, config.num_heads, config.ff_mult) for _ in range(config.num_layers)
        )
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_modulation = nn.Linear(d, 2 * d)
        self.action_out = nn.Linear(d, config.action_dim)
        for layer in (self.final_modulation, self.action_out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        self.register_buffer("obs_mean", torch.zeros(config.obs_dim))
        self.register_buffer("obs_std", torch.ones(config.obs_dim))
        self.register_buffer("action_mean", torch.zeros(config.action_dim))
        self.register_buffer("action_std", torch.ones(config.action_dim))

    def set_normalization(self, stats: dict[str, np.ndarray]) -> None:
        """Copy fitted statistics (:func:`~geoaac_gym.policies.processing_flow.fit_normalization`)."""
        for name in _NORM_BUFFERS:
            buffer = getattr(self, name)
            value = torch.as_tensor(np.asarray(stats[name]), dtype=buffer.dtype)
            if value.shape != buffer.shape:
                raise ValueError(
                    f"normalisation {name} must have shape {tuple(buffer.shape)}, "
                    f"got {tuple(value.shape)}"
                )
            buffer.copy_(value)

    def condition(self, obs: torch.Tensor, task_ids: torch.Tensor | None) -> torch.Tensor:
        """The observation (+ task) part of the conditioning, (B, d_model); obs unnormalised."""
        cond = self.obs_encoder((obs - self.obs_mean) / self.obs_std)
        if self.task_embedding is not None:
            cond = cond + self.task_embedding(task_ids)
        return cond

    def forward(
        self,
        x: torch.Tensor,
        tau: torch.Tensor,
        cond: torch.Tensor,
        want_attention: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Velocity (B, H, D) at normalised actions ``x`` and times ``tau`` (B,).

        Returns ``(velocity, attention)``: the (B, H, H) action self-attention averaged over
        heads, then over layers, when ``want_attention``, else ``None``.
        """
        c = cond + self.time_mlp(timestep_features(tau, self.config.d_model))
        c_act = nn.functional.silu(c)
        h = self.action_in(x) + self.position
        maps = []
        for block in self.blocks:
            h, weights = block(h, c_act, want_attention)
            if weights is not None:
                maps.append(weights)
        shift, scale = self.final_modulation(c_act).chunk(2, dim=-1)
        velocity = self.action_out(_modulate(self.final_norm(h), shift, scale))
        attention = torch.stack(maps).mean(dim=0) if want_attention else None
        return velocity, attention

    def sample_times(self, batch: int, generator: torch.Generator) -> torch.Tensor:
        """Training flow times (batch,), per ``config.time_sampling`` (GR00T convention)."""
        if self.config.time_sampling == "uniform":
            return torch.rand(batch, generator=generator)
        # GR00T N1.5: τ = (s − u) / s, u ~ Beta(1.5, 1), s = 0.999. Beta(1.5, 1) is the
        # distribution of U^(1/1.5) for U ~ U(0, 1) (inverse CDF), which a generator can drive.
        u = torch.rand(batch, generator=generator) ** (1.0 / 1.5)
        return ((0.999 - u) / 0.999).clamp(min=0.0)  # u near 1 would give τ down to -0.001

    def loss(
        self,
        obs: torch.Tensor,
        task_ids: torch.Tensor | None,
        actions: torch.Tensor,
        valid: torch.Tensor,
        generator: torch.Generator,
    ) -> torch.Tensor:
        """Rectified-flow loss: mean squared error of the velocity over the valid actions.

        ``actions`` (B, H, D) in env units; ``valid`` (B, H) marks the real (not padded) ones.
        """
        target_actions = (actions - self.action_mean) / self.action_std
        noise = torch.randn(target_actions.shape, generator=generator)
        tau = self.sample_times(actions.shape[0], generator)
        x_tau = (1 - tau)[:, None, None] * noise + tau[:, None, None] * target_actions
        velocity, _ = self(x_tau, tau, self.condition(obs, task_ids))
        error = ((velocity - (target_actions - noise)) ** 2).mean(dim=-1)
        return (error * valid).sum() / valid.sum().clamp(min=1)


def _as_generator(rng: Any, name: str) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(int(rng))
    raise ValueError(f"{name} must be a numpy.random.Generator or a seed >= 0, got {rng!r}")


class FlowMatchingPolicy:
    """A flow-matching chunk policy: observation in, :class:`~geoaac_gym.ChunkPrediction` out.

    Args:
        model: the velocity network (weights and normalisation statistics).
        task: for a multi-task model, the task used when ``predict`` gets none (any name of
            ``config.tasks``; an ``@perturbation`` suffix is ignored). Settable later.
        seed: seeds the policy's own noise generator (used when ``predict`` gets no ``rng``).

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

    def __init__(self, model: FlowActionHead, *, task: str | None = None, seed: int = 0) -> None:
        self.model = model.eval()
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

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode; with ``seed``, reseed the policy's noise generator."""
        if seed is not None:
            self._rng = _as_generator(seed, "seed")

    def predict(
        self,
        obs: Any,
        *,
        task: str | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = DEFAULT_ATTENTION_STEP,
        rng: np.random.Generator | int | None = None,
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
        """
        obs_array = self._obs(obs, batched=False)
        if rng is not None:
            rng = _as_generator(rng, "rng")
        batch = self.predict_batch(
            obs_array[None],
            tasks=None if task is None else [task],
            num_samples=num_samples,
            record_attention=record_attention,
            attention_step=attention_step,
            rngs=None if rng is None else [rng],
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
    ) -> ChunkBatch:
        """B generations, one per row of ``obs`` (B, obs_dim), in one forward pass per step.

        Row b's noise comes from ``rngs[b]`` exactly as ``predict(obs[b], rng=rngs[b])``
        would draw it, so a batched call gives the one-by-one results (up to float rounding
        of batched matrix products). ``tasks``: one name for all rows, or one per row.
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
        if rngs is None:
            generators = [self._rng] * batch
        else:
            if isinstance(rngs, (np.random.Generator, int)) or len(rngs) != batch:
                raise ValueError(
                    f"rngs must be a sequence of {batch} generators (one per observation), got {rngs!r}"
                )
            generators = [_as_generator(g, f"rngs[{i}]") for i, g in enumerate(rngs)]
        horizon, dim = self.config.chunk_size, self.config.action_dim
        noise = np.stack([g.standard_normal((n, horizon, dim)) for g in generators])  # (B, N, H, D)

        model = self.model
        obs_t = _pad_rows(torch.as_tensor(obs_array, dtype=torch.float32))
        ids = None if task_ids is None else _pad_rows(task_ids)
        cond = model.condition(obs_t, ids)[:batch].repeat_interleave(n, dim=0)  # (B·N, d)
        cond = _pad_rows(cond)
        rows = cond.shape[0]
        # The integrator state is float64: the returned chunk is then exactly what the
        # recorded (float32-evaluated) velocities integrate to, to float64 rounding.
        x = _pad_rows(torch.as_tensor(noise.reshape(batch * n, horizon, dim), dtype=torch.float64))
        steps = self.config.denoising_steps
        dt = 1.0 / steps
        velocities = []
        attention = None
        for t in range(steps):
            tau = torch.full((rows,), t / steps)
            want = record_attention and t == step_index - 1
            v, weights = model(x.float(), tau, cond, want_attention=want)
            if want:
                attention = weights
            v = v.double()
            velocities.append(v)
            x = x + dt * v
        x = x[: batch * n]
        velocities = [v[: batch * n] for v in velocities]
        attention = None if attention is None else attention[: batch * n]
        std = model.action_std.double()
        mean = model.action_mean.double()
        chunks = (mean + std * x).reshape(batch, n, horizon, dim).numpy()
        trace = (torch.stack(velocities, dim=1) * std).reshape(batch, n, steps, horizon, dim)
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


def _pad_rows(tensor: torch.Tensor) -> torch.Tensor:
    """Pad the leading axis with zero rows up to a multiple of 4.

    CPU matrix products of fewer than 12 rows take kernels (matrix-vector and small-M paths)
    whose rounding differs from the batched ones unless the row count is a multiple of 4;
    padding makes a row's result independent of the batch it is in, so a batched prediction
    equals the one-by-one predictions bit for bit (tested).
    """
    extra = -tensor.shape[0] % 4
    if not extra:
        return tensor
    return torch.cat([tensor, tensor.new_zeros((extra, *tensor.shape[1:]))])


def _as_list(tasks: Any, batch: int) -> list[Any]:
    if tasks is None or isinstance(tasks, str):
        return [tasks] * batch
    return list(tasks)
