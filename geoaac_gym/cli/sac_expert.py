"""``geoaac-gym train-sac-expert``: the command line of :mod:`geoaac_gym.envs.train_sac_expert`."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import add_command_parser, add_run_options, set_command
from geoaac_gym.envs.experts import DATA_DIR
from geoaac_gym.envs.train_sac_expert import (
    DEFAULT_LEARNING_STARTS,
    SUCCESS_THRESHOLDS,
    PrintProgress,
    save_expert,
)
from geoaac_gym.utils.validation import check_int

_DESCRIPTION = """\
Train a Stable-Baselines3 SAC expert for Reacher-v5 or Pusher-v5 and export its deterministic
actor: float32 NumPy weights in OUT/sac_<env>.npz, checked against SB3 before saving, and
OUT/sac_<env>.json (architecture, training steps, seed, wall time, the evaluation over
seeded episodes, the success criterion, reference observation/action pairs). That is what
the mujoco experts of geoaac_gym.envs.experts run, with no torch and no SB3.

SB3's own .zip checkpoint holds pickles: it goes only to --ckpt-dir, with the replay buffer,
so that --resume can continue a run; it is never meant to be committed. Every --save-every
steps both are saved and the actor exported. Details: envs/EXPERTS.md."""

#: Where SB3's own checkpoint (pickles) and replay buffer go: never the repository.
CKPT_DIR = Path("/tmp/geoaac_sac")
HYPERPARAMETERS = (
    "SB3 SAC defaults (lr 3e-4, batch 256, buffer 1e6, gamma 0.99, tau 0.005, auto entropy), "
    "net_arch [256, 256]"
)


def add_train_sac_expert_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``train-sac-expert`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "train-sac-expert", _DESCRIPTION)
    p.add_argument("--env", required=True, choices=sorted(SUCCESS_THRESHOLDS), help="the task")
    p.add_argument("--steps", type=int, required=True, metavar="N", help="total training steps")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="the seed (default 0)")
    add_run_options(
        p, out=DATA_DIR, out_metavar="DIR", quiet=None, threads=1,
        out_help="where sac_<env>.npz and sac_<env>.json go",
    )  # fmt: skip
    p.add_argument(
        "--ckpt-dir", type=Path, default=CKPT_DIR, metavar="DIR",
        help=f"SB3's checkpoint and replay buffer, for --resume (default {CKPT_DIR})",
    )  # fmt: skip
    p.add_argument(
        "--resume", action="store_true", help="continue from <ckpt-dir>/<env>.zip + buffer"
    )
    p.add_argument(
        "--save-every", type=int, default=25000, metavar="N",
        help="checkpoint + export period (default 25000)",
    )  # fmt: skip
    p.add_argument(
        "--eval-episodes", type=int, default=50, metavar="N",
        help="episodes of each export's evaluation (default 50)",
    )  # fmt: skip
    p.add_argument(
        "--learning-starts", type=int, default=None, metavar="N",
        help="SAC's learning_starts (default: "
        + ", ".join(f"{env} {n}" for env, n in DEFAULT_LEARNING_STARTS.items())
        + ")",
    )  # fmt: skip
    return set_command(p, _train_sac_expert)


def _train_sac_expert(args: argparse.Namespace) -> int:
    for name in ("steps", "save_every", "eval_episodes"):
        check_int(getattr(args, name), "--" + name.replace("_", "-"), 1)
    if args.learning_starts is not None:
        check_int(args.learning_starts, "--learning-starts", 0)
    import gymnasium as gym
    from stable_baselines3 import SAC

    env_id, ckpt_dir = args.env, Path(args.ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    zip_path = ckpt_dir / f"{env_id}.zip"
    buf_path = ckpt_dir / f"{env_id}_buffer.pkl"
    meta_path = ckpt_dir / f"{env_id}_meta.json"

    env = gym.make(env_id)
    prev_wall, prev_commands = 0.0, []
    if args.resume:
        model = SAC.load(zip_path, env=env, seed=args.seed)
        model.load_replay_buffer(buf_path)
        prev = json.loads(meta_path.read_text())
        prev_wall = prev["wall_time_s"]
        prev_commands = prev.get("commands", [prev.get("command", "")])
        print(f"resumed {zip_path} at {model.num_timesteps} steps", flush=True)
    else:
        ls = args.learning_starts or DEFAULT_LEARNING_STARTS[env_id]
        model = SAC("MlpPolicy", env, seed=args.seed, learning_starts=ls, verbose=0)
    callback = PrintProgress(args.steps)
    command = " ".join(command_line(args))
    t0 = time.time()
    while model.num_timesteps < args.steps:
        chunk = min(args.save_every, args.steps - model.num_timesteps)
        model.learn(chunk, callback=callback, reset_num_timesteps=False)
        model.save(zip_path)
        model.save_replay_buffer(buf_path)
        meta = {
            "training_steps": int(model.num_timesteps),
            "seed": args.seed,
            "wall_time_s": round(prev_wall + time.time() - t0, 1),
            "learning_starts": int(model.learning_starts),
            "hyperparameters": HYPERPARAMETERS,
            "torch_threads": args.threads,
            "commands": [*prev_commands, command],
        }
        meta_path.write_text(json.dumps(meta))
        save_expert(model, env_id, Path(args.out), meta, args.eval_episodes)
    return 0
