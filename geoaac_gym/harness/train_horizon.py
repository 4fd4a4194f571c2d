"""Train a horizon rule with Stable-Baselines3 PPO in ``HorizonSelectionEnv`` and export it
for the ``learned[path=DIR]`` selector (``geoaac-gym train-horizon``).

Sub-env j trains on ``tasks[j % len(tasks)]`` with run seed ``seed + j``, tuning seeds only
(never :data:`EVALUATION_SEEDS`). Every ``save_every`` timesteps a run writes SB3's
checkpoint to ``OUT/checkpoints/`` (pickles: never commit it) and rewrites the export in
``OUT`` (:data:`EXPORT_FILES`: the NumPy MLP checked against SB3's ``predict``, its curve and
model card; nothing of it needs SB3, torch or pickle). A rerun continues from the latest
checkpoint with the same settings. Reference: docs/learned.md.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from geoaac_gym.harness.horizon_export import (
    CHECKPOINT_DIR,
    export_policy,
    latest_checkpoint,
    policy_layers,
    save_checkpoint,
)
from geoaac_gym.harness.processes import start_method
from geoaac_gym.selectors.learned import ACTIVATIONS, CONFIG_FILE, WEIGHTS_FILE, feature_size
from geoaac_gym.utils.io_utils import atomic_write_bytes, atomic_write_text
from geoaac_gym.utils.progress import Progress
from geoaac_gym.utils.resume import changed_settings, say_resuming
from geoaac_gym.utils.validation import check_choice, check_int, check_number

if TYPE_CHECKING:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecEnv

    from geoaac_gym.harness.horizon_env import HorizonSelectionEnv

__all__ = [
    "CHECKPOINT_DIR",
    "CURVE_FIELDS",
    "EVALUATION_SEEDS",
    "EXPORT_FILES",
    "HorizonTrainConfig",
    "check_training_seeds",
    "export_policy",
    "latest_checkpoint",
    "policy_layers",
    "train_horizon",
]

#: The evaluation's run seeds: a horizon rule never trains on them.
EVALUATION_SEEDS = range(1000, 2000)
#: The columns of ``curve.csv``: one row per PPO rollout.
CURVE_FIELDS = (
    "timesteps",
    "episodes",
    "success_rate",
    "mean_inferences",
    "mean_horizon",
    "mean_return",
    "seconds",
)
#: What a run writes next to its checkpoints (the export, its curve, its model card).
EXPORT_FILES = (WEIGHTS_FILE, CONFIG_FILE, "curve.csv", "curve.png", "README.md")
VECTORS = ("sync", "async")


@dataclasses.dataclass(frozen=True)
class HorizonTrainConfig:
    """The settings of one training run (``geoaac-gym train-horizon``'s options; a rerun
    may change ``timesteps``, ``save_every`` and ``vector`` only)."""

    timesteps: int = 200_000  #: decisions in all (PPO's timesteps), across the sub-envs
    num_envs: int | None = None  #: sub-envs; default one per task
    seed: int = 5000  #: the first run seed (sub-env j: seed + j); PPO's seed
    geometry: bool = True  #: False: the ablation, latency and time features only
    inference_cost: float = 0.01
    success_bonus: float = 1.0
    reward_scale: float = 0.0
    max_task_steps: int | None = None  #: the tasks' episode limit; default each task's
    save_every: int = 10_000  #: checkpoint (and export) every N timesteps
    n_steps: int = 128  #: PPO: decisions per sub-env per rollout
    batch_size: int = 256  #: PPO: minibatch
    n_epochs: int = 10  #: PPO: passes over a rollout
    learning_rate: float = 3e-4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    ent_coef: float = 0.01  #: keeps the 16 horizons explored
    clip_range: float = 0.2
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "tanh"
    vector: str = "sync"  #: SB3's DummyVecEnv ("sync") or SubprocVecEnv ("async")

    def __post_init__(self) -> None:
        for name in ("timesteps", "save_every", "n_steps", "batch_size", "n_epochs"):
            check_int(getattr(self, name), name, low=1)
        check_int(self.seed, "seed")
        if self.num_envs is not None:
            check_int(self.num_envs, "num_envs", low=1)
        if self.max_task_steps is not None:
            check_int(self.max_task_steps, "max_task_steps", low=1)
        for name in ("inference_cost", "success_bonus", "reward_scale", "ent_coef"):
            check_number(getattr(self, name), name, 0.0)
        for name in ("learning_rate", "clip_range"):
            check_number(getattr(self, name), name, 0.0, strict=True)
        for name in ("gamma", "gae_lambda"):
            value = check_number(getattr(self, name), name, 0.0)
            if value > 1:
                raise ValueError(f"{name} must be in [0, 1], got {value!r}")
        if not self.hidden:
            raise ValueError("hidden must hold at least one layer width, got ()")
        object.__setattr__(
            self, "hidden", tuple(check_int(w, "hidden", low=1) for w in self.hidden)
        )
        check_choice(self.activation, "activation", sorted(ACTIVATIONS))
        check_choice(self.vector, "vector", VECTORS)

    def run_settings(self) -> dict[str, Any]:
        """What a resumed run must share with the run it continues (all but the length)."""
        settings = dataclasses.asdict(self)
        for name in ("timesteps", "save_every", "vector"):
            settings.pop(name)
        settings["hidden"] = list(self.hidden)
        return settings


def check_training_seeds(seed: int, num_envs: int) -> range:
    """The run seeds ``seed .. seed + num_envs - 1``; a ``ValueError`` if any is an
    evaluation seed (:data:`EVALUATION_SEEDS`)."""
    seeds = range(seed, seed + num_envs)
    low, high = EVALUATION_SEEDS.start, EVALUATION_SEEDS.stop - 1
    if seeds.start <= high and seeds.stop - 1 >= low:
        raise ValueError(
            f"seed {seed}: the training run seeds {seeds.start}..{seeds.stop - 1} (one per "
            f"sub-env) overlap the evaluation seeds {low}-{high}; train on tuning seeds, e.g. "
            "the default 5000"
        )
    return seeds


# --- the vector env -------------------------------------------------------------------------


def _make_env(task: str, policy: str, config: HorizonTrainConfig) -> HorizonSelectionEnv:
    """One sub-env (in its worker with ``vector="async"``): one torch thread per process."""
    import torch

    from geoaac_gym.harness.horizon_env import HorizonSelectionEnv

    torch.set_num_threads(1)
    return HorizonSelectionEnv(
        task,
        policy,
        geometry=config.geometry,
        inference_cost=config.inference_cost,
        success_bonus=config.success_bonus,
        reward_scale=config.reward_scale,
        max_task_steps=config.max_task_steps,
    )


def _vector_env(tasks: Sequence[str], policy: str, config: HorizonTrainConfig, n: int) -> VecEnv:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    fns: list[Callable[[], Any]] = [
        functools.partial(_make_env, tasks[j % len(tasks)], policy, config) for j in range(n)
    ]
    if config.vector == "sync":
        return VecMonitor(DummyVecEnv(fns))
    return VecMonitor(SubprocVecEnv(fns, start_method=start_method()))


# --- the curve and the model card ------------------------------------------------------------


class _Curve:
    """The episodes that end in each rollout, summarised in one row of ``curve.csv``."""

    def __init__(self, num_envs: int, rows: list[dict[str, Any]], seconds: float) -> None:
        self.rows, self.offset = list(rows), seconds
        self.episodes = rows[-1]["episodes"] if rows else 0
        self.returns = np.zeros(num_envs)
        self.horizons = [0] * num_envs
        self.ended: list[tuple[bool, int, float, float]] = []  # success, inferences, h, return

    def step(self, rewards: np.ndarray, dones: np.ndarray, infos: Sequence[dict[str, Any]]) -> None:
        """Account one vector step: each sub-env's reward, whether its episode ended, its info."""
        self.returns += np.asarray(rewards, dtype=np.float64)
        for j, info in enumerate(infos):
            self.horizons[j] += int(info.get("horizon", 0))
            if dones[j]:
                inferences = int(info.get("inferences", 0))
                mean_h = self.horizons[j] / inferences if inferences else math.nan
                self.ended.append(
                    (bool(info.get("is_success", False)), inferences, mean_h, self.returns[j])
                )
                self.returns[j], self.horizons[j] = 0.0, 0

    def row(self, timesteps: int, seconds: float) -> dict[str, Any] | None:
        """The row of the episodes ended since the last row (``None`` if none ended)."""
        if not self.ended:
            return None
        success, inferences, horizons, returns = (
            np.array(c, dtype=float) for c in zip(*self.ended, strict=True)
        )
        self.episodes += len(self.ended)
        self.ended = []
        row = {
            "timesteps": int(timesteps),
            "episodes": int(self.episodes),
            "success_rate": round(float(success.mean()), 4),
            "mean_inferences": round(float(inferences.mean()), 3),
            "mean_horizon": round(float(np.nanmean(horizons)), 3),
            "mean_return": round(float(returns.mean()), 4),
            "seconds": round(self.offset + seconds, 1),
        }
        self.rows.append(row)
        return row


def _write_curve(out: Path, rows: list[dict[str, Any]]) -> None:
    """``curve.csv`` and, with rows, ``curve.png``."""
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=CURVE_FIELDS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(out / "curve.csv", text.getvalue())
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["timesteps"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    for ax, key, title in zip(
        axes,
        ("success_rate", "mean_inferences", "mean_horizon"),
        ("success rate", "inferences per episode", "mean horizon"),
        strict=True,
    ):
        ax.plot(steps, [r[key] for r in rows], lw=1.2)
        ax.set_xlabel("timesteps (decisions)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out / "curve.png", buffer.getvalue())


def _model_card(meta: dict[str, Any]) -> str:
    """The export's README.md: what it is, the data, the command, the time, the settings."""
    data, settings = meta["data"], meta["settings"]
    last = meta["curve"][-1] if meta["curve"] else None
    seeds = data["run_seeds"]
    lines = [
        f"# Learned horizon rule `{meta['name']}`",
        "",
        "A horizon rule trained with Stable-Baselines3 PPO in `geoaac_gym/HorizonSelection-v0` "
        "(`geoaac-gym train-horizon`) and exported to NumPy: use it as the selector "
        f"`learned[path=<this folder>]`. Files: `{WEIGHTS_FILE}` (float32 MLP), `{CONFIG_FILE}` "
        "(architecture, features, this metadata), `curve.csv` / `curve.png` (per rollout). "
        f"`{CHECKPOINT_DIR}/` holds SB3's resumable checkpoints (pickles): not part of the export, "
        "never commit it. Docs: docs/learned.md.",
        "",
        "## Data",
        "",
        f"- policy: `{data['policy']}`; chunk size H = {meta['chunk_size']}",
        f"- tasks ({len(data['tasks'])}): " + ", ".join(f"`{t}`" for t in data["tasks"]),
        f"- sub-envs: {data['num_envs']}, run seeds {seeds[0]}..{seeds[-1]} (tuning seeds; "
        f"episode i of run s resets with episode_seed(s, i)); episodes started per sub-env: "
        f"{data['episodes']}",
        f"- features: {'geometry, latency and time' if settings['geometry'] else 'latency and time only (no geometry)'} "
        f"({feature_size(meta['chunk_size'])} inputs)",
        f"- reward: success bonus {settings['success_bonus']}, inference cost "
        f"{settings['inference_cost']} per decision, task reward x {settings['reward_scale']}",
        "",
        "## Training",
        "",
        f"- timesteps (decisions): {meta['timesteps']}; wall time {meta['seconds']:.0f} s",
        f"- PPO: n_steps {settings['n_steps']}, batch {settings['batch_size']}, epochs "
        f"{settings['n_epochs']}, lr {settings['learning_rate']}, gamma {settings['gamma']}, "
        f"gae_lambda {settings['gae_lambda']}, ent_coef {settings['ent_coef']}, clip "
        f"{settings['clip_range']}; MLP {settings['hidden']} {settings['activation']}",
        f"- versions: stable-baselines3 {meta['versions']['stable_baselines3']}, torch "
        f"{meta['versions']['torch']}, geoaac-gym {meta['versions']['geoaac_gym']}",
        "- command(s):",
        "",
        *(f"      {c}" for c in meta["commands"]),
        "",
        "## Training curve",
        "",
        "![curve](curve.png)",
        "",
    ]
    if last is not None:
        lines += [
            f"Last rollout (at {last['timesteps']} timesteps, {last['episodes']} episodes so far): "
            f"success rate {last['success_rate']}, {last['mean_inferences']} inferences per "
            f"episode, mean horizon {last['mean_horizon']} (training episodes, stochastic "
            "actions; not an evaluation).",
            "",
        ]
    return "\n".join(lines)


# --- training ----------------------------------------------------------------------------------


def _callback(curve: _Curve, bar: Progress, target: int, started: float) -> BaseCallback:
    from stable_baselines3.common.callbacks import BaseCallback

    class _Track(BaseCallback):
        def _on_step(self) -> bool:
            curve.step(self.locals["rewards"], self.locals["dones"], self.locals["infos"])
            done = min(self.model.num_timesteps, target) - bar.n
            if done > 0:
                bar.update(done)
            return True

        def _on_rollout_end(self) -> None:
            row = curve.row(self.model.num_timesteps, time.perf_counter() - started)
            if row is not None:
                bar.set_postfix(
                    f"success {row['success_rate']:.2f}, {row['mean_inferences']:.1f} inf/ep"
                )

    return _Track()


@dataclasses.dataclass
class _Training:
    """A training run: what it trains on, and the checkpoint it continues (if any)."""

    out: Path
    policy: str
    tasks: list[str]
    config: HorizonTrainConfig
    seeds: range  #: the run seeds, one per sub-env
    state: dict[str, Any]  #: the state of the checkpoint it continues (empty lists if none)
    checkpoint: Path | None = None  #: the SB3 zip it continues

    @property
    def num_envs(self) -> int:
        return len(self.seeds)

    @property
    def settings(self) -> dict[str, Any]:
        """What a resumed run must share with the run it continues."""
        return {
            **self.config.run_settings(),
            "num_envs": self.num_envs,
            "tasks": self.tasks,
            "policy": self.policy,
        }


#: How a refused resume names the settings that are not ``--field-name`` options.
_SETTING_OPTIONS = {"geometry": "--no-geometry: geometry", "tasks": "--task"}


def train_horizon(
    policy: str,
    tasks: Sequence[str],
    out: str | Path,
    config: HorizonTrainConfig = HorizonTrainConfig(),
    *,
    overwrite: bool = False,
    progress: bool = True,
    command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Train a horizon rule on ``tasks`` and export it to ``out``; returns the export's
    training metadata.

    Args:
        policy: the chunk policy, a name for :func:`geoaac_gym.policies.load` (every sub-env
            loads its own).
        tasks: the tasks (at most ``config.num_envs``).
        out: the run directory; a training run there is continued from its latest checkpoint.
        config: the settings.
        overwrite: delete the checkpoints and export in ``out`` and start over.
        progress: show a progress bar.
        command: the command recorded in the model card.

    Raises:
        ValueError: a bad setting, an evaluation seed, or a run in ``out`` with other
            settings (naming each).
    """
    run = _new_training(policy, tasks, Path(out), config)
    _open_checkpoint(run, overwrite)
    vec = _vector_env(run.tasks, policy, config, run.num_envs)
    try:
        return _learn(run, _ppo_model(run, vec), vec, progress, command)
    finally:
        vec.close()


def _new_training(
    policy: str, tasks: Sequence[str], out: Path, config: HorizonTrainConfig
) -> _Training:
    """The run of ``tasks`` (each once) with its sub-envs' run seeds, checked: a sub-env per
    task at least, tuning seeds only (:func:`check_training_seeds`)."""
    tasks = list(dict.fromkeys(tasks))
    if not tasks:
        raise ValueError("tasks must name at least one task")
    num_envs = len(tasks) if config.num_envs is None else config.num_envs
    if num_envs < len(tasks):
        raise ValueError(
            f"num_envs must be at least the number of tasks ({len(tasks)}: one sub-env per "
            f"task at least), got {num_envs}"
        )
    seeds = check_training_seeds(config.seed, num_envs)
    state: dict[str, Any] = {"curve": [], "seconds": 0.0, "commands": [], "episodes": None}
    return _Training(out, policy, tasks, config, seeds, state)


def _open_checkpoint(run: _Training, overwrite: bool) -> None:
    """Continue the latest checkpoint of ``run.out`` (its settings must be the run's), or,
    with ``overwrite``, delete the checkpoints and the export there (nothing else)."""
    out = run.out
    if overwrite:
        for path in (out / CHECKPOINT_DIR).glob("ppo_*"):
            path.unlink()
        for name in EXPORT_FILES:
            (out / name).unlink(missing_ok=True)
        return
    previous = latest_checkpoint(out)
    if previous is None:
        return
    path, state = previous
    changes = changed_settings(state["settings"], run.settings, _SETTING_OPTIONS)
    if changes:
        raise ValueError(
            f"{out} holds a training run with other settings: {changes}; rerun with the same "
            "options to resume it, or pass --overwrite to start over"
        )
    run.checkpoint, run.state = path, state


def _ppo_model(run: _Training, vec: VecEnv) -> PPO:
    """A new PPO model on ``vec``, or the checkpoint's, reseeded from ``seed + timesteps``
    and with each sub-env at its next episode."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    config = run.config
    if run.checkpoint is not None:
        model = PPO.load(run.checkpoint, env=vec, device="cpu")
        set_random_seed(config.seed + model.num_timesteps)
        vec.seed(config.seed)
        vec.set_options([{"episode": e + 1} for e in run.state["episodes"]])
        return model
    activation = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[config.activation]
    return PPO(
        "MlpPolicy",
        vec,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        learning_rate=config.learning_rate,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        ent_coef=config.ent_coef,
        clip_range=config.clip_range,
        seed=config.seed,
        device="cpu",
        verbose=0,
        policy_kwargs={"net_arch": list(config.hidden), "activation_fn": activation},
    )


def _learn(
    run: _Training, model: PPO, vec: VecEnv, progress: bool, command: Sequence[str] | None
) -> dict[str, Any]:
    """Train up to ``config.timesteps``, saving every ``save_every`` timesteps and at the
    end (:func:`_save`); returns the last save's metadata."""
    config, state = run.config, run.state
    commands = [*state["commands"], " ".join(command or [])]
    curve = _Curve(run.num_envs, state["curve"], state["seconds"])
    started = time.perf_counter()
    done = min(model.num_timesteps, config.timesteps)
    with Progress(
        config.timesteps, "train-horizon", done=done, unit="step", enabled=progress
    ) as bar:
        say_resuming(bar)
        callback = _callback(curve, bar, config.timesteps, started)
        while True:
            remaining = config.timesteps - model.num_timesteps
            if remaining > 0:
                chunk = min(config.save_every, remaining)
                model.learn(chunk, callback=callback, reset_num_timesteps=False)
            seconds = round(state["seconds"] + time.perf_counter() - started, 1)
            meta = _save(run, model, vec, curve.rows, commands, seconds)
            if model.num_timesteps >= config.timesteps:
                return meta


def _save(
    run: _Training,
    model: PPO,
    vec: VecEnv,
    curve: list[dict[str, Any]],
    commands: list[str],
    seconds: float,
) -> dict[str, Any]:
    """Write the export (checked against SB3), its curve and model card, then the
    checkpoint; returns the export's training metadata (with the curve)."""
    import stable_baselines3
    import torch

    import geoaac_gym

    chunk_size = int(vec.get_attr("chunk_size")[0])
    limits = sorted(set(vec.get_attr("max_steps")))
    meta = {
        "name": run.out.resolve().name,
        "chunk_size": chunk_size,
        "timesteps": int(model.num_timesteps),
        "seconds": seconds,
        "settings": run.settings,
        "data": {
            "policy": run.policy,
            "tasks": run.tasks,
            "num_envs": run.num_envs,
            "run_seeds": [run.seeds.start, run.seeds.stop - 1],
            "episodes": [int(e) + 1 for e in vec.get_attr("episode")],
        },
        "curve": curve,
        "commands": commands,
        "versions": {
            "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__,
            "geoaac_gym": geoaac_gym.__version__,
        },
    }
    check_obs = getattr(model.rollout_buffer, "observations", None)
    export_policy(
        model,
        run.out,
        chunk_size=chunk_size,
        geometry_features=run.config.geometry,
        max_episode_steps=limits[0] if len(limits) == 1 else None,
        training={k: v for k, v in meta.items() if k != "curve"},
        check_obs=None if check_obs is None else check_obs[: run.config.n_steps],
    )
    _write_curve(run.out, curve)
    atomic_write_text(run.out / "README.md", _model_card(meta))
    episodes = [int(e) for e in vec.get_attr("episode")]
    checkpoint = {"timesteps": meta["timesteps"], "seconds": seconds, "settings": run.settings}
    checkpoint |= {"curve": curve, "commands": commands, "episodes": episodes}
    save_checkpoint(model, run.out, {**run.state, **checkpoint})
    return meta
