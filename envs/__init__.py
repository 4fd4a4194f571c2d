"""Environment integrations for geoaac-gym (installed as ``geoaac_gym.envs``).

* :mod:`~geoaac_gym.envs.registry` — one name scheme for MetaWorld, Gymnasium-Robotics and
  Gymnasium MuJoCo tasks (``metaworld/push-v3``, ``robotics/FetchPush-v4``,
  ``mujoco/Pusher-v5``), suites, layouts, uniform success and exact seeding;
* :mod:`~geoaac_gym.envs.perturbations` — position shifts, object disturbances, noise;
* :mod:`~geoaac_gym.envs.experts` — scripted and SAC experts;
* :mod:`~geoaac_gym.envs.multimodal` — multimodal MetaWorld demonstrators (detours, high
  approaches, pauses), for ``geoaac-gym collect --demo-style multimodal``;
* :mod:`~geoaac_gym.envs.collect` — ``geoaac-gym collect``: Minari datasets of demonstrations.

Building a task's env sets ``MUJOCO_GL=egl`` when it is unset (headless rendering); set it
yourself before MuJoCo is imported to choose another backend. The task ids are registered
with Gymnasium by ``import geoaac_gym`` (:mod:`geoaac_gym.tasks`).
"""

from __future__ import annotations

from geoaac_gym.envs.registry import (
    SUITES,
    TASKS,
    TaskSpec,
    episode_seed,
    make_env,
    register_tasks,
    suite_tasks,
    task_layout,
    task_spec,
)

__all__ = [
    "SUITES",
    "TASKS",
    "TaskSpec",
    "episode_seed",
    "make_env",
    "register_tasks",
    "suite_tasks",
    "task_layout",
    "task_spec",
]
