"""The two samplers of the reference flow policy: :class:`FastSampler` and the reference loop.

Both integrate T Euler steps ``x ← x + (1/T)·v(x, τ_t)`` at ``τ_t = t/T`` (the times the
geometry assumes by default), from noise (τ = 0) to data (τ = 1). :func:`reference_sample`
calls :meth:`~geoaac_gym.policies.flow_network.FlowActionHead.forward` T times, the readable
definition; :func:`fast_sample` runs a :class:`FastSampler`, which does once what the T steps
share. The two agree to float32 rounding, amplified by the flow. With a
:class:`~geoaac_gym.policies.flow_guidance.Guide` every step's velocity is the guided one.

**Batch invariance.** In the fast sampler every matrix product runs on fixed-size tiles, one
(H, K) tile of action tokens or one (1, K) conditioning row per generation, so a row of
``predict_batch`` is bit for bit ``predict`` of that observation with that generator, for any
batch size, on a given CPU and torch build (other CPUs round float32 differently).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import cast

import torch
from torch import nn

from geoaac_gym.policies.flow_guidance import Guide, guided_velocity
from geoaac_gym.policies.flow_network import AdaLNBlock, FlowActionHead, timestep_features

__all__ = ["FastSampler", "SampleResult", "fast_sample", "pad_rows", "reference_sample"]

#: sqrt(2/pi), of the tanh approximation of GELU.
_GELU_C = math.sqrt(2.0 / math.pi)

#: A (K, N) weight and its (N,) bias (or (H, N) for the action input's position bias).
_Tile = tuple[torch.Tensor, torch.Tensor]

#: What a sampler returns: the end points (R, H, D) and velocities (R, T, H, D) float64 in
#: normalised units, and the (R, H, H) attention at the asked step (or None).
SampleResult = tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]


def _tile_weight(layer: nn.Module) -> _Tile:
    """A linear layer's (K, N) weight and (N,) bias, detached, for batched products."""
    if not isinstance(layer, nn.Linear):
        raise TypeError(f"expected an nn.Linear layer, got {type(layer).__name__}")
    return layer.weight.detach().t().clone(
        memory_format=torch.contiguous_format
    ), layer.bias.detach().clone()


@dataclasses.dataclass(frozen=True)
class _CallTiles:
    """What the T steps of one :meth:`FastSampler.sample` call share: R and H; per step, the
    (R, 1, d) shift / scale / gate vectors of every block, then the final norm's; and each
    weight as one (K, N) tile view per generation."""

    rows: int
    horizon: int
    modulations: list[list[torch.Tensor]]
    blocks: list[tuple[_Tile, ...]]
    action_in: _Tile
    action_out: _Tile


class FastSampler:
    """The inference Euler loop of a :class:`FlowActionHead`, with what the T steps share done once.

    Precomputed from the weights: the time embedding at each flow time ``t/T``; the
    modulation layers of every block and of the final norm stacked into one (d, 6Ld + 2d)
    product, its scale biases shifted by 1 (``x·(1 + scale)`` becomes ``x·scale'``);
    ``1/sqrt(d_head)`` folded into the query weights and the GELU's ½ into the second
    feed-forward weights. Per call: the conditioning once, all T x (L + 1) modulations in one
    product, then the steps. Every product is a batched product over per-generation tiles
    (see the module docstring).

    The weights are copied when the sampler is built: rebuild it when a parameter or buffer
    changed in place (:meth:`is_current`), as
    :meth:`~geoaac_gym.policies.modeling_flow.FlowMatchingPolicy.predict_batch` does. Inputs
    and weights live on the model's device; the loop has no host synchronisation.

    Args:
        model: the velocity network whose weights the sampler copies.
    """

    def __init__(self, model: FlowActionHead) -> None:
        config = model.config
        d, steps, layers = config.d_model, config.denoising_steps, config.num_layers
        self.config = config
        self.heads, self.head_dim = config.num_heads, d // config.num_heads
        self.device = model.position.device
        self._model_id = id(model)
        model_blocks = cast("list[AdaLNBlock]", list(model.blocks))  # a ModuleList yields Modules
        with torch.no_grad():
            tau = torch.arange(steps, dtype=torch.float64) / steps
            self.time = model.time_mlp(timestep_features(tau, d).to(self.device))  # (T, d)
            self.obs_mean, self.obs_std = model.obs_mean.clone(), model.obs_std.clone()
            self.encoder = [_tile_weight(model.obs_encoder[0]), _tile_weight(model.obs_encoder[2])]
            self.task_embedding = (
                None
                if model.task_embedding is None
                else model.task_embedding.weight.detach().clone()
            )
            modulations = [block.modulation for block in model_blocks] + [model.final_modulation]
            weight = torch.cat([m.weight for m in modulations]).detach()
            bias = torch.cat([m.bias for m in modulations]).detach().clone()
            scales = [6 * i + 1 for i in range(layers)] + [6 * i + 4 for i in range(layers)]
            bias.view(-1, d)[[*scales, 6 * layers + 1]] += 1.0  # 1 + scale
            self.modulation = (weight.t().contiguous(), bias)
            self.blocks: list[tuple[_Tile, ...]] = []
            query_scale = 1.0 / math.sqrt(self.head_dim)
            for block in model_blocks:
                qkv_w, qkv_b = _tile_weight(block.qkv)
                qkv_w[:, :d] *= query_scale  # the first d outputs are the queries
                qkv_b[:d] *= query_scale
                ff2_w, ff2_b = _tile_weight(block.ff[2])
                self.blocks.append(
                    (
                        (qkv_w, qkv_b),
                        _tile_weight(block.proj),
                        _tile_weight(block.ff[0]),
                        (ff2_w * 0.5, ff2_b),  # GELU's ½
                    )
                )
            in_w, in_b = _tile_weight(model.action_in)
            self.action_in = (in_w, in_b + model.position.detach())  # (H, d) bias
            self.action_out = _tile_weight(model.action_out)
        # Rows of zeros pad a call to a multiple of row_multiple rows, so that every
        # element-wise operation over whole tensors (per generation: obs_hidden, T·d, H·d,
        # H·ff·d or H·D numbers) covers a multiple of 64 numbers: torch's vectorised loops
        # finish a remainder with scalar code, which rounds transcendentals (and fused
        # multiply-adds) differently, and which rows fell into it would depend on the batch.
        sizes = (
            config.obs_hidden,
            steps * d,
            config.chunk_size * d,
            config.chunk_size * config.ff_mult * d,
            config.chunk_size * config.action_dim,
        )
        self.row_multiple = math.lcm(*(64 // math.gcd(size, 64) for size in sizes))
        self._watched = [*model.parameters(), *model.buffers()]
        self._versions = self.versions()

    def versions(self) -> tuple[int, ...]:
        """The in-place versions of the model's parameters and buffers, which an optimiser
        step, ``load_state_dict`` or ``set_normalization`` advance."""
        return tuple(t._version for t in self._watched)

    def is_current(self, model: FlowActionHead) -> bool:
        """Whether this sampler still holds ``model``'s weights."""
        return self._model_id == id(model) and self._versions == self.versions()

    def condition(self, obs: torch.Tensor, task_ids: torch.Tensor | None) -> torch.Tensor:
        """The observation (+ task) conditioning (R, d) of (R, obs_dim) float32 observations."""
        rows = ((obs - self.obs_mean) / self.obs_std)[:, None]  # (R, 1, obs_dim): one-row tiles
        (w1, b1), (w2, b2) = self.encoder
        hidden = nn.functional.silu(torch.baddbmm(b1, rows, w1.expand(len(rows), *w1.shape)))
        cond = torch.baddbmm(b2, hidden, w2.expand(len(rows), *w2.shape))[:, 0]
        if self.task_embedding is not None:
            cond = cond + self.task_embedding[task_ids]
        return cond

    def sample(
        self,
        cond: torch.Tensor,
        noise: torch.Tensor,
        attention_step: int | None,
        guide: Guide | None = None,
    ) -> SampleResult:
        """Integrate R generations from ``noise`` (R, H, D) float64 (normalised units).

        Returns the end points (R, H, D) float64, the velocities (R, T, H, D) float64 (each
        evaluated in float32) and, when ``attention_step`` (0-indexed) is given, the (R, H, H)
        attention at that step, averaged over heads then layers. With a :class:`Guide` every
        step's velocity is the real-time-chunking guided one (:func:`guided_velocity`), and
        that is the velocity recorded.
        """
        steps = self.config.denoising_steps
        call = self._call_tiles(cond, noise)
        x = noise
        dt = 1.0 / steps
        velocities = []
        attention = None
        for t in range(steps):
            want = t == attention_step
            if guide is None:
                v, maps = self._velocity(call, x, t=t, want_attention=want, inplace=True)
            else:
                inplace = not guide.network_jacobian  # autograd needs the out-of-place GELU
                step = functools.partial(
                    self._velocity, call, t=t, want_attention=want, inplace=inplace
                )
                v, maps = guided_velocity(step, x, t / steps, guide)
            if maps is not None:
                attention = maps
            velocities.append(v)
            x = x.add(v, alpha=dt)
        return x, torch.stack(velocities, dim=1), attention

    def _call_tiles(self, cond: torch.Tensor, noise: torch.Tensor) -> _CallTiles:
        """The modulations of all T steps (one product) and the tile views, once per call."""
        config = self.config
        steps, d, layers = config.denoising_steps, config.d_model, config.num_layers
        rows, horizon, _ = noise.shape

        def tiles(weight: torch.Tensor) -> torch.Tensor:  # one (K, N) view per generation
            return weight.expand(rows, *weight.shape)

        act = nn.functional.silu(cond[:, None, :] + self.time[None])  # (R, T, d)
        mod_w, mod_b = self.modulation
        mods = torch.baddbmm(mod_b, act, tiles(mod_w))  # (R, T, (6L + 2)·d)
        per_step = [
            list(m.unbind(2)) for m in mods.view(rows, steps, 1, 6 * layers + 2, d).unbind(1)
        ]
        blocks = [tuple((tiles(w), b) for w, b in block) for block in self.blocks]
        in_w, in_b = self.action_in
        out_w, out_b = self.action_out
        return _CallTiles(
            rows, horizon, per_step, blocks, (tiles(in_w), in_b), (tiles(out_w), out_b)
        )

    def _velocity(
        self, call: _CallTiles, x: torch.Tensor, *, t: int, want_attention: bool, inplace: bool
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The velocity (R, H, D) float64 at ``x`` and step ``t``, evaluated in float32, and
        the attention averaged over heads then layers when ``want_attention``."""
        d, layers = self.config.d_model, self.config.num_layers
        rows, horizon = call.rows, call.horizon
        split = (rows, horizon, 3, self.heads, self.head_dim)
        m = call.modulations[t]
        in_w, in_b = call.action_in
        h = torch.baddbmm(in_b, x.float(), in_w)
        maps = []
        for i, ((qkv_w, qkv_b), (proj_w, proj_b), (ff1_w, ff1_b), (ff2_w, ff2_b)) in enumerate(
            call.blocks
        ):
            shift1, scale1, gate1, shift2, scale2, gate2 = m[6 * i : 6 * i + 6]
            a = torch.addcmul(shift1, nn.functional.layer_norm(h, (d,), eps=1e-6), scale1)
            qkv = torch.baddbmm(qkv_b, a, qkv_w)
            q, k, v = qkv.view(split).permute(2, 0, 3, 1, 4).unbind(0)  # (R, heads, H, d_h)
            weights = torch.softmax(q @ k.transpose(-2, -1), dim=-1)
            if want_attention:
                maps.append(weights.mean(dim=1))
            out = (weights @ v).transpose(1, 2).reshape(rows, horizon, d)
            h = torch.addcmul(h, gate1, torch.baddbmm(proj_b, out, proj_w))
            a = torch.addcmul(shift2, nn.functional.layer_norm(h, (d,), eps=1e-6), scale2)
            u = torch.baddbmm(ff1_b, a, ff1_w)
            # GELU(u) = ½u(1 + tanh(c(u + 0.044715u³))), written out (faster on CPU than
            # torch's fused GELU at these sizes); the ½ is in ff2_w
            g = torch.addcmul(u, u * u, u, value=0.044715)
            if inplace:  # the same values; autograd (guidance) needs the copies
                g = g.mul_(_GELU_C).tanh_().add_(1.0).mul_(u)
            else:
                g = (torch.tanh(g * _GELU_C) + 1.0) * u
            h = torch.addcmul(h, gate2, torch.baddbmm(ff2_b, g, ff2_w))
        shift, scale = m[6 * layers], m[6 * layers + 1]
        a = torch.addcmul(shift, nn.functional.layer_norm(h, (d,), eps=1e-6), scale)
        out_w, out_b = call.action_out
        return torch.baddbmm(out_b, a, out_w).double(), torch.stack(maps).mean(0) if maps else None


def pad_rows(tensor: torch.Tensor, multiple: int = 4) -> torch.Tensor:
    """Pad the leading axis with zero rows up to a multiple of ``multiple``.

    The reference sampler pads to 4, which on some CPUs (not all) keeps a row's rounding
    independent of its batch; the fast sampler pads to :attr:`FastSampler.row_multiple`.
    """
    extra = -tensor.shape[0] % multiple
    if not extra:
        return tensor
    return torch.cat([tensor, tensor.new_zeros((extra, *tensor.shape[1:]))])


def _padded_guide(guide: Guide, multiple: int, device: torch.device) -> Guide:
    """``guide`` zero-padded to a multiple of ``multiple`` rows, on ``device``."""
    return dataclasses.replace(
        guide,
        target=pad_rows(guide.target, multiple).to(device),
        weights=pad_rows(guide.weights, multiple).to(device),
    )


def fast_sample(
    sampler: FastSampler,
    obs: torch.Tensor,
    task_ids: torch.Tensor | None,
    noise: torch.Tensor,
    num_samples: int,
    attention_step: int | None,
    guide: Guide | None = None,
) -> SampleResult:
    """``sampler`` on its device for B observations (B, obs_dim) and their B·N noises
    (B·N, H, D); results on the CPU (one copy each), as :func:`reference_sample` returns them."""
    device, multiple = sampler.device, sampler.row_multiple
    batch, rows = len(obs), len(noise)
    ids = None if task_ids is None else pad_rows(task_ids, multiple).to(device)
    cond = sampler.condition(pad_rows(obs, multiple).to(device), ids)[:batch]
    cond = pad_rows(cond.repeat_interleave(num_samples, dim=0), multiple)
    x, trace, attention = sampler.sample(
        cond,
        pad_rows(noise, multiple).to(device),
        attention_step,
        None if guide is None else _padded_guide(guide, multiple, device),
    )
    attention = None if attention is None else attention[:rows].cpu()
    return x[:rows].cpu(), trace[:rows].cpu(), attention


def reference_sample(
    model: FlowActionHead,
    obs: torch.Tensor,
    task_ids: torch.Tensor | None,
    noise: torch.Tensor,
    num_samples: int,
    attention_step: int | None,
    guide: Guide | None = None,
) -> SampleResult:
    """T calls of :meth:`FlowActionHead.forward`, as :func:`fast_sample` returns them.

    Rows are zero-padded to a multiple of 4, which on some CPUs (not all) makes a row's
    rounding independent of its batch."""
    device = model.position.device
    batch, rows = len(obs), len(noise)
    ids = None if task_ids is None else pad_rows(task_ids).to(device)
    cond = model.condition(pad_rows(obs).to(device), ids)[:batch]
    cond = pad_rows(cond.repeat_interleave(num_samples, dim=0))
    # The integrator state is float64: the returned chunk is then exactly what the
    # recorded (float32-evaluated) velocities integrate to, to float64 rounding.
    x = pad_rows(noise).to(device)
    guide = None if guide is None else _padded_guide(guide, 4, device)
    steps = model.config.denoising_steps
    dt = 1.0 / steps
    velocities = []
    attention = None
    for t in range(steps):
        tau = torch.full((len(x),), t / steps, device=device)
        want = t == attention_step

        def velocity(
            z: torch.Tensor, tau: torch.Tensor = tau, want: bool = want
        ) -> tuple[torch.Tensor, torch.Tensor | None]:
            v, weights = model(z.float(), tau, cond, want_attention=want)
            return v.double(), weights

        if guide is None:
            v, weights = velocity(x)
        else:
            v, weights = guided_velocity(velocity, x, t / steps, guide)
        if weights is not None:  # the attention asked for (step ``attention_step``)
            attention = weights[:rows].cpu()
        velocities.append(v[:rows])
        x = x + dt * v
    return x[:rows].cpu(), torch.stack(velocities, dim=1).cpu(), attention
