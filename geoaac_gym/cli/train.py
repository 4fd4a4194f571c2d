"""``geoaac-gym train``: the command line of :mod:`geoaac_gym.policies.train`."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

from geoaac_gym.policies import train as train_module
from geoaac_gym.policies.train import (
    TrainConfig,
    train,
)


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``train`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    defaults = TrainConfig()
    p = subparsers.add_parser(
        "train",
        help="train the reference flow-matching policy on collected demonstrations",
        description=train_module.__doc__.split("\n\n")[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--data", required=True, metavar="DIR", help="a `geoaac-gym collect` output directory"
    )
    p.add_argument("--out", required=True, metavar="CKPT", help="the checkpoint directory")
    p.add_argument(
        "--task",
        action="append",
        default=[],
        metavar="TASK",
        help="train on this task of DIR only (repeatable; default all)",
    )
    for field in dataclasses.fields(TrainConfig):
        flag = "--" + field.name.replace("_", "-")
        kind = type(getattr(defaults, field.name))
        p.add_argument(
            flag,
            type=kind,
            default=getattr(defaults, field.name),
            help=f"(default {getattr(defaults, field.name)})",
        )
    p.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: torch's choice)"
    )
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=10,
        help="episodes per task of the final evaluation (0: skip; default 10)",
    )
    p.add_argument(
        "--eval-horizon",
        type=int,
        default=8,
        help="fixed horizon of the final evaluation (default 8)",
    )
    p.add_argument(
        "--eval-seed",
        type=int,
        default=1000,
        help="run seed of the final evaluation (default 1000)",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="start over instead of resuming a run in CKPT"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=lambda args: _main(args, p))
    return p


def _main(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import torch

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        config = TrainConfig(
            **{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)}
        )
    except ValueError as exc:
        parser.error(str(exc))
    if not (Path(args.data) / "manifest.json").exists():
        parser.error(
            f"--data {args.data}: no manifest.json there; is it a `geoaac-gym collect` output?"
        )
    from geoaac_gym.cli import command_line

    command = command_line(args)
    try:
        metadata = train(
            args.data,
            args.out,
            config,
            tasks=args.task,
            overwrite=args.overwrite,
            progress=not args.quiet,
            eval_episodes=args.eval_episodes,
            eval_horizon=args.eval_horizon,
            eval_seed=args.eval_seed,
            command=command,
        )
    except ValueError as exc:
        parser.error(str(exc))
    training = metadata["training"]
    print(
        f"trained {training['step']} steps in {training.get('seconds')} s; final loss {training.get('final_loss')}; -> {args.out}"
    )
    if "evaluation" in metadata:
        ev = metadata["evaluation"]
        print(
            f"{ev['selector']} success over {ev['episodes']} episodes/task: mean {ev['mean_success']:.3f}"
        )
        for task, rate in ev["success"].items():
            print(f"  {task}: {rate:.2f}")
    return 0
