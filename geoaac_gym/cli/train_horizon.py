"""``geoaac-gym train-horizon``: the command line of :mod:`geoaac_gym.harness.train_horizon`."""

from __future__ import annotations

import argparse

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    REQUIRED,
    Subparsers,
    add_command_parser,
    add_dataclass_options,
    add_policy_option,
    add_run_options,
    add_task_options,
    check_out,
    config_from_args,
    resolve_task_options,
    set_command,
)
from geoaac_gym.harness.train_horizon import VECTORS, HorizonTrainConfig, train_horizon
from geoaac_gym.utils.progress import plural

_DESCRIPTION = """\
Why PPO: the action (the horizon) is discrete, Discrete(H), which rules out SAC, TD3 and
DDPG in SB3; of the discrete-action algorithms PPO is on-policy, so it learns from the
rollouts of many envs stepped side by side (a vector env, one task per sub-env) without
a replay buffer of stale decisions, and it is the least sensitive to its hyperparameters
(DQN needs an exploration schedule and a target network tuned per problem; A2C is PPO
without the clipped surrogate, and less stable). The network is SB3's default MLP (two
hidden layers of 64, tanh), small enough to run in NumPy at every decision.

What it does:

* **data**: one HorizonSelectionEnv per sub-env, sub-env j on task tasks[j % len(tasks)]
  (so num_envs >= len(tasks): every task trains), run seed seed + j (episode i of it:
  episode_seed (seed + j, i)). Tuning seeds only: the run seeds must lie outside the
  evaluation seeds EVALUATION_SEEDS (1000-1999, the study's run seed 1000); the default
  is 5000, the study's tuning seed.
* **checkpoints** every save_every timesteps (decisions) in OUT/checkpoints/ (the newest
  two are kept): SB3's ppo_<timesteps>.zip (weights and optimizer; **it holds pickles:
  never commit it**) and ppo_<timesteps>.json (how far each sub-env's episodes got, the
  curve, the wall time, the commands). Rerunning the same command continues from the
  latest: the step count, the weights, the optimizer, each sub-env at its next episode;
  torch and NumPy are reseeded from seed + timesteps, so a resumed run is reproducible
  (not bit-identical to one that never stopped: the sampling RNG's state is not saved).
  The rerun may train for more --timesteps (the total) or change --save-every, --vector
  or --threads; another value of any other option is refused. --overwrite starts over.
* **the export**, rewritten at every checkpoint, in OUT: model.safetensors + config.json
  (save_export; checked against SB3's deterministic predict before it is written),
  curve.csv and curve.png (success rate, inferences and horizon per rollout), and the
  model card README.md (data, command, time, settings). Nothing of it needs SB3, torch
  or pickle."""

#: Help of the options derived from :class:`HorizonTrainConfig`.
CONFIG_HELP = {
    "timesteps": "decisions to train for, across the sub-envs (a resumed run: the total)",
    "num_envs": "sub-envs stepped side by side, sub-env j on task j mod the number of tasks "
    "(default one per task)",
    "seed": "the first run seed (sub-env j: N + j; never in the evaluation seeds 1000-1999)",
    "geometry": "drop the geometry features: latency and time only (the ablation)",
    "inference_cost": "reward cost of each decision (one inference)",
    "success_bonus": "reward of the episode's first success",
    "reward_scale": "weight of the task's own reward (off by default: episodes stop at success)",
    "max_task_steps": "the tasks' episode limit in control steps (default each task's)",
    "save_every": "checkpoint and export every N timesteps",
    "n_steps": "PPO: decisions per sub-env per rollout",
    "batch_size": "PPO: minibatch size",
    "n_epochs": "PPO: passes over each rollout",
    "learning_rate": "PPO: Adam learning rate",
    "gamma": "PPO: discount per decision",
    "gae_lambda": "PPO: GAE lambda",
    "ent_coef": "PPO: entropy bonus",
    "clip_range": "PPO: clip range of the surrogate",
    "hidden": "hidden layer widths of the MLP",
    "activation": "activation of the hidden layers",
    "vector": "SB3's DummyVecEnv (sync: one process) or SubprocVecEnv (async: one per sub-env)",
}


def add_train_horizon_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``train-horizon`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "train-horizon", _DESCRIPTION)
    add_policy_option(p)
    add_task_options(
        p, task_help="a task (repeatable), with its latency suffix, e.g. metaworld/push-v3@async-4"
    )
    add_run_options(
        p,
        out=REQUIRED,
        out_metavar="DIR",
        out_help="the run directory: the export, its model card and curve, checkpoints/",
        quiet=None,
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="deprecated and ignored: rerunning the same command resumes the run in DIR",
    )
    config = p.add_argument_group("training")
    add_dataclass_options(
        config,
        HorizonTrainConfig,
        help=CONFIG_HELP,
        choices={"activation": ("tanh", "relu"), "vector": VECTORS},
        metavar={
            "inference_cost": "C",
            "success_bonus": "B",
            "reward_scale": "W",
            "learning_rate": "LR",
            "gamma": "G",
            "gae_lambda": "L",
            "ent_coef": "C",
            "clip_range": "E",
        },
    )
    run = p.add_argument_group("run")
    add_run_options(
        run,
        threads=1,
        threads_note="; each sub-env process uses one",
        overwrite="start over, deleting DIR's checkpoints and export, instead of resuming",
    )
    return set_command(
        p,
        _train_horizon,
        saved="the export and a checkpoint of the last save (every --save-every {save_every} "
        "timesteps) are in {out}",
    )


def _train_horizon(args: argparse.Namespace) -> int:
    config = config_from_args(HorizonTrainConfig, args)
    check_out(args.out)
    tasks = resolve_task_options(args.suite, args.task)
    if not tasks:
        raise ValueError("name the tasks to train on: --suite SUITE or --task TASK")
    meta = train_horizon(
        args.policy,
        tasks,
        args.out,
        config,
        overwrite=args.overwrite,
        progress=not args.quiet,
        command=command_line(args),
    )
    last = meta["curve"][-1] if meta["curve"] else None
    summary = f"trained {plural(meta['timesteps'], 'timestep')} in {meta['seconds']:.0f} s"
    if last is not None:
        summary += (
            f"; last rollout: success {last['success_rate']:.2f}, "
            f"{last['mean_inferences']:.1f} inferences per episode"
        )
    print(f"{summary}; -> {args.out} (selector learned[path={args.out}])")
    return 0
