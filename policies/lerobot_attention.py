"""The action self-attention of a LeRobot flow policy's action expert, for SA.

:func:`record_action_attention` records, while its ``with`` block is active, what the SA
selector (:class:`geoaac_gym.selectors.SelfAttention`) reads: at one denoising step, the
post-softmax attention of the action expert's action queries over the action keys (the H×H
action block), averaged over heads, then over the expert layers that have action keys.
Supported (LeRobot 0.6.1): SmolVLA (``use_cache=True``, its default), π0 and π0.5.

The block is not renormalised: the action queries also attend to the prefix (images,
language, state), so each row sums to the share of its probability on action keys (< 1);
SA's ``Pointer`` row-normalises it. SmolVLA's action tokens attend causally, so its map is
lower-triangular. The recorders are excluded from ``torch.compile`` tracing: a compiled
sampler runs the recording step eagerly and recompiles on its first call inside the block
and again after it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SUPPORTED_POLICIES", "AttentionRecord", "record_action_attention"]

#: The LeRobot policy types (``policy.name``) whose action attention can be recorded.
SUPPORTED_POLICIES = ("smolvla", "pi0", "pi05")


@dataclass
class AttentionRecord:
    """The action self-attention recorded by :func:`record_action_attention`.

    Attributes:
        step: the recorded denoising step, 1-indexed (the requested one clipped to T).
        num_steps: T, the policy's configured number of denoising steps.
        generations: one (B, H, H) float64 map per generation (a ``sample_actions`` call
            over a batch of B), in call order.
        layer_maps: for each generation, the (L, B, H, H) per-layer maps (heads averaged)
            whose mean over L is the generation's map.
    """

    step: int
    num_steps: int
    generations: list[np.ndarray] = field(default_factory=list)
    layer_maps: list[np.ndarray] = field(default_factory=list)

    @property
    def attention(self) -> np.ndarray:
        """The last generation's (B, H, H) map (rows = action queries, columns = action keys)."""
        if not self.generations:
            raise RuntimeError(
                f"no action attention recorded at denoising step {self.step}: generate a chunk "
                "(predict_action_chunk / sample_actions) inside the record_action_attention "
                "block, with at least that many steps"
            )
        return self.generations[-1]

    def reset(self) -> None:
        """Forget the recorded generations (the recording goes on)."""
        self.generations.clear()
        self.layer_maps.clear()


class _Capture:
    """The recording state of one block: which step we are at and the maps of this step."""

    def __init__(self, record: AttentionRecord, horizon: int) -> None:
        self.record = record
        self.horizon = horizon  # H: the action queries/keys are the last H tokens
        self.step = 0  # denoising steps seen in the current generation
        self.maps: list[Any] = []  # per layer, (B, H, H) float64 torch tensors
        self.width: int | None = None  # SmolVLA: the key length of a self-attention layer

    @property
    def active(self) -> bool:
        return self.step == self.record.step

    def begin_generation(self) -> None:
        self.step, self.maps = 0, []

    def add(self, probs: Any) -> None:
        """Keep the action block of one layer's (B, heads, queries, keys) probabilities."""
        block = probs[:, :, -self.horizon :, -self.horizon :]
        self.maps.append(block.double().mean(dim=1))

    def finish_step(self, what: str) -> None:
        """Average the step's layers into the generation's map."""
        import torch

        if not self.maps:
            raise RuntimeError(
                f"no action self-attention was seen at denoising step {self.record.step} ({what})"
            )
        layers = torch.stack(self.maps).cpu().numpy()
        self.record.layer_maps.append(layers)
        self.record.generations.append(layers.mean(axis=0))
        self.maps = []


def _check_step(step: Any) -> int:
    if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
        raise ValueError(f"step must be an integer >= 1 (1-indexed denoising step), got {step!r}")
    return int(step)


def _policy_type(policy: Any) -> str:
    name = getattr(type(policy), "name", None)
    if name not in SUPPORTED_POLICIES or not hasattr(policy, "model"):
        raise ValueError(
            f"record_action_attention supports LeRobot policies of type "
            f"{', '.join(SUPPORTED_POLICIES)}; got {type(policy).__name__}"
            + (f" (type {name!r})" if isinstance(name, str) else "")
        )
    return name


@contextlib.contextmanager
def _instance_patch(obj: Any, name: str, wrapper: Callable[..., Any]) -> Iterator[None]:
    """Shadow ``obj.<name>`` by ``wrapper`` on the instance; put back what was there on exit."""
    own = vars(obj)
    had_own, previous = name in own, own.get(name)
    setattr(obj, name, wrapper)
    try:
        yield
    finally:
        if had_own:
            setattr(obj, name, previous)
        else:
            delattr(obj, name)


def _disable(fn: Callable[..., Any]) -> Callable[..., Any]:
    import torch

    return torch.compiler.disable(fn)


def _smolvla_probs(attention_mask: Any, head_dim: int, query: Any, key: Any, groups: int) -> Any:
    """The probabilities SmolVLA's ``eager_attention_forward`` computes (its exact steps):
    (B, heads, queries, keys) float32."""
    import torch

    key = key.repeat_interleave(groups, dim=2)  # its expand+reshape of the kv heads
    scores = torch.matmul(
        query.to(torch.float32).transpose(1, 2),
        key.to(torch.float32).transpose(1, 2).transpose(2, 3),
    )
    scores *= head_dim**-0.5
    big_neg = torch.finfo(scores.dtype).min
    return torch.softmax(torch.where(attention_mask[:, None, :, :], scores, big_neg), dim=-1)


@contextlib.contextmanager
def _record_smolvla(policy: Any, capture: _Capture) -> Iterator[None]:
    # SmolVLA's expert computes attention by hand in eager_attention_forward (an instance
    # method looked up at call time), which returns only the output: the wrapper recomputes
    # the probabilities from its arguments as LeRobot does, on the self-attention layers only
    # (their keys are prefix + suffix; cross-attention layers see the prefix). Steps are
    # counted on the instance's forward (a prefix prefill starts a generation, each
    # suffix-only call is a step); denoise_step is left alone for a velocity recorder.
    expert = policy.model.vlm_with_expert
    forward = expert.forward
    attend = expert.eager_attention_forward
    groups = expert.num_attention_heads // expert.num_key_value_heads

    @_disable
    def recording_forward(*args: Any, **kwargs: Any) -> Any:
        # LeRobot calls forward(attention_mask=, position_ids=, past_key_values=,
        # inputs_embeds=[prefix, suffix], use_cache=) by keyword.
        embeds = kwargs.get("inputs_embeds", args[3] if len(args) > 3 else None)
        mask = kwargs.get("attention_mask", args[0] if args else None)
        if embeds is None or len(embeds) != 2 or (embeds[0] is None) == (embeds[1] is None):
            return forward(*args, **kwargs)  # a training forward (prefix and suffix together)
        if embeds[1] is None:  # the prefix prefill that starts a generation
            capture.begin_generation()
            return forward(*args, **kwargs)
        capture.step += 1
        if not capture.active:
            return forward(*args, **kwargs)
        assert mask is not None  # LeRobot passes the attention mask with the suffix
        capture.width = mask.shape[-1]  # prefix + suffix: a self-attention layer's keys
        try:
            out = forward(*args, **kwargs)
        finally:
            capture.width = None
        capture.finish_step("SmolVLA needs use_cache=True")
        return out

    @_disable
    def recording_attention(
        attention_mask: Any, batch_size: int, head_dim: int, query: Any, key: Any, value: Any
    ) -> Any:
        out = attend(attention_mask, batch_size, head_dim, query, key, value)
        # Cross-attention layers see the prefix keys only (fewer than the mask's width).
        if capture.width is not None and key.shape[1] == capture.width:
            capture.add(_smolvla_probs(attention_mask, head_dim, query, key, groups))
        return out

    with (
        _instance_patch(expert, "forward", recording_forward),
        _instance_patch(expert, "eager_attention_forward", recording_attention),
    ):
        yield


@contextlib.contextmanager
def _record_pi(policy: Any, capture: _Capture) -> Iterator[None]:
    # pi0/pi05: the Gemma expert's eager attention modules return their softmax weights, read
    # by forward hooks (nothing recomputed); the last chunk_size queries and keys are the
    # actions. A pre-hook on the VLM's first attention marks a generation (the prefix
    # prefill), one on the expert's first marks a step.
    models = policy.model.paligemma_with_expert
    expert_layers = list(models.gemma_expert.model.layers)
    vlm_first = models.paligemma.model.language_model.layers[0].self_attn
    last = len(expert_layers) - 1

    @_disable
    def on_prefill(module: Any, args: Any) -> None:
        capture.begin_generation()

    @_disable
    def on_step(module: Any, args: Any) -> None:
        capture.step += 1

    def on_attention(index: int) -> Callable[..., None]:
        @_disable
        def hook(module: Any, args: Any, output: Any) -> None:
            if not capture.active:
                return
            weights = output[1] if isinstance(output, tuple) and len(output) > 1 else None
            if weights is None:
                raise RuntimeError(
                    "the action expert's attention returned no weights: it must run with "
                    "_attn_implementation='eager' (what LeRobot's denoise_step sets)"
                )
            capture.add(weights)
            if index == last:
                capture.finish_step("pi0/pi05 expert")

        return hook

    handles = [
        vlm_first.register_forward_pre_hook(on_prefill),
        expert_layers[0].self_attn.register_forward_pre_hook(on_step),
    ]
    handles += [
        layer.self_attn.register_forward_hook(on_attention(i))
        for i, layer in enumerate(expert_layers)
    ]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


@contextlib.contextmanager
def record_action_attention(policy: Any, *, step: int = 3) -> Iterator[AttentionRecord]:
    """Record the action expert's action self-attention at denoising step ``step``.

    Args:
        policy: a LeRobot ``SmolVLAPolicy``, ``PI0Policy`` or ``PI05Policy`` (LeRobot 0.6.1).
        step: the denoising step (1-indexed: 1 is the first velocity evaluation, from the
            noise), geoaac-gym's ``attention_step``; clipped to T (``config.num_steps`` for
            SmolVLA, ``config.num_inference_steps`` for π0/π0.5), as the policy protocol does.

    Yields:
        An :class:`AttentionRecord`: ``record.attention`` is the (B, H, H) map of the last
        generation in the block, float64, ``A[b, i, j]`` = the post-softmax probability that
        action query i puts on action key j at that step, averaged over the heads of each
        layer, then over the expert layers that attend to action keys — the action block of
        the full softmax, not renormalised (rows sum to < 1). One map per generation
        (``record.generations``), whatever the batch size.

    The policy's computation and outputs are unchanged; the patches and hooks are removed
    on exit (also on an exception).

    Raises:
        ValueError: ``step`` is not an integer >= 1, or the policy type is not supported.
    """
    step = _check_step(step)
    kind = _policy_type(policy)
    config = policy.model.config
    num_steps = int(config.num_steps if kind == "smolvla" else config.num_inference_steps)
    record = AttentionRecord(step=min(step, num_steps), num_steps=num_steps)
    capture = _Capture(record, horizon=int(config.chunk_size))
    recorder = _record_smolvla if kind == "smolvla" else _record_pi
    with recorder(policy, capture):
        yield record
