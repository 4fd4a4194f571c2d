"""Training the reference flow policy on collected demonstrations: ``geoaac-gym train``.

:func:`train` takes the episodes that ``geoaac-gym collect`` wrote (one task or many: several
make a multi-task policy with a task embedding, and observations of different sizes are
zero-padded to the largest, the config's ``pad_obs``), fits the normalisation and trains the
velocity network with the rectified-flow loss. A run is seeded and resumable: step ``s``
draws its minibatch, noise and flow times from generators seeded by ``(seed, s)`` alone, and
every ``save_every`` steps the EMA weights go to ``out`` as a loadable checkpoint and the raw
weights, optimizer state and loss log to ``out/train/``; the same call resumes from there
(another value of any option but ``save_every`` is refused, naming it). At the end the
losses are plotted and ``evaluate_fn``'s result goes into the checkpoint's metadata. The
options and files are described in ``policies/README.md`` ("Training").
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from geoaac_gym.utils.io_utils import atomic_write_text, write_json
from geoaac_gym.utils.progress import Progress
from geoaac_gym.utils.resume import changed_settings, say_resuming
from geoaac_gym.utils.validation import check_int

if TYPE_CHECKING:  # torch is imported when training starts, not with this module
    import torch

    from geoaac_gym.policies.base import ChunkPolicy
    from geoaac_gym.policies.configuration_flow import FlowPolicyConfig
    from geoaac_gym.policies.flow_network import FlowActionHead

__all__ = ["TrainConfig", "build_chunks", "saved_step", "train"]

TRAIN_DIR = "train"
STATE_FILE = "training_state"
RAW_DIR = "raw"
LOSSES = "losses.jsonl"
LOSS_PLOT = "loss.png"
RUN_CONFIG = "train_config.json"
#: Options a run resumes across another value of: they change neither the steps nor the logs.
UNRECORDED_OPTIONS = ("save_every",)
#: Steps a run times before it says how long the rest will take.
ESTIMATE_AFTER = 50
#: How a refused resume names the settings that are not ``--field-name`` options.
_RUN_OPTIONS = {
    "tasks": "--task",
    "obs_dim": "the demonstrations' obs_dim",
    "action_dim": "the demonstrations' action_dim",
    "pad_obs": "the demonstrations' pad_obs",
    "samples": "the demonstrations' samples",
    "episodes": "the demonstrations' episodes",
}


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Options of a training run (see ``geoaac-gym train --help``)."""

    steps: int = 20_000
    batch_size: int = 256
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    min_lr_ratio: float = 0.1
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    seed: int = 0
    save_every: int = 1000
    log_every: int = 50
    # the network (FlowPolicyConfig fields)
    chunk_size: int = 16
    denoising_steps: int = 8
    d_model: int = 128
    num_layers: int = 4
    num_heads: int = 4
    ff_mult: int = 2
    obs_hidden: int = 256
    time_sampling: str = "beta"

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "warmup_steps", "save_every", "log_every"):
            low = 0 if name == "warmup_steps" else 1
            object.__setattr__(self, name, check_int(getattr(self, name), name, low))
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")

    def model_fields(self) -> dict[str, Any]:
        names = (
            "chunk_size",
            "denoising_steps",
            "d_model",
            "num_layers",
            "num_heads",
            "ff_mult",
            "obs_hidden",
            "time_sampling",
        )
        return {n: getattr(self, n) for n in names}

    def learning_rate(self, step: int) -> float:
        """Linear warm-up, then cosine decay to ``min_lr_ratio · lr``."""
        if step < self.warmup_steps:
            return self.lr * (step + 1) / self.warmup_steps
        progress = (step - self.warmup_steps) / max(1, self.steps - self.warmup_steps)
        cosine = 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
        return self.lr * (self.min_lr_ratio + (1 - self.min_lr_ratio) * cosine)


# --- data ------------------------------------------------------------------------------------


def build_chunks(
    episodes: Sequence[Mapping[str, Any]],
    chunk_size: int,
    tasks: Sequence[str],
    obs_dim: int | None = None,
) -> dict[str, np.ndarray]:
    """Training samples: for every step t of every episode, obs_t and actions t..t+H-1.

    A chunk that runs past the episode's end is padded with its last action and the padded
    entries are marked invalid (LeRobot's ``action_is_pad``), so they add nothing to the loss.
    With ``obs_dim``, every observation is zero-padded to that size
    (:func:`~geoaac_gym.policies.processing_flow.pad_observations`, as the policy does at
    inference with ``pad_obs``); without it, all episodes must have one observation size.
    Returns ``obs`` (M, obs_dim) float32, ``actions`` (M, H, D) float32, ``valid`` (M, H)
    float32 and ``task`` (M,) int64 (the index into ``tasks``).
    """
    from geoaac_gym.policies.processing_flow import pad_observations

    obs_parts, act_parts, valid_parts, task_parts = [], [], [], []
    offsets = np.arange(chunk_size)
    for ep in episodes:
        obs = ep["observations"]
        if isinstance(obs, dict):
            raise ValueError(
                f"{ep['task']}: dict observations; collect with --flat-obs to train on them"
            )
        actions = np.asarray(ep["actions"], dtype=np.float32)
        steps = len(actions)
        if steps == 0:
            continue
        index = np.arange(steps)[:, None] + offsets[None, :]
        valid = index < steps
        obs = np.asarray(obs[:steps], dtype=np.float32)
        obs_parts.append(obs if obs_dim is None else pad_observations(obs, obs_dim))
        act_parts.append(actions[np.minimum(index, steps - 1)])
        valid_parts.append(valid.astype(np.float32))
        task_parts.append(np.full(steps, tasks.index(ep["task"]), dtype=np.int64))
    if not obs_parts:
        raise ValueError("the demonstrations hold no steps to train on")
    widths = sorted({part.shape[1] for part in obs_parts})
    if len(widths) > 1:
        raise ValueError(
            f"the observations have different sizes {widths}: pass obs_dim to zero-pad them"
        )
    return {
        "obs": np.concatenate(obs_parts),
        "actions": np.concatenate(act_parts),
        "valid": np.concatenate(valid_parts),
        "task": np.concatenate(task_parts),
    }


def _step_seed(seed: int, step: int, stream: int) -> int:
    return int(np.random.SeedSequence([seed, step, stream]).generate_state(1)[0])


# --- files -----------------------------------------------------------------------------------


def _read_losses(path: Path, upto: int) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        with contextlib.suppress(json.JSONDecodeError):  # a line cut by an interruption
            row = json.loads(line)
            if row["step"] <= upto:
                rows.append(row)
    return rows


def _write_losses(path: Path, rows: list[dict[str, Any]]) -> None:
    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in rows))


def plot_losses(rows: list[dict[str, Any]], path: Path, title: str) -> None:
    """The loss curve as a PNG (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot([r["step"] for r in rows], [r["loss"] for r in rows], lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("flow-matching loss")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --- training --------------------------------------------------------------------------------

#: ``evaluate_fn(policy, tasks) -> dict``: the final evaluation of a trained policy, stored as
#: the checkpoint's ``metadata["evaluation"]`` (``geoaac-gym train`` passes one built on
#: :func:`geoaac_gym.harness.evaluation.evaluate`).
EvaluateFn = Callable[["ChunkPolicy", Sequence[str]], Mapping[str, Any]]


def select_demonstrations(
    demonstrations: Sequence[Mapping[str, Any]], tasks: Sequence[str] = (), source: str = ""
) -> tuple[list[str], list[Mapping[str, Any]]]:
    """The task names (first-seen order) and episodes to train on: all, or those of ``tasks``."""
    episodes = list(demonstrations)
    names = list(dict.fromkeys(ep["task"] for ep in episodes))
    if tasks:
        missing = sorted(set(tasks) - set(names))
        if missing:
            raise ValueError(
                f"{source or 'the data'} has no demonstrations of {missing}; it has {names}"
            )
        names = [t for t in names if t in set(tasks)]
        episodes = [ep for ep in episodes if ep["task"] in set(tasks)]
    if not episodes:
        raise ValueError(f"{source or 'the data'} holds no finished demonstrations")
    return names, episodes


@dataclasses.dataclass
class _Run:
    """A training run in progress: what the steps update and every save writes."""

    out: Path
    config: TrainConfig
    model: FlowActionHead
    ema: FlowActionHead
    optimizer: torch.optim.Optimizer
    losses: list[dict[str, Any]]
    window: list[float]  # losses since the last log line (kept across a resume)
    start_step: int = 0
    elapsed: float = 0.0

    @property
    def train_dir(self) -> Path:
        return self.out / TRAIN_DIR

    def save(self, step: int) -> None:
        from geoaac_gym.policies.pretrained import save_policy
        from geoaac_gym.policies.training_state import save_training_state

        training = {"step": step, "steps": self.config.steps, "seconds": round(self.elapsed, 1)}
        save_policy(self.model, self.train_dir / RAW_DIR, {"training": training})
        save_policy(self.ema, self.out, {"training": training})
        save_training_state(
            self.train_dir / STATE_FILE,
            step=step,
            optimizer_state=self.optimizer.state_dict(),
            extra={"seconds": self.elapsed, "window": self.window},
        )
        _write_losses(self.train_dir / LOSSES, self.losses)


def _start(
    out: Path,
    config: TrainConfig,
    model_config: FlowPolicyConfig,
    samples: dict[str, np.ndarray],
    run: dict[str, Any],
    overwrite: bool,
) -> _Run:
    """A fresh run, or the one saved in ``out`` (same options) resumed where it stopped."""
    import torch

    from geoaac_gym.policies.modeling_flow import FlowActionHead
    from geoaac_gym.policies.processing_flow import fit_normalization

    train_dir = out / TRAIN_DIR
    if overwrite and train_dir.exists():
        shutil.rmtree(train_dir)
    torch.manual_seed(config.seed)
    model = FlowActionHead(model_config)
    model.set_normalization(
        fit_normalization(samples["obs"], samples["actions"], samples["valid"] > 0)
    )
    optimizer = torch.optim.AdamW(
        model.parameters(), lr=config.lr, weight_decay=config.weight_decay, betas=(0.9, 0.95)
    )
    state = _Run(out, config, model, copy.deepcopy(model), optimizer, [], [])
    if (train_dir / RUN_CONFIG).exists() and _state_exists(train_dir / STATE_FILE):
        _resume(state, run)
    else:
        train_dir.mkdir(parents=True, exist_ok=True)
        write_json(train_dir / RUN_CONFIG, run)
    state.losses = _read_losses(train_dir / LOSSES, state.start_step)
    return state


def _resume(state: _Run, run: dict[str, Any]) -> None:
    """Load the saved weights, EMA weights, optimizer state and counters into ``state``."""
    from geoaac_gym.policies.pretrained import load_policy
    from geoaac_gym.policies.training_state import load_training_state

    train_dir = state.train_dir
    previous = _recorded(json.loads((train_dir / RUN_CONFIG).read_text()))
    if previous != _recorded(run):
        changes = changed_settings(previous, _recorded(run), _RUN_OPTIONS)
        raise ValueError(
            f"{state.out} holds a training run with different options: {changes}; rerun with "
            "the same options to resume it, or pass --overwrite to start over"
        )
    saved = load_training_state(train_dir / STATE_FILE)
    raw, ema = load_policy(train_dir / RAW_DIR), load_policy(state.out)
    steps = {raw.metadata["training"]["step"], ema.metadata["training"]["step"], saved["step"]}
    if len(steps) > 1:  # a save was interrupted between its files
        raise ValueError(
            f"{state.out}: the weights, averaged weights and training state are of different "
            f"steps {sorted(steps)} (a save was interrupted); pass --overwrite to start over"
        )
    state.model.load_state_dict(raw.model.state_dict())
    state.ema.load_state_dict(ema.model.state_dict())
    state.optimizer.load_state_dict(saved["optimizer_state"])
    state.start_step = int(saved["step"])
    state.elapsed = float(saved["extra"].get("seconds", 0.0))
    state.window = [float(x) for x in saved["extra"].get("window", [])]


def _recorded(run: Mapping[str, Any]) -> dict[str, Any]:
    """The settings of run record ``run`` that the training depends on, flat: the options
    (less :data:`UNRECORDED_OPTIONS`), the network's settings that the demonstrations set,
    and the demonstrations."""
    options = dict(run.get("train") or {})
    network = {k: v for k, v in (run.get("model") or {}).items() if k not in options}
    for name in UNRECORDED_OPTIONS:
        options.pop(name, None)
    return {**options, **network, **{k: run.get(k) for k in ("data", "samples", "episodes")}}


def _fit(state: _Run, samples: dict[str, np.ndarray], end: int, progress: bool) -> None:
    """Steps ``state.start_step .. end - 1``, saving every ``save_every`` steps and at ``end``."""
    import torch

    config, model, optimizer = state.config, state.model, state.optimizer
    tensors = {k: torch.as_tensor(v) for k, v in samples.items()}
    count = len(samples["obs"])
    ema_params, params = list(state.ema.parameters()), list(model.parameters())
    model.train()
    last_save = state.start_step
    clock = begun = time.perf_counter()
    with Progress(
        config.steps, "train", done=state.start_step, unit="step", enabled=progress
    ) as bar:
        say_resuming(bar)
        for step in range(state.start_step, end):
            rng = np.random.default_rng(_step_seed(config.seed, step, 0))
            index = torch.as_tensor(rng.integers(count, size=config.batch_size))
            generator = torch.Generator().manual_seed(_step_seed(config.seed, step, 1))
            for group in optimizer.param_groups:
                group["lr"] = config.learning_rate(step)
            batch = {k: v[index] for k, v in tensors.items()}
            loss = model.loss(
                batch["obs"], batch["task"], batch["actions"], batch["valid"], generator
            )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
            optimizer.step()
            with torch.no_grad():
                decay = min(config.ema_decay, (1 + step) / (10 + step))
                for p_ema, p in zip(ema_params, params, strict=True):
                    p_ema.lerp_(p, 1 - decay)
            state.window.append(loss.item())
            done = step + 1
            if done % config.log_every == 0 or done == config.steps:
                mean = float(np.mean(state.window))
                state.losses.append({"step": done, "loss": mean, "lr": config.learning_rate(step)})
                state.window = []
                bar.set_postfix(f"loss={mean:.4f}")
            bar.update(1)
            if progress and done - state.start_step == ESTIMATE_AFTER and done < end:
                timed = time.perf_counter() - begun
                bar.write(_estimate_line(ESTIMATE_AFTER, timed, end - done))
            if done % config.save_every == 0 or done == config.steps:
                now = time.perf_counter()
                state.elapsed += now - clock
                clock = now
                state.save(done)
                last_save = done
    if last_save < end:  # stopped early (stop_after): keep what was done
        state.elapsed += time.perf_counter() - clock
        state.save(end)


def _estimate_line(steps: int, seconds: float, remaining: int) -> str:
    """What a run says once it has timed its first ``steps`` steps (``seconds``): its rate
    and how long the ``remaining`` steps take at that rate.

    >>> _estimate_line(50, 16.0, 19_950)
    'train: 3.1 steps/s over the first 50 steps; the remaining 19,950 take about 1 h 46 min'
    >>> _estimate_line(50, 5.0, 950)
    'train: 10.0 steps/s over the first 50 steps; the remaining 950 take about 2 min'
    """
    rate = steps / max(seconds, 1e-9)
    left = remaining / rate
    if left >= 3600:
        hours, minutes = divmod(round(left / 60), 60)
        duration = f"{hours} h {minutes} min"
    else:
        duration = f"{round(left / 60)} min" if left >= 60 else f"{left:.0f} s"
    return (
        f"train: {rate:.1f} steps/s over the first {steps} steps; "
        f"the remaining {remaining:,} take about {duration}"
    )


def train(
    demonstrations: Sequence[Mapping[str, Any]],
    out: str | os.PathLike,
    config: TrainConfig = TrainConfig(),
    *,
    source: str | os.PathLike | None = None,
    tasks: Sequence[str] = (),
    overwrite: bool = False,
    progress: bool = True,
    evaluate_fn: EvaluateFn | None = None,
    command: Sequence[str] | None = None,
    stop_after: int | None = None,
) -> dict[str, Any]:
    """Train (or resume training) a flow policy on ``demonstrations``.

    Args:
        demonstrations: episodes as :func:`geoaac_gym.envs.collect.load_demonstrations`
            returns them (``task``, ``observations``, ``actions``).
        out: the checkpoint directory (``out/train/`` holds the resumable state).
        config: the training options.
        source: where the demonstrations came from (a ``geoaac-gym collect`` directory):
            recorded in the metadata, and a resumed run must name the same one.
        tasks: train on these tasks of the demonstrations only (default all).
        overwrite: discard a previous run in ``out`` instead of resuming it.
        progress: a progress bar with the loss.
        evaluate_fn: ``evaluate_fn(policy, task_names) -> dict``, run once training is done;
            its result is stored as the metadata's ``evaluation`` (``None``: no evaluation).
        command: the command line, recorded in the metadata.
        stop_after: stop (as if interrupted) after this many steps of this call; for tests.

    Returns the checkpoint's metadata.
    """
    from geoaac_gym.policies.configuration_flow import FlowPolicyConfig

    started = time.perf_counter()
    out = Path(out)
    source = None if source is None else str(Path(source).resolve())
    names, episodes = select_demonstrations(demonstrations, tasks, source or "")
    # Tasks of different observation sizes (FetchReach 13, FetchPush 28): zero-pad to the
    # largest, here and (pad_obs in the config) at inference.
    obs_dims = {
        ep["task"]: int(np.shape(ep["observations"])[-1])
        for ep in episodes
        if not isinstance(ep["observations"], dict)  # build_chunks refuses those
    }
    pad_obs = len(set(obs_dims.values())) > 1
    samples = build_chunks(
        episodes, config.chunk_size, names, max(obs_dims.values()) if pad_obs else None
    )
    model_config = FlowPolicyConfig(
        obs_dim=samples["obs"].shape[1],
        action_dim=samples["actions"].shape[2],
        tasks=tuple(names),
        pad_obs=pad_obs,
        **config.model_fields(),
    )
    run = {
        "train": dataclasses.asdict(config),
        "model": model_config.to_dict(),
        "data": source,
        "samples": int(len(samples["obs"])),
        "episodes": len(episodes),
    }
    state = _start(out, config, model_config, samples, run, overwrite)
    end = config.steps if stop_after is None else min(config.steps, state.start_step + stop_after)
    _fit(state, samples, end, progress)
    if end < config.steps:
        return {"training": {"step": end, "steps": config.steps}}
    metadata = _finish(state, run, names, obs_dims, evaluate_fn, command)
    metadata["wall_seconds"] = round(time.perf_counter() - started, 1)
    return metadata


def _finish(
    state: _Run,
    run: dict[str, Any],
    names: list[str],
    obs_dims: dict[str, int],
    evaluate_fn: EvaluateFn | None,
    command: Sequence[str] | None,
) -> dict[str, Any]:
    """Plot the losses, evaluate, and save the final checkpoint with its metadata."""
    import torch

    from geoaac_gym.policies.modeling_flow import FlowMatchingPolicy
    from geoaac_gym.policies.pretrained import save_policy

    config, losses = state.config, state.losses
    title = f"{state.out.name}: {len(names)} task(s), {run['samples']} samples"
    plot_losses(losses, state.train_dir / LOSS_PLOT, title)
    metadata: dict[str, Any] = {
        "training": {
            "command": list(command) if command is not None else None,
            "step": config.steps,
            "seconds": round(state.elapsed, 1),
            "final_loss": losses[-1]["loss"] if losses else None,
            "options": dataclasses.asdict(config),
            "torch_threads": torch.get_num_threads(),
        },
        "data": {
            "path": run["data"],
            "tasks": names,
            "episodes": run["episodes"],
            "samples": run["samples"],
            "obs_dims": obs_dims,
        },
        "parameters": int(sum(p.numel() for p in state.model.parameters())),
    }
    policy = FlowMatchingPolicy(state.ema)
    if evaluate_fn is not None:
        metadata["evaluation"] = dict(evaluate_fn(policy, list(names)))
    save_policy(policy, state.out, metadata)
    return metadata


def saved_step(out: str | os.PathLike) -> int | None:
    """The step of the training state saved in the checkpoint directory ``out`` (what a
    rerun resumes from); ``None`` when none is saved yet."""
    from geoaac_gym.policies.training_state import TRAINING_STATE_FILE

    path = Path(out) / TRAIN_DIR / STATE_FILE / TRAINING_STATE_FILE
    try:
        return int(json.loads(path.read_text(encoding="utf-8"))["step"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _state_exists(path: Path) -> bool:
    from geoaac_gym.policies.training_state import TRAINING_STATE_FILE

    return (path / TRAINING_STATE_FILE).is_file()
