"""``geoaac-gym train-sac-expert``: the command line of :mod:`geoaac_gym.envs.train_sac_expert`."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import Subparsers, add_command_parser, add_run_options, set_command
from geoaac_gym.envs.experts import DATA_DIR
from geoaac_gym.envs.train_sac_expert import (
    DEFAULT_LEARNING_STARTS,
    SUCCESS_THRESHOLDS,
    PrintProgress,
    save_expert,
)
from geoaac_gym.utils.progress import JobCount
from geoaac_gym.utils.resume import changed_settings
from geoaac_gym.utils.validation import check_int

if TYPE_CHECKING:
    import gymnasium as gym
    from stable_baselines3 import SAC

_DESCRIPTION = """\
Train a Stable-Baselines3 SAC expert for Reacher-v5 or Pusher-v5 and export its deterministic
actor: float32 NumPy weights in OUT/sac_<env>.npz, checked against SB3 before saving, and
OUT/sac_<env>.json (architecture, training steps, seed, wall time, the evaluation over
seeded episodes, the success criterion, reference observation/action pairs). That is what
the mujoco experts of geoaac_gym.envs.experts run, with no torch and no SB3.

SB3's own .zip checkpoint holds pickles: it goes only to --ckpt-dir, with the replay buffer,
so that rerunning the same command continues the run (--overwrite starts over; another
--seed or --learning-starts is refused); it is never meant to be committed. Every
--save-every steps both are saved and the actor exported. Details: envs/EXPERTS.md."""

#: Where SB3's own checkpoint (pickles) and replay buffer go: never the repository.
CKPT_DIR = Path("/tmp/geoaac_sac")
HYPERPARAMETERS = (
    "SB3 SAC defaults (lr 3e-4, batch 256, buffer 1e6, gamma 0.99, tau 0.005, auto entropy), "
    "net_arch [256, 256]"
)


def add_train_sac_expert_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``train-sac-expert`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "train-sac-expert", _DESCRIPTION)
    p.add_argument("--env", required=True, choices=sorted(SUCCESS_THRESHOLDS), help="the task")
    p.add_argument("--steps", type=int, required=True, metavar="N", help="total training steps")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="the seed (default 0)")
    add_run_options(
        p,
        out=DATA_DIR,
        out_metavar="DIR",
        quiet=None,
        threads=1,
        out_help="where sac_<env>.npz and sac_<env>.json go",
        overwrite="start over instead of resuming the run in --ckpt-dir",
    )
    p.add_argument(
        "--ckpt-dir",
        type=Path,
        default=CKPT_DIR,
        metavar="DIR",
        help=f"SB3's checkpoint and replay buffer, which a rerun resumes from (default {CKPT_DIR})",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="deprecated and ignored: rerunning the same command resumes the run in --ckpt-dir",
    )
    p.add_argument(
        "--save-every",
        type=int,
        default=25000,
        metavar="N",
        help="checkpoint + export period (default 25000)",
    )
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=50,
        metavar="N",
        help="episodes of each export's evaluation (default 50)",
    )
    p.add_argument(
        "--learning-starts",
        type=int,
        default=None,
        metavar="N",
        help="SAC's learning_starts (default: "
        + ", ".join(f"{env} {n}" for env, n in DEFAULT_LEARNING_STARTS.items())
        + ")",
    )
    return set_command(p, _train_sac_expert)


def _train_sac_expert(args: argparse.Namespace) -> int:
    for name in ("steps", "save_every", "eval_episodes"):
        check_int(getattr(args, name), "--" + name.replace("_", "-"), 1)
    if args.learning_starts is not None:
        check_int(args.learning_starts, "--learning-starts", 0)
    import gymnasium as gym

    env_id, ckpt_dir = args.env, Path(args.ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    zip_path = ckpt_dir / f"{env_id}.zip"
    buf_path = ckpt_dir / f"{env_id}_buffer.pkl"
    meta_path = ckpt_dir / f"{env_id}_meta.json"

    env = gym.make(env_id)
    model, prev = _sac_model(args, env, zip_path, buf_path, meta_path)
    prev_wall = prev["wall_time_s"] if prev else 0.0
    prev_commands = prev.get("commands", [prev.get("command", "")]) if prev else []
    resuming = JobCount(args.steps, done=model.num_timesteps, noun="step").resume_line()
    if resuming:
        print(resuming, flush=True)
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


def _sac_model(
    args: argparse.Namespace, env: gym.Env, zip_path: Path, buf_path: Path, meta_path: Path
) -> tuple[SAC, dict[str, Any] | None]:
    """(SAC model, the metadata of the run it continues or None): the run saved in
    ``--ckpt-dir`` (its zip, replay buffer and metadata) unless ``--overwrite``, which
    deletes it; a new model when there is none. A saved run of another ``--seed`` (or
    another ``--learning-starts``, when given) is a ``ValueError`` naming them."""
    from stable_baselines3 import SAC

    learning_starts = args.learning_starts or DEFAULT_LEARNING_STARTS[args.env]
    files = (zip_path, buf_path, meta_path)
    if args.overwrite:
        for path in files:
            path.unlink(missing_ok=True)
    if not all(path.is_file() for path in files):
        model = SAC("MlpPolicy", env, seed=args.seed, learning_starts=learning_starts, verbose=0)
        return model, None
    prev = json.loads(meta_path.read_text())
    wanted = {"seed": args.seed}
    if args.learning_starts is not None:  # else the saved run's
        wanted["learning_starts"] = learning_starts
    changes = changed_settings({k: prev.get(k) for k in wanted}, wanted)
    if changes:
        raise ValueError(
            f"{args.ckpt_dir} holds a {args.env} training run with other settings: {changes}; "
            "rerun with the same options to resume it, or pass --overwrite to start over, or "
            "choose another --ckpt-dir"
        )
    model = SAC.load(zip_path, env=env, seed=args.seed)
    model.load_replay_buffer(buf_path)
    return model, prev
