"""The velocity network of the reference flow policy, :class:`FlowActionHead`.

A small DiT-style transformer over the H action tokens. The observation (an MLP), the task
(a learned embedding) and the flow time (sinusoidal features and an MLP) are summed into one
conditioning vector that modulates every block through adaptive LayerNorm (adaLN-Zero,
Peebles & Xie 2023). The action tokens attend only to each other, so the recorded H×H
self-attention is a full post-softmax map: its rows sum to 1.

Flow matching (rectified flow) in the GR00T convention: τ = 0 is noise, τ = 1 is data,
``x_τ = (1 − τ)·x_0 + τ·a`` and the network regresses the velocity ``a − x_0``
(:meth:`FlowActionHead.loss`). Sampling is in :mod:`geoaac_gym.policies.flow_sampling`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from geoaac_gym.policies.configuration_flow import FlowPolicyConfig

__all__ = ["AdaLNBlock", "FlowActionHead", "timestep_features"]

_NORM_BUFFERS = ("obs_mean", "obs_std", "action_mean", "action_std")


def timestep_features(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features (B, dim) of flow times τ ∈ [0, 1] (B,), scaled by 1000 as in DiT."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    angles = 1000.0 * tau.float()[:, None] * freqs[None, :]
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


class AdaLNBlock(nn.Module):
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

    obs_mean: torch.Tensor
    obs_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor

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
            AdaLNBlock(d, config.num_heads, config.ff_mult) for _ in range(config.num_layers)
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
