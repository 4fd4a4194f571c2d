"""Train a horizon rule with Stable-Baselines3 PPO in ``HorizonSelectionEnv`` and export it
for the ``learned[path=DIR]`` selector.

Why PPO: the action (the horizon) is discrete, ``Discrete(H)``, which rules out SAC, TD3 and
DDPG in SB3; of the discrete-action algorithms PPO is on-policy, so it learns from the
rollouts of many envs stepped side by side (a vector env, one task per sub-env) without a
replay buffer of stale decisions, and it is the least sensitive to its hyperparameters
(DQN needs an exploration schedule and a target network tuned per problem; A2C is PPO
without the clipped surrogate, and less stable). The network is SB3's default MLP (two
hidden layers of 64, tanh), small enough to run in NumPy at every decision.

What it does:

* **data**: one :class:`HorizonSelectionEnv` per sub-env, sub-env j on task ``tasks[j %
  len(tasks)]`` (so ``num_envs >= len(tasks)``: every task trains), run seed ``seed + j``
  (episode i of it: :func:`~geoaac_gym.seeding.episode_seed` ``(seed + j, i)``). Tuning seeds
  only: the run seeds must lie outside the evaluation seeds :data:`EVALUATION_SEEDS`
  (1000-1999, the study's run seed 1000); the default is 5000, the study's tuning seed.
* **checkpoints** every ``save_every`` timesteps (decisions) in ``OUT/checkpoints/`` (the
  newest two are kept): SB3's
  ``ppo_<timesteps>.zip`` (weights and optimizer; **it holds pickles: never commit it**) and
  ``ppo_<timesteps>.json`` (how far each sub-env's episodes got, the curve, the wall time,
  the commands). ``resume=True`` continues from the latest: the step count, the weights,
  the optimizer, each sub-env at its next episode; torch and NumPy are reseeded from
  ``seed + timesteps``, so a resumed run is reproducible (not bit-identical to one that
  never stopped: the sampling RNG's state is not saved).
* **the export**, rewritten at every checkpoint, in ``OUT``: ``model.safetensors`` +
  ``config.json`` (:func:`~geoaac_gym.selectors.learned.save_export`; checked against SB3's
  deterministic ``predict`` before it is written), ``curve.csv`` and ``curve.png`` (success
  rate, inferences and horizon per rollout), and the model card ``README.md`` (data, command,
  time, settings). Nothing of it needs SB3, torch or pickle.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import multiprocessing
import re
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoaac_gym.selectors.learned import (
    ACTIVATIONS,
    CONFIG_FILE,
    WEIGHTS_FILE,
    feature_size,
    load_export,
    save_export,
)
from geoaac_gym.utils.io_utils import atomic_write, atomic_write_text, write_json
from geoaac_gym.utils.progress import Progress, plural
from geoaac_gym.utils.validation import check_choice, check_int, check_number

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
#: Where SB3's checkpoints (pickles) go, inside the run directory.
CHECKPOINT_DIR = "checkpoints"
#: The columns of ``curve.csv``: one row per PPO rollout.
CURVE_FIELDS = (
    "timesteps", "episodes", "success_rate", "mean_inferences", "mean_horizon",
    "mean_return", "seconds",
)  # fmt: skip
#: What a run writes next to its checkpoints (the export, its curve, its model card).
EXPORT_FILES = (WEIGHTS_FILE, CONFIG_FILE, "curve.csv", "curve.png", "README.md")
VECTORS = ("sync", "async")
_CHECKPOINT = re.compile(r"ppo_(\d+)\.zip")


@dataclasses.dataclass(frozen=True)
class HorizonTrainConfig:
    """The settings of one training run (``geoaac-gym train-horizon``'s options)."""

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


def _make_env(task: str, policy: Any, config: HorizonTrainConfig) -> Any:
    """One sub-env (in its worker with ``vector="async"``): one torch thread per process."""
    import torch

    from geoaac_gym.harness.horizon_env import HorizonSelectionEnv

    torch.set_num_threads(1)
    return HorizonSelectionEnv(
        task, policy, geometry=config.geometry, inference_cost=config.inference_cost,
        success_bonus=config.success_bonus, reward_scale=config.reward_scale,
        max_task_steps=config.max_task_steps,
    )  # fmt: skip


def _vector_env(tasks: Sequence[str], policy: Any, config: HorizonTrainConfig, n: int) -> Any:
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecMonitor

    fns = [functools.partial(_make_env, tasks[j % len(tasks)], policy, config) for j in range(n)]
    if config.vector == "sync":
        return VecMonitor(DummyVecEnv(fns))
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    return VecMonitor(SubprocVecEnv(fns, start_method=method))


# --- the export -----------------------------------------------------------------------------


def policy_layers(model: Any) -> tuple[list[tuple[np.ndarray, np.ndarray]], str]:
    """The actor of an SB3 PPO ``MlpPolicy`` as float32 (W, b) layers and its activation:
    ``mlp_extractor.policy_net`` (Linear + activation) then ``action_net`` (the logits)."""
    import torch.nn as nn

    policy = model.policy
    if type(policy.features_extractor).__name__ != "FlattenExtractor":
        raise TypeError("only the MlpPolicy with a FlattenExtractor (Box observations) is exported")
    activation = policy.activation_fn.__name__.lower()
    if activation not in ACTIVATIONS:
        raise TypeError(
            f"activation {policy.activation_fn.__name__} is not one of {sorted(ACTIVATIONS)}"
        )
    linears = []
    for module in policy.mlp_extractor.policy_net:
        if isinstance(module, nn.Linear):
            linears.append(module)
        elif type(module) is not policy.activation_fn:
            raise TypeError(
                f"unexpected layer {module!r} (only Linear + {activation} are exported)"
            )
    linears.append(policy.action_net)

    def arrays(linear: Any) -> tuple[np.ndarray, np.ndarray]:
        weight = linear.weight.detach().cpu().numpy().astype(np.float32)
        return weight, linear.bias.detach().cpu().numpy().astype(np.float32)

    return [arrays(linear) for linear in linears], activation


def export_policy(
    model: Any,
    out: Path,
    *,
    chunk_size: int,
    geometry_features: bool,
    max_episode_steps: int | None,
    training: dict[str, Any],
    check_obs: np.ndarray | None = None,
) -> dict[str, Any]:
    """Write the export of ``model`` to ``out`` after checking, on ``check_obs`` (and 256
    uniform feature vectors), that its NumPy decisions are SB3's deterministic ``predict``
    wherever the top two logits are not within 1e-5; returns the check's numbers."""
    layers, activation = policy_layers(model)
    rng = np.random.default_rng(0)
    size = feature_size(chunk_size)
    obs = rng.random((256, size), dtype=np.float32)
    if check_obs is not None and len(check_obs):
        obs = np.concatenate([np.asarray(check_obs, dtype=np.float32).reshape(-1, size), obs])
    from geoaac_gym.selectors.learned import mlp_logits

    logits = mlp_logits(layers, activation, obs)
    ours = np.argmax(logits, axis=1)
    sb3, _ = model.predict(obs, deterministic=True)
    ranked = np.sort(logits, axis=1)
    clear = ranked[:, -1] - ranked[:, -2] > 1e-5
    disagree = int(np.sum((ours != np.asarray(sb3)) & clear))
    if disagree:
        raise RuntimeError(f"the NumPy export disagrees with SB3's predict on {disagree} inputs")
    check = {"observations": int(len(obs)), "agree": int(np.sum(ours == np.asarray(sb3)))}
    save_export(
        out, layers, chunk_size=chunk_size, geometry_features=geometry_features,
        activation=activation, max_episode_steps=max_episode_steps,
        training={**training, "numpy_vs_sb3": check},
    )  # fmt: skip
    load_export(out)  # what the selector will read
    return check


# --- checkpoints ------------------------------------------------------------------------------


def latest_checkpoint(out: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """The newest checkpoint of run directory ``out`` that has both its files: (the SB3 zip,
    its state), or ``None``."""
    folder = Path(out) / CHECKPOINT_DIR
    found = []
    for path in folder.glob("ppo_*.zip") if folder.is_dir() else ():
        match = _CHECKPOINT.fullmatch(path.name)
        if match and path.with_suffix(".json").is_file():
            found.append((int(match.group(1)), path))
    if not found:
        return None
    path = max(found)[1]
    return path, json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))


#: Checkpoints kept in ``OUT/checkpoints`` (the newest; older ones are deleted).
KEEP_CHECKPOINTS = 2


def _save_checkpoint(model: Any, out: Path, state: dict[str, Any]) -> Path:
    """``ppo_<timesteps>.zip`` then its ``.json``; then the older ones beyond the newest
    :data:`KEEP_CHECKPOINTS` are deleted."""
    folder = out / CHECKPOINT_DIR
    folder.mkdir(parents=True, exist_ok=True)
    zip_path = folder / f"ppo_{model.num_timesteps}.zip"
    buffer = io.BytesIO()
    model.save(buffer)
    atomic_write(zip_path, lambda f: f.write(buffer.getvalue()))
    write_json(zip_path.with_suffix(".json"), state)  # last: a zip without it is not a checkpoint
    steps = sorted(
        int(m.group(1)) for p in folder.glob("ppo_*.zip") if (m := _CHECKPOINT.fullmatch(p.name))
    )
    for old in steps[:-KEEP_CHECKPOINTS]:  # the json first: a zip alone is no checkpoint
        (folder / f"ppo_{old}.json").unlink(missing_ok=True)
        (folder / f"ppo_{old}.zip").unlink(missing_ok=True)
    return zip_path


# --- the curve and the model card ------------------------------------------------------------


class _Curve:
    """The episodes that end in each rollout, summarised in one row of ``curve.csv``."""

    def __init__(self, num_envs: int, rows: list[dict[str, Any]], seconds: float) -> None:
        self.rows, self.offset = list(rows), seconds
        self.episodes = rows[-1]["episodes"] if rows else 0
        self.returns = np.zeros(num_envs)
        self.horizons = [0] * num_envs
        self.ended: list[tuple[bool, int, float, float]] = []  # success, inferences, h, return

    def step(self, rewards: Any, dones: Any, infos: Sequence[dict[str, Any]]) -> None:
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
    atomic_write(out / "curve.png", lambda f: f.write(buffer.getvalue()))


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


def _callback(curve: _Curve, bar: Progress, target: int, started: float) -> Any:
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


def train_horizon(
    policy: str,
    tasks: Sequence[str],
    out: str | Path,
    config: HorizonTrainConfig = HorizonTrainConfig(),
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    command: Sequence[str] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume) a horizon rule on ``tasks`` with the chunk ``policy`` (a name for
    :func:`geoaac_gym.policies.load`: every sub-env loads its own) and export it to ``out``;
    returns the export's training metadata. See the module docstring."""
    import stable_baselines3
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    import geoaac_gym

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
    out = Path(out)
    previous = latest_checkpoint(out)
    if previous is not None and not (resume or overwrite):
        raise ValueError(
            f"{out} holds a training run ({previous[1]['timesteps']} timesteps): pass resume "
            "(--resume) to continue it or overwrite (--overwrite) to start over"
        )
    if resume and previous is None:
        raise ValueError(f"nothing to resume: {out / CHECKPOINT_DIR} holds no checkpoint")
    if overwrite and not resume:  # the old run's checkpoints and export, nothing else
        for path in (out / CHECKPOINT_DIR).glob("ppo_*"):
            path.unlink()
        for name in EXPORT_FILES:
            (out / name).unlink(missing_ok=True)
    settings = {**config.run_settings(), "num_envs": num_envs, "tasks": tasks, "policy": policy}
    state: dict[str, Any] = {"curve": [], "seconds": 0.0, "commands": [], "episodes": None}
    if resume:
        state = previous[1]
        if state["settings"] != settings:
            diff = sorted(k for k in settings if state["settings"].get(k) != settings[k])
            raise ValueError(
                f"resume: these settings differ from the run in {out}: "
                + ", ".join(
                    f"{k} ({state['settings'].get(k)!r} there, {settings[k]!r} now)" for k in diff
                )
            )
    say = log or print
    vec = _vector_env(tasks, policy, config, num_envs)
    try:
        chunk_size = vec.get_attr("chunk_size")[0]
        limits = sorted(set(vec.get_attr("max_steps")))
        if resume:
            model = PPO.load(previous[0], env=vec, device="cpu")
            set_random_seed(config.seed + model.num_timesteps)
            vec.seed(config.seed)
            vec.set_options([{"episode": e + 1} for e in state["episodes"]])
            say(f"resuming {previous[0]} at {plural(model.num_timesteps, 'timestep')}")
        else:
            model = PPO(
                "MlpPolicy", vec, n_steps=config.n_steps, batch_size=config.batch_size,
                n_epochs=config.n_epochs, learning_rate=config.learning_rate, gamma=config.gamma,
                gae_lambda=config.gae_lambda, ent_coef=config.ent_coef,
                clip_range=config.clip_range, seed=config.seed, device="cpu", verbose=0,
                policy_kwargs={
                    "net_arch": list(config.hidden),
                    "activation_fn": {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[config.activation],
                },
            )  # fmt: skip
        commands = [*state["commands"], " ".join(command or [])]
        curve = _Curve(num_envs, state["curve"], state["seconds"])
        started = time.perf_counter()
        name = out.resolve().name
        with Progress(
            config.timesteps, "train-horizon", done=min(model.num_timesteps, config.timesteps),
            unit="step", enabled=progress,
        ) as bar:  # fmt: skip
            callback = _callback(curve, bar, config.timesteps, started)
            while True:
                remaining = config.timesteps - model.num_timesteps
                if remaining > 0:
                    model.learn(
                        min(config.save_every, remaining), callback=callback,
                        reset_num_timesteps=False,
                    )  # fmt: skip
                seconds = round(state["seconds"] + time.perf_counter() - started, 1)
                meta = {
                    "name": name,
                    "chunk_size": int(chunk_size),
                    "timesteps": int(model.num_timesteps),
                    "seconds": seconds,
                    "settings": settings,
                    "data": {
                        "policy": policy,
                        "tasks": tasks,
                        "num_envs": num_envs,
                        "run_seeds": [seeds.start, seeds.stop - 1],
                        "episodes": [int(e) + 1 for e in vec.get_attr("episode")],
                    },  # fmt: skip
                    "curve": curve.rows,
                    "commands": commands,
                    "versions": {
                        "stable_baselines3": stable_baselines3.__version__,
                        "torch": torch.__version__,
                        "geoaac_gym": geoaac_gym.__version__,
                    },
                }
                check_obs = getattr(model.rollout_buffer, "observations", None)
                export_policy(
                    model, out, chunk_size=int(chunk_size), geometry_features=config.geometry,
                    max_episode_steps=limits[0] if len(limits) == 1 else None,
                    training={k: v for k, v in meta.items() if k != "curve"},
                    check_obs=None if check_obs is None else check_obs[: config.n_steps],
                )  # fmt: skip
                _write_curve(out, curve.rows)
                atomic_write_text(out / "README.md", _model_card(meta))
                _save_checkpoint(
                    model, out,
                    {**state, "timesteps": int(model.num_timesteps), "seconds": seconds,
                     "settings": settings, "curve": curve.rows, "commands": commands,
                     "episodes": [int(e) for e in vec.get_attr("episode")]},
                )  # fmt: skip
                if model.num_timesteps >= config.timesteps:
                    break
    finally:
        vec.close()
    return meta
