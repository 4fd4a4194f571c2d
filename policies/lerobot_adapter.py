"""A LeRobot flow policy as a geoaac-gym :class:`~geoaac_gym.policies.ChunkPolicy`.

:class:`LeRobotPolicy` wraps a LeRobot ``PreTrainedPolicy`` that samples with LeRobot's shared
``euler_integrate`` (π0, π0.5, SmolVLA; EO1 likewise) together with its processors. Needs
LeRobot (``pip install "geoaac-gym[lerobot]"``, Python >= 3.12); this module imports it only
when a policy is built.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.policies.euler_trace import reintegrate
from geoaac_gym.policies.lerobot_config import (
    IMAGE_PREFIX,
    action_affine,
    camera_mapping,
    config_action_dim,
    config_denoising_steps,
    input_features,
    local_tokenizers,
    preprocessor_has_step,
)
from geoaac_gym.policies.lerobot_hooks import record_euler_integrate
from geoaac_gym.policies.normalization import unnormalize
from geoaac_gym.seeding import as_generator, row_generators
from geoaac_gym.tasks import TASKS, task_description
from geoaac_gym.types import ChunkBatch, ChunkPrediction
from geoaac_gym.utils.validation import MissingExtraError, check_int

__all__ = ["CHECK_TOLERANCE", "LeRobotPolicy", "require_lerobot"]

#: Absolute tolerance (per unit of magnitude) of the two checks every call makes: env-unit
#: chunk vs the postprocessor's output, re-integrated trace vs the chunk. LeRobot samples in
#: float32; its rounding is ~1e-7 relative.
CHECK_TOLERANCE = 1e-4


def require_lerobot() -> Any:
    """The ``lerobot`` package, or a :class:`~geoaac_gym.utils.validation.MissingExtraError`
    (an ``ImportError``) that says how to install it."""
    try:
        import lerobot
    except ImportError:
        version = ".".join(map(str, sys.version_info[:2]))
        raise MissingExtraError(
            'LeRobot policies need lerobot: pip install "geoaac-gym[lerobot]" (lerobot 0.6.1 '
            f"needs Python >= 3.12; this is Python {version})"
        ) from None
    return lerobot


def _language(task: str | None) -> str:
    """The language instruction for ``task``: a geoaac-gym task id (perturbation suffixes
    dropped) gives its description, anything else is taken as the instruction itself."""
    if not task:
        return ""
    try:
        return task_description(task)
    except ValueError:  # not one of our tasks: the caller's own instruction
        return task


class LeRobotPolicy:
    """A LeRobot flow policy and its processors, as a geoaac-gym chunk policy.

    ``predict`` / ``predict_batch`` answer with the chunk, the velocity trace, N samples for
    MS and (where :mod:`geoaac_gym.policies.lerobot_attention` supports the policy) the
    action self-attention for SA, all in env units. A call builds LeRobot's batch
    (``preprocess_observation``, the task's language description, the preprocessor), calls
    ``predict_action_chunk`` (not ``select_action``, whose queue has its own horizon) with
    noise from the caller's generators, records the trace with
    :func:`~geoaac_gym.policies.lerobot_hooks.record_euler_integrate` (the guided velocity
    under RTC), cuts it to the action dims and maps it to env units with the
    postprocessor's action statistics.

    Args:
        policy: a LeRobot ``PreTrainedPolicy`` whose sampler is LeRobot's ``euler_integrate``
            (``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``, ...).
        preprocessor: its ``policy_preprocessor`` pipeline (normalisation, tokenizer).
        postprocessor: its ``policy_postprocessor`` pipeline (un-normalisation).
        device: where the policy runs (``"cpu"``, ``"cuda"``); default where it is. The
            noise is drawn on the CPU, so a seed gives the same noise on every device.
        camera_map: ``{policy camera: env camera}`` where the names differ (the policy's
            camera is the suffix of its ``observation.images.<camera>`` feature).
        task: the task (a geoaac-gym id or an instruction) used when a call gives none.
        seed: seeds the policy's own noise generator (used when a call gets no ``rng``).
        check: check that every env-unit chunk equals the postprocessor's output and that the
            trace re-integrates to the chunk, so that a postprocessor that does more than a
            per-dim affine map (relative actions) or a sampler the recorder misreads is an
            error, not a wrong profile; cheap, on by default.

    Attributes:
        make_kwargs: the :func:`geoaac_gym.make` arguments its observations need:
            ``{"cameras": (env camera, ...), "image_size": (h, w)}`` (the first image
            feature's size) for a vision policy, ``{}`` for a state-only one.
        action_scale, action_offset: (D,) the postprocessor's action un-normalisation
            ``a_env = action_scale * a + action_offset`` (what the trace is mapped with).
        policy, preprocessor, postprocessor, config: the LeRobot objects.
    """

    def __init__(
        self,
        policy: Any,
        preprocessor: Any,
        postprocessor: Any,
        *,
        device: Any = None,
        camera_map: Mapping[str, str] | None = None,
        task: str | None = None,
        seed: int = 0,
        check: bool = True,
    ) -> None:
        require_lerobot()
        import torch

        from geoaac_gym.policies.devices import resolve_device

        if device is not None:
            policy = policy.to(resolve_device(device))
        self.policy = policy.eval()
        self.device = next(policy.parameters()).device
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        self.config = policy.config
        self.task = task
        self.check = bool(check)
        self._torch = torch
        self._features = input_features(self.config)
        self._cameras = camera_mapping(self._features, camera_map)
        self._action_dim = config_action_dim(self.config)
        self._model_dim = int(getattr(self.config, "max_action_dim", self._action_dim))
        self._steps = config_denoising_steps(self.config)
        self.action_scale, self.action_offset = action_affine(postprocessor, self._action_dim)
        self.make_kwargs: dict[str, Any] = {}
        if self._cameras:
            first = next(iter(self._cameras))
            self.make_kwargs = {
                "cameras": tuple(self._cameras.values()),
                "image_size": tuple(int(n) for n in self._features[IMAGE_PREFIX + first][1:]),
            }
        self.metadata: dict[str, Any] = {"lerobot_type": getattr(self.config, "type", None)}
        self.reset(seed)

    @classmethod
    def from_pretrained(
        cls,
        directory: str | os.PathLike,
        *,
        device: Any = None,
        camera_map: Mapping[str, str] | None = None,
        task: str | None = None,
        seed: int = 0,
        check: bool = True,
    ) -> LeRobotPolicy:
        """The policy saved in ``directory`` by LeRobot's ``save_pretrained`` (its
        ``config.json``, ``model.safetensors``, ``policy_preprocessor.json`` and
        ``policy_postprocessor.json`` with their state files), loaded offline.

        A tokenizer step whose ``tokenizer_name`` is a relative path to a folder inside
        ``directory`` loads that folder (a self-contained directory); any other name is
        LeRobot's (a hub id or an absolute path).
        """
        require_lerobot()
        from geoaac_gym.policies.devices import resolve_device

        path = Path(os.fspath(directory))
        if not path.is_dir():
            raise ValueError(f"directory: no LeRobot policy directory {str(path)!r}")
        for name in ("config.json", "model.safetensors"):
            if not (path / name).is_file():
                raise ValueError(
                    f"directory {str(path)!r} has no {name}: not a LeRobot save_pretrained "
                    "directory (policy.save_pretrained writes config.json and model.safetensors)"
                )
        for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
            if not (path / name).is_file():
                raise ValueError(
                    f"directory {str(path)!r} has no {name}: save the policy's processors "
                    "there too (preprocessor.save_pretrained(dir), postprocessor.save_pretrained"
                    "(dir))"
                )
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        try:
            config = PreTrainedConfig.from_pretrained(str(path))
        except Exception as exc:  # draccus' parse errors have no common base class
            raise ValueError(f"{path / 'config.json'}: not a LeRobot policy config: {exc}") from exc
        torch_device = resolve_device("cpu" if device is None else device)
        config.device = str(torch_device)
        try:
            policy_cls = get_policy_class(config.type)
        except ValueError as exc:
            raise ValueError(f"{path / 'config.json'}: {exc}") from exc
        policy = policy_cls.from_pretrained(str(path), config=config)
        overrides = {"device_processor": {"device": str(torch_device)}}
        for step, settings in local_tokenizers(path).items():
            overrides[step] = {**overrides.get(step, {}), **settings}
        preprocessor, postprocessor = make_pre_post_processors(
            config,
            pretrained_path=str(path),
            preprocessor_overrides={
                k: v for k, v in overrides.items() if preprocessor_has_step(path, k)
            },
        )
        return cls(
            policy,
            preprocessor,
            postprocessor,
            device=torch_device,
            camera_map=camera_map,
            task=task,
            seed=seed,
            check=check,
        )

    # --- the policy protocol ------------------------------------------------------------------

    @property
    def chunk_size(self) -> int:
        return int(self.config.chunk_size)

    @property
    def action_dim(self) -> int:
        return self._action_dim

    @property
    def tasks(self) -> tuple[str, ...]:
        """Every task of the catalogue: a language-conditioned policy is prompted with the
        task's description (:func:`geoaac_gym.tasks.task_description`), so the evaluation
        passes it the task of each episode."""
        return tuple(TASKS)

    @property
    def denoising_steps(self) -> int:
        return self._steps

    def reset(self, seed: int | None = None) -> None:
        """Start an episode: clear the LeRobot policy's queues; with ``seed``, reseed the
        policy's noise generator."""
        self.policy.reset()
        if seed is not None:
            self._rng = as_generator(seed, "seed")

    def predict(
        self,
        obs: Any,
        *,
        task: str | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = 3,
        rng: np.random.Generator | int | None = None,
    ) -> ChunkPrediction:
        """One generation for one observation (``agent_pos`` (S,), ``pixels`` {camera:
        (h, w, 3)}, or a state (S,)); see :meth:`predict_batch`."""
        if isinstance(obs, Mapping):
            batched: Any = _add_batch_axis(obs)
        else:
            batched = np.asarray(obs)[None]
        return self.predict_batch(
            batched,
            tasks=None if task is None else [task],
            num_samples=num_samples,
            record_attention=record_attention,
            attention_step=attention_step,
            rngs=None if rng is None else [as_generator(rng, "rng")],
        )[0]

    def predict_batch(
        self,
        obs: Any,
        *,
        tasks: str | Sequence[str | None] | None = None,
        num_samples: int = 1,
        record_attention: bool = False,
        attention_step: int = 3,
        rngs: Sequence[np.random.Generator | int] | None = None,
    ) -> ChunkBatch:
        """B generations, one per observation row, in one ``predict_action_chunk`` call.

        Args:
            obs: ``{"agent_pos": (B, S), "pixels": {camera: (B, h, w, 3) uint8}}`` (the
                env cameras of :attr:`make_kwargs`), or a (B, S) state array for a policy
                without image inputs.
            tasks: one task for all rows or one per row (geoaac-gym ids, mapped to their
                language description, or instructions); ``None``: :attr:`task`.
            num_samples: N; the N chunks of row b are rows b·N … b·N+N−1 of the call and
                are returned as ``samples`` (B, N, H, D); the chunk, trace and noise are
                sample 0's.
            record_attention: also return the (H, H) action self-attention at
                ``attention_step`` (1-indexed, clipped to T), where supported.
            rngs: one generator (or seed) per row; row b's noise, (N, H, max_action_dim)
                standard normals, is drawn from ``rngs[b]``, so the same seed gives the same
                trace; default the policy's own generator.

        Returns:
            A :class:`ChunkBatch` in env units: ``actions`` (B, H, D), ``velocities``
            (B, T, H, D), ``times`` (T,) from 1 (noise) towards 0, ``noise`` (B, H, D),
            ``samples`` (B, N, H, D) for N > 1, ``attention`` (B, H, H) if asked.
        """
        torch = self._torch
        n = check_int(num_samples, "num_samples", 1)
        if not isinstance(record_attention, bool):
            raise ValueError(f"record_attention must be a bool, got {record_attention!r}")
        step = min(check_int(attention_step, "attention_step", 1), self._steps)
        lerobot_batch, batch = self._batch(obs, tasks, n)
        generators = row_generators(rngs, batch, self._rng)
        horizon, width, dim = self.chunk_size, self._model_dim, self._action_dim
        noise = np.stack([g.standard_normal((n, horizon, width)) for g in generators])
        noise_t = torch.as_tensor(noise.reshape(batch * n, horizon, width), dtype=torch.float32)
        with torch.no_grad(), self._attention(record_attention, step) as attention:
            with record_euler_integrate(self.policy) as recorder:
                chunk = self.policy.predict_action_chunk(
                    lerobot_batch, noise=noise_t.to(self.device)
                )
        normalised = recorder.prediction(actions=chunk, action_dim=dim)
        self._check_trace(normalised, noise_t[..., :dim].double().numpy())
        env = unnormalize(normalised, self.action_scale, self.action_offset)
        if self.check:
            self._check_postprocessor(env.actions, chunk)
        fields: dict[str, Any] = {
            "actions": env.actions.reshape(batch, n, horizon, dim)[:, 0],
            "velocities": env.velocities.reshape(batch, n, self._steps, horizon, dim)[:, 0],
            "times": normalised.times[0],
            "noise": env.noise.reshape(batch, n, horizon, dim)[:, 0],
        }
        if n > 1:
            fields["samples"] = env.actions.reshape(batch, n, horizon, dim)
        if attention is not None:
            maps = np.asarray(attention.attention, dtype=np.float64)
            fields["attention"] = maps.reshape(batch, n, horizon, horizon)[:, 0]
        return ChunkBatch(**fields)

    # --- observations and tasks ---------------------------------------------------------------

    def lerobot_batch(
        self, obs: Any, tasks: str | Sequence[str | None] | None = None
    ) -> dict[str, Any]:
        """The preprocessed LeRobot batch of ``obs`` (B rows, as :meth:`predict_batch` takes
        them) and ``tasks``, on the policy's device: what ``predict_action_chunk`` gets (for
        calling the LeRobot policy directly, e.g. with RTC arguments)."""
        return self._batch(obs, tasks, 1)[0]

    def _batch(self, obs: Any, tasks: Any, n: int) -> tuple[dict[str, Any], int]:
        """The preprocessed batch with every row repeated ``n`` times, and B."""
        observation = self._observation(obs)
        batch = len(observation["agent_pos"])
        languages = [_language(t) for t in self._row_tasks(tasks, batch)]
        rows = {key: _repeat(value, n) for key, value in observation.items()}
        return self._lerobot_batch(rows, [t for t in languages for _ in range(n)]), batch

    def _observation(self, obs: Any) -> dict[str, Any]:
        """``obs`` as the gym-style dict ``preprocess_observation`` takes, cameras renamed to
        the policy's, checked against its input features."""
        if isinstance(obs, Mapping):
            if "agent_pos" not in obs:
                raise ValueError(
                    f"obs must hold 'agent_pos' (the state) beside 'pixels', got keys {sorted(obs)}"
                )
            state = np.asarray(obs["agent_pos"], dtype=np.float64)
            pixels = obs.get("pixels") or {}
            extra = {k: v for k, v in obs.items() if k not in ("agent_pos", "pixels")}
        else:
            state, pixels, extra = np.asarray(obs, dtype=np.float64), {}, {}
        if state.ndim != 2 or 0 in state.shape:
            raise ValueError(f"obs['agent_pos'] must have shape (B, S), got {state.shape}")
        wanted = self._features.get("observation.state")
        if wanted is not None and tuple(wanted) != state.shape[1:]:
            raise ValueError(
                f"obs['agent_pos'] has {state.shape[1]} numbers per row; the policy's "
                f"observation.state feature has shape {tuple(wanted)}"
            )
        images = {}
        for camera, env_camera in self._cameras.items():
            if env_camera not in pixels:
                raise ValueError(
                    f"the policy needs camera {env_camera!r} (feature "
                    f"{IMAGE_PREFIX}{camera}) but obs['pixels'] has {sorted(pixels) or 'none'}: "
                    f"make the env with {self.make_kwargs} (or pass camera_map=)"
                )
            image = np.asarray(pixels[env_camera])
            if image.ndim != 4 or image.shape[0] != len(state) or image.shape[-1] != 3:
                raise ValueError(
                    f"obs['pixels'][{env_camera!r}] must have shape (B={len(state)}, h, w, 3), "
                    f"got {image.shape}"
                )
            if image.dtype != np.uint8:
                raise ValueError(
                    f"obs['pixels'][{env_camera!r}] must be uint8 RGB, got {image.dtype}"
                )
            images[camera] = image
        observation: dict[str, Any] = {"agent_pos": state, **extra}
        if images:
            observation["pixels"] = images
        return observation

    def _lerobot_batch(self, observation: dict[str, Any], languages: list[str]) -> dict[str, Any]:
        """The preprocessed LeRobot batch, on the policy's device."""
        from lerobot.envs.utils import preprocess_observation

        torch = self._torch
        frame = preprocess_observation(observation)
        missing = [k for k in self._features if k not in frame]
        if missing:
            raise ValueError(
                f"the observation gives {sorted(frame)} but the policy needs {missing} "
                "(state: obs['agent_pos'], images: obs['pixels'][camera], "
                "observation.environment_state: obs['environment_state'])"
            )
        frame["task"] = languages
        processed = self.preprocessor(frame)
        return {
            k: v.to(self.device) if isinstance(v, torch.Tensor) else v for k, v in processed.items()
        }

    def _row_tasks(self, tasks: Any, batch: int) -> list[str | None]:
        if tasks is None or isinstance(tasks, str):
            return [tasks if tasks is not None else self.task] * batch
        names = list(tasks)
        if len(names) != batch:
            raise ValueError(
                f"tasks must be one task or {batch} tasks (one per observation), got {len(names)}"
            )
        for i, name in enumerate(names):
            if name is not None and not isinstance(name, str):
                raise ValueError(f"tasks[{i}] must be a task name or None, got {name!r}")
        return [self.task if name is None else name for name in names]

    def _attention(self, wanted: bool, step: int) -> Any:
        import contextlib

        if not wanted:
            return contextlib.nullcontext()
        try:
            from geoaac_gym.policies.lerobot_attention import record_action_attention
        except ImportError as exc:
            raise ValueError(
                f"record_attention=True: this geoaac-gym cannot record LeRobot attention ({exc})"
            ) from None
        return record_action_attention(self.policy, step=step)

    # --- checks -------------------------------------------------------------------------------

    def _check_trace(self, pred: ChunkBatch, noise: np.ndarray) -> None:
        """The trace is one generation of T steps from our noise that re-integrates to the
        chunk (else it is not what made the actions)."""
        assert pred.velocities is not None and pred.noise is not None  # a recorded trace has both
        steps = pred.velocities.shape[1]
        if steps != self._steps:
            raise ValueError(
                f"recorded {steps} velocity evaluations, but the policy's config says "
                f"T={self._steps}: the wrapper's denoising_steps would not match"
            )
        if not np.array_equal(pred.noise, noise):
            raise ValueError(
                f"{type(self.policy).__name__}.predict_action_chunk did not start from the "
                "noise it was given (noise=...): its samples would not follow the seed"
            )
        if self.check:
            error = np.abs(reintegrate(pred) - pred.actions).max()
            if error > CHECK_TOLERANCE * max(1.0, np.abs(pred.actions).max()):
                raise ValueError(
                    f"the recorded trace re-integrates to the chunk only within {error:.3g}: "
                    "the sampler is not the Euler loop the recorder saw"
                )

    def _check_postprocessor(self, actions: np.ndarray, chunk: Any) -> None:
        expected = np.asarray(self.postprocessor(chunk).detach().cpu().double().numpy())
        error = np.abs(expected - actions).max()
        if error > CHECK_TOLERANCE * max(1.0, np.abs(expected).max()):
            raise ValueError(
                f"the policy's postprocessor output differs from the un-normalised chunk by "
                f"{error:.3g}: it does more than a per-dim affine map of the action statistics "
                "(e.g. use_relative_actions=True adds the state), so the velocity trace cannot "
                "be put in env units"
            )


def _add_batch_axis(obs: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in obs.items():
        if isinstance(value, Mapping):
            out[key] = {k: np.asarray(v)[None] for k, v in value.items()}
        else:
            out[key] = np.asarray(value)[None]
    return out


def _repeat(value: Any, n: int) -> Any:
    """Each row ``n`` times in a row (row b -> rows b·n … b·n+n−1), through nested dicts."""
    if isinstance(value, Mapping):
        return {k: _repeat(v, n) for k, v in value.items()}
    array = np.asarray(value)
    return array if n == 1 else np.repeat(array, n, axis=0)
