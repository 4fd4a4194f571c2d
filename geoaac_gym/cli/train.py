"""``geoaac-gym train``: the command line of :mod:`geoaac_gym.policies.train`."""

from __future__ import annotations

import argparse
from pathlib import Path

from geoaac_gym.cli import command_line
from geoaac_gym.cli.common import (
    REQUIRED,
    Subparsers,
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
from geoaac_gym.policies.configuration_flow import TIME_SAMPLING
from geoaac_gym.policies.train import TrainConfig, saved_step, train
from geoaac_gym.utils.progress import plural

_DESCRIPTION = """\
geoaac-gym train --data DIR --out CKPT reads the Minari datasets that geoaac-gym collect
wrote into DIR (one or many tasks; several tasks make a multi-task policy with a task
embedding, and observations of tasks that differ in size are zero-padded to the largest:
the config's pad_obs, which the policy applies the same way at inference), fits the
normalisation, and trains the velocity network with the rectified-flow loss. Everything
is seeded and a pure function of the options:

* step s draws its minibatch indices, noise and flow times from generators seeded by
  (seed, s) alone, so a run resumed after an interruption takes exactly the steps an
  uninterrupted run takes (tested bit for bit);
* every --save-every steps the averaged (EMA) weights are written to CKPT as a loadable
  checkpoint and the raw weights + optimizer state to CKPT/train/; rerunning the same
  command resumes from there (it may change --save-every; another value of any other
  option is refused, naming it; --overwrite starts over);
* CKPT/train/losses.jsonl logs the mean loss of every --log-every steps and
  CKPT/train/loss.png plots it;
* at the end the policy is evaluated on every task at one fixed horizon (--eval-horizon,
  --eval-episodes, evaluation seed --eval-seed, kept apart from the demonstration seeds)
  and the results go into the checkpoint's metadata (the library function train takes
  the demonstrations and this evaluation as arguments, evaluate_fn: it depends on
  neither the envs nor the harness).

The checkpoint (CKPT/config.json + CKPT/model.safetensors) loads with
geoaac_gym.policies.load(CKPT)."""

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


def add_train_parser(subparsers: Subparsers) -> argparse.ArgumentParser:
    """Add ``train`` to the ``geoaac-gym`` sub-parsers (see :mod:`geoaac_gym.cli`)."""
    p = add_command_parser(subparsers, "train", _DESCRIPTION)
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
        "--eval-episodes",
        type=int,
        default=EVAL_EPISODES,
        metavar="N",
        help=f"episodes per task (0: skip; default {EVAL_EPISODES})",
    )
    final.add_argument(
        "--eval-horizon",
        type=int,
        default=EVAL_HORIZON,
        metavar="H",
        help=f"its fixed horizon (default {EVAL_HORIZON})",
    )
    final.add_argument(
        "--eval-seed",
        type=int,
        default=EVAL_SEED,
        metavar="N",
        help=f"its run seed (default {EVAL_SEED})",
    )
    run = p.add_argument_group("run")
    add_run_options(run, threads=None, overwrite="start over instead of resuming a run in CKPT")
    return set_command(p, _train, saved=_saved)


def _saved(args: argparse.Namespace) -> str:
    """What an interrupted ``train`` keeps, and what a rerun does."""
    step = saved_step(args.out)
    if step is None:
        return (
            f"nothing is saved yet (the first save comes at step {args.save_every}, "
            "--save-every): rerunning the same command starts from step 0"
        )
    return (
        f"the checkpoint and training state of step {step} (the last save; one every "
        f"--save-every {args.save_every} steps) are in {args.out}; rerun the same command to "
        f"resume from step {step}"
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
            f"mean {ev['mean_success']:.3f}" + ("" if args.quiet else " (per task above)")
        )
        if args.quiet:  # otherwise the evaluation printed each task's line as it ran
            for task, rate in ev["success"].items():
                print(f"  {task}: {rate:.2f}")
    return 0
