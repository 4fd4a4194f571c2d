"""``geoaac-gym sac_expert``: the command line of :mod:`geoaac_gym.envs.train_sac_expert`."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import gymnasium as gym

from geoaac_gym.envs.train_sac_expert import (
    DEFAULT_LEARNING_STARTS,
    SUCCESS_THRESHOLDS,
    PrintProgress,
    save_expert,
)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True, choices=sorted(SUCCESS_THRESHOLDS))
    p.add_argument("--steps", type=int, required=True, help="total training steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path(__file__).parent / "experts_data")
    p.add_argument("--ckpt-dir", type=Path, default=Path("/tmp/geoaac_sac"))
    p.add_argument(
        "--resume", action="store_true", help="continue from <ckpt-dir>/<env>.zip + buffer"
    )
    p.add_argument("--save-every", type=int, default=25000, help="checkpoint + export period")
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--learning-starts", type=int, default=None)
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    args = p.parse_args(argv)

    import torch
    from stable_baselines3 import SAC

    torch.set_num_threads(args.threads)
    env_id = args.env
    args.ckpt_dir.mkdir(parents=True, exist_ok=True)
    zip_path = args.ckpt_dir / f"{env_id}.zip"
    buf_path = args.ckpt_dir / f"{env_id}_buffer.pkl"
    meta_path = args.ckpt_dir / f"{env_id}_meta.json"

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
    command = "python -m geoaac_gym.envs.train_sac_expert " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    t0 = time.time()

    def meta() -> dict:
        return {
            "training_steps": int(model.num_timesteps),
            "seed": args.seed,
            "wall_time_s": round(prev_wall + time.time() - t0, 1),
            "learning_starts": int(model.learning_starts),
            "hyperparameters": "SB3 SAC defaults (lr 3e-4, batch 256, buffer 1e6, gamma 0.99, "
            "tau 0.005, auto entropy), net_arch [256, 256]",
            "torch_threads": args.threads,
            "commands": [*prev_commands, command],
        }

    while model.num_timesteps < args.steps:
        chunk = min(args.save_every, args.steps - model.num_timesteps)
        model.learn(chunk, callback=callback, reset_num_timesteps=False)
        model.save(zip_path)
        model.save_replay_buffer(buf_path)
        m = meta()
        meta_path.write_text(json.dumps(m))
        save_expert(model, env_id, args.out, m, args.eval_episodes)
    return 0
