"""The main job's definition (default methods, tasks, episodes) and its videos.

The commands are :mod:`geoaac_gym.cli.compare` (``geoaac-gym compare`` and ``eval``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

__all__ = [
    "DEFAULT_EPISODES",
    "DEFAULT_SELECTORS",
    "DEFAULT_TASKS",
]

#: The methods of ``compare``: the paper's fixed horizons, the two baselines and GeoAAC.
DEFAULT_SELECTORS = ("fixed-2", "fixed-4", "fixed-8", "fixed-12", "fixed-16", "ms", "sa", "geoaac")
#: The default subset of MT10 (the full suite: ``--suite metaworld-mt10``): the easiest task,
#: the three where the bundled policy's long horizons fail (push, pick-place, peg-insert-side)
#: and two articulated-object tasks.
DEFAULT_TASKS = (
    "metaworld/reach-v3",
    "metaworld/push-v3",
    "metaworld/pick-place-v3",
    "metaworld/door-open-v3",
    "metaworld/window-close-v3",
    "metaworld/peg-insert-side-v3",
)
DEFAULT_EPISODES = 10
DEFAULT_RUN_DIR = "runs/compare"


def record_videos(spec: Any, episodes: list[dict[str, Any]], folder: Path, count: int) -> None:
    """Rerun the first ``count`` episodes of each (task, selector) of ``spec`` in this process
    with ``evaluate(..., video_dir=folder)``, and check they gave the sweep's records.

    The sweep itself runs without rendering (any backend); the seeded episodes replay
    exactly, so the videos show the very episodes of ``episodes.jsonl``.
    """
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
