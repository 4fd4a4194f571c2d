"""The main job's definition (default methods, tasks, episodes, the text of its help) and its
videos; the commands are :mod:`geoaac_gym.cli.compare` (``geoaac-gym compare`` and ``eval``).

The default job is three MT10 tasks under 4 steps of inference latency (``@delay-4``, the
study's ``hold-4`` regime), where the horizon decides success, with 10 paired episodes per
task and method; what it shows, measured: docs/guide.md ("The main job").
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from geoaac_gym.harness.sweep import SweepSpec

__all__ = [
    "DEFAULT_DESCRIPTION",
    "DEFAULT_EPISODES",
    "DEFAULT_RUN_DIR",
    "DEFAULT_SELECTORS",
    "DEFAULT_TASKS",
]

#: The methods of ``compare``: the paper's fixed horizons, the two baselines and GeoAAC.
DEFAULT_SELECTORS = ("fixed-2", "fixed-4", "fixed-8", "fixed-12", "fixed-16", "ms", "sa", "geoaac")
#: The default tasks: the three MT10 tasks of the study's ``hold-4`` regime where the
#: horizon decides success, under ``@delay-4`` (the robot holds still for 4 control steps
#: while each chunk is computed). Clean MT10: ``--suite metaworld-mt10``.
DEFAULT_TASKS = (
    "metaworld/push-v3@delay-4",
    "metaworld/pick-place-v3@delay-4",
    "metaworld/peg-insert-side-v3@delay-4",
)
DEFAULT_EPISODES = 10
DEFAULT_RUN_DIR = "runs/compare"

#: ``geoaac-gym compare --help``'s description (plain prose: the help rewraps it).
DEFAULT_DESCRIPTION = " ".join(
    [
        "geoaac-gym compare with no arguments evaluates the bundled MT10 policy with",
        "fixed-{2, 4, 8, 12, 16}, MS, SA and GeoAAC on",
        ", ".join(t.split("@")[0] for t in DEFAULT_TASKS),
        "with @delay-4 (the robot holds still for 4 control steps while each chunk is",
        f"computed), {DEFAULT_EPISODES} paired episodes per task and method, prints each",
        "method's success per task with its inferences per episode and mean horizon, and",
        f"writes the report (as geoaac-gym report) into {DEFAULT_RUN_DIR}/report/. What it",
        "shows: under latency short horizons fail and cost the most, while GeoAAC succeeds at",
        "about the cost of fixed-8 (the measured numbers: docs/guide.md). It runs a worker",
        "process on each core of the machine (--backend inprocess: in this process alone),",
        "with the records of a serial run. --suite metaworld-mt10",
        "--episodes 50 --num-envs 25 is the full comparison on clean MT10 (4,000 episodes).",
        "It is a sweep underneath, so an interrupted run resumes when rerun.",
    ]
)


def record_videos(
    spec: SweepSpec, episodes: list[dict[str, Any]], folder: Path, count: int
) -> None:
    """Rerun the first ``count`` episodes of each (task, selector) of ``spec`` in this process
    with ``evaluate(..., video_dir=folder)``, warning where one differs from its record in
    ``episodes`` (seeded episodes replay exactly: the videos show the sweep's episodes)."""
    from geoaac_gym.harness.evaluation import evaluate
    from geoaac_gym.policies.pretrained import load

    policy = load(spec.policy)
    ids = list(range(min(count, spec.episodes)))
    done = {(e["task"], e["method"], e["episode"]): e for e in episodes}
    keys = ("success", "episode_return", "length", "horizons")
    for task in spec.tasks:
        for selector, method in zip(spec.selectors, spec.methods, strict=True):
            result = evaluate(
                policy,
                task,
                selector,
                seed=spec.seed,
                num_envs=min(spec.num_envs, len(ids)),
                stop_on_success=spec.stop_on_success,
                max_episode_steps=spec.max_episode_steps,
                episode_ids=ids,
                video_dir=folder,
                video_episodes=len(ids),
            )
            for record in result.records:
                swept = done.get((task, method, record.episode))
                mine = record.to_dict()
                if swept is not None and any(swept[k] != mine[k] for k in keys):
                    print(
                        f"warning: the video of {task} {method} episode {record.episode} "
                        "differs from its record in episodes.jsonl",
                        file=sys.stderr,
                    )
    print(f"videos: {len(spec.tasks) * len(spec.selectors) * len(ids)} episodes -> {folder}")
