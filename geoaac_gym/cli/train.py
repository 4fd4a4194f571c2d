"""``geoaac-gym train``: the command line of :mod:`geoaac_gym.policies.train`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    REQUIRED,
    add_command_parser,
    add_dataclass_options,
    add_run_options,
    add_task_options,
    config_from_args,
    set_command,
)
from geoaac_gym.harness.model_card import (
    EVAL_EPISODES,
    EVAL_HORIZON,
    EVAL_SEED,
    training_evaluation,
)
from geoaac_gym.policies import train as train_module
from geoaac_gym.policies.configuration_flow import TIME_SAMPLING
from geoaac_gym.policies.train import TrainConfig, train
from geoaac_gym.utils.progress import plural

#: Help of the options derived from :class:`TrainConfig`.
CONFIG_HELP = {
    "steps": "optimizer steps",
    "batch_size": "chunks per minibatch",
    "lr": "peak learning rate (AdamW)",
    "weight_decay": "AdamW weight decay",
    "warmup_steps": "linear learning-rate warm-up steps, then cosine decay",
    "min_lr_ratio": "the cosine decay ends at this fraction of --lr",
    "grad_clip": "gradient-norm clip",
    "ema_decay": "decay of the averaged (EMA) weights the checkpoint holds",
    "seed": "the training seed (minibatches, noise, flow times, initial weights)",
    "save_every": "write the checkpoint and the training state every N steps",
    "log_every": "log the mean loss of every N steps",
    "chunk_size": "actions per predicted chunk (H)",
    "denoising_steps": "T, Euler steps per generation",
    "d_model": "width of the action transformer",
    "num_layers": "transformer blocks",
    "num_heads": "attention heads per block",
    "ff_mult": "feed-forward width, in multiples of --d-model",
    "obs_hidden": "width of the observation encoder's hidden layer",
    "time_sampling": "how training draws the flow times",
}
#: The final evaluation (``train(eval_episodes=..., ...)``).


def add_train_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``train`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    # the module docstring less its title line: what it reads, how it trains, what it writes
    p = add_command_parser(subparsers, "train", "\n\n".join(train_module.__doc__.split("\n\n")[1:]))
    p.add_argument(
        "--data", required=True, metavar="DIR", help="a `geoaac-gym collect` output directory"
    )
    add_run_options(
        p, out=REQUIRED, out_metavar="CKPT", out_help="the checkpoint directory", quiet=None
    )
    add_task_options(
        p, suites=False, task_help="train on this task of DIR only (repeatable; default all)"
    )
    config = p.add_argument_group("training and the network")
    add_dataclass_options(
        config, TrainConfig, help=CONFIG_HELP, choices={"time_sampling": TIME_SAMPLING}
    )
    final = p.add_argument_group("the final evaluation")
    final.add_argument(
        "--eval-episodes", type=int, default=EVAL_EPISODES, metavar="N",
        help=f"episodes per task (0: skip; default {EVAL_EPISODES})",
    )  # fmt: skip
    final.add_argument(
        "--eval-horizon", type=int, default=EVAL_HORIZON, metavar="H",
        help=f"its fixed horizon (default {EVAL_HORIZON})",
    )  # fmt: skip
    final.add_argument(
        "--eval-seed", type=int, default=EVAL_SEED, metavar="N",
        help=f"its run seed (default {EVAL_SEED})",
    )  # fmt: skip
    run = p.add_argument_group("run")
    add_run_options(run, threads=None, overwrite="start over instead of resuming a run in CKPT")
    return set_command(
        p,
        _train,
        saved="the checkpoint and training state of the last save (every --save-every "
        "{save_every} steps) are in {out}",
    )


def _train(args: argparse.Namespace) -> int:
    config = config_from_args(TrainConfig, args)
    if not (Path(args.data) / "manifest.json").exists():
        raise ValueError(
            f"--data {args.data}: no manifest.json there; is it a `geoaac-gym collect` output?"
        )
    from geoaac_gym.envs.collect import load_demonstrations

    metadata = train(
        load_demonstrations(args.data),
        args.out,
        config,
        source=args.data,
        tasks=args.task,
        overwrite=args.overwrite,
        progress=not args.quiet,
        evaluate_fn=training_evaluation(
            args.eval_episodes, args.eval_horizon, args.eval_seed, verbose=not args.quiet
        ),
        command=command_line(args),
    )
    training = metadata["training"]
    print(
        f"trained {plural(training['step'], 'step')} in {training.get('seconds')} s; "
        f"final loss {training.get('final_loss')}; -> {args.out}"
    )
    if "evaluation" in metadata:
        ev = metadata["evaluation"]
        print(
            f"{ev['selector']} success over {plural(ev['episodes'], 'episode')} per task: "
            f"mean {ev['mean_success']:.3f}"
        )
        for task, rate in ev["success"].items():
            print(f"  {task}: {rate:.2f}")
    return 0
