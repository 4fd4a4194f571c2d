"""Episode videos of an evaluation: one MP4 per recorded episode, every control step a frame.

:func:`geoaac_gym.harness.evaluation.evaluate` (``video_dir=...``) builds its envs with
:func:`render_kwargs` (MetaWorld's ``corner`` camera; headless rendering needs
``MUJOCO_GL=egl``) and rebuilds each around a recorder with :func:`with_video`. A file is named
``<task>-<selector>-episode-<i>.mp4`` by the run's episode index ``i``.

>>> slug("metaworld/push-v3@shift-0.2"), slug("ms[executed_sample=mean]")
('metaworld-push-v3-shift-0.2', 'ms-executed_sample-mean')
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.utils.validation import MissingExtraError

if TYPE_CHECKING:
    import gymnasium as gym

__all__ = [
    "VIDEO_EXTRA",
    "episode_video_class",
    "render_kwargs",
    "require_moviepy",
    "slug",
    "with_video",
]

#: What a missing moviepy tells the user to install.
VIDEO_EXTRA = "pip install 'geoaac-gym[video]'"


def require_moviepy() -> None:
    """Raise :class:`~geoaac_gym.utils.validation.MissingExtraError` (an ``ImportError``)
    naming the extra to install when moviepy is missing."""
    try:
        import moviepy  # noqa: F401
    except ImportError as exc:
        raise MissingExtraError(
            f"video recording needs moviepy: {VIDEO_EXTRA} (or pip install moviepy)"
        ) from exc


def slug(text: str) -> str:
    """``text`` with every run of characters other than ``A-Za-z0-9._-`` made one ``-``."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-")


def episode_video_class() -> type:
    """``RecordVideo`` told from outside which episode comes next (built on first use, so that
    importing this module imports no Gymnasium wrapper)."""
    from gymnasium.wrappers import RecordVideo

    class EpisodeVideo(RecordVideo):
        """``RecordVideo`` told from outside which episode comes next and whether to record it,
        so that a file is named by the run's episode index, not by this env's reset count."""

        def __init__(self, env: gym.Env, folder: Path, prefix: str) -> None:
            self._record_next = False
            super().__init__(
                env,
                str(folder),
                episode_trigger=lambda _: self._record_next,
                name_prefix=prefix,
                disable_logger=True,
            )

        def next_episode(self, episode: int, record: bool) -> None:
            """Name the next reset's file by ``episode``; record it if ``record``."""
            self.episode_id = episode - 1  # reset() increments it, then names the file
            self._record_next = bool(record)

    return EpisodeVideo


def with_video(envs: list[Any], task: str, label: str, folder: Path) -> tuple[list[Any], list[Any]]:
    """Rebuild each ChunkedExecutionWrapper of ``envs`` around a recorder of its inner env
    (below the chunk wrapper: every control step is a frame, held ones included).

    Returns:
        The new wrappers and their recorders (call ``recorder.next_episode(i, record)``
        before a reset). ``envs`` are taken over: closed if anything fails.
    """
    from geoaac_gym.wrappers import ChunkedExecutionWrapper

    try:
        video_class = episode_video_class()
        folder.mkdir(parents=True, exist_ok=True)
        prefix = f"{slug(task)}-{slug(label)}"
        wrapped, recorders = [], []
        for env in envs:
            with warnings.catch_warnings():  # names are per task, selector and episode
                warnings.filterwarnings("ignore", message=".*Overwriting existing videos.*")
                recorder = video_class(env.env, folder, prefix)
            # The wrapper's recorded constructor arguments (selector, layout, latency, ...).
            wrapped.append(ChunkedExecutionWrapper(recorder, **env._saved_kwargs))
            recorders.append(recorder)
    except BaseException:
        for env in envs:
            env.close()
        raise
    return wrapped, recorders


def render_kwargs(task: str) -> dict[str, Any]:
    """``gym.make`` arguments of a task's recordable env."""
    from geoaac_gym.tasks import task_spec

    kwargs: dict[str, Any] = {"render_mode": "rgb_array"}
    if task_spec(task).family == "metaworld":
        kwargs["camera"] = "corner"  # the view of MetaWorld's own videos (flipped upright)
    return kwargs
