"""Evaluate the experts of :mod:`geoaac_gym.envs.experts` on seeded episodes.

::

    python -m geoaac_gym.envs.evaluate_experts --episodes 50 [--json PATH] [--tasks T ...]

Episode ``i`` is reset with seed ``i`` (``--seed0`` shifts them). The environments are built
here directly (not through the task registry) so that the numbers depend on nothing but the
upstream envs:

* MetaWorld: ``metaworld.MT1(name, seed=0)``, the task class with ``set_task(train_tasks[0])``
  (goal observable, as in MT1), then ``_freeze_rand_vec = False`` and
  ``seeded_rand_vec = True``; before every reset ``env.seed(i)``, so object and goal positions
  come from the seeded generator (the Sawyer env ignores ``reset(seed=...)``). Success:
  ``info["success"] == 1.0`` at any step; the episode ends at the first success (as MetaWorld's
  ``terminate_on_success`` does) or after 500 steps, so ``length`` is steps to success.
* Fetch: ``gym.make("FetchPush-v4")`` etc., ``reset(seed=i)``, all 50 steps; success is
  ``info["is_success"]`` at the *last* step (the object is still on the goal at the end).
* Reacher-v5 / Pusher-v5: ``gym.make(env_id)``, ``reset(seed=i)``, full episodes (50 / 100
  steps); success on the final state: fingertip-target < 0.02, object-goal (xy) < 0.05.

Every row also gives ``success_any_step``: the criterion met at some step of the episode
(for MetaWorld the same as ``success``).

The default task list is the MT10 tasks, the three Fetch tasks with experts, Reacher and
Pusher.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from typing import Any

import gymnasium as gym
import numpy as np

from geoaac_gym.envs.experts import expert_for

MT10 = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
DEFAULT_TASKS = (
    *(f"metaworld/{n}" for n in MT10),
    "robotics/FetchReach-v4",
    "robotics/FetchPush-v4",
    "robotics/FetchPickAndPlace-v4",
    "mujoco/Reacher-v5",
    "mujoco/Pusher-v5",
)
_MAX_STEPS = {"metaworld": 500}


def make_metaworld(name: str) -> Any:
    """An unwrapped Sawyer env whose resets follow ``env.seed(s)`` (see the module)."""
    import metaworld

    mt1 = metaworld.MT1(name, seed=0)
    env = mt1.train_classes[name]()
    env.set_task(mt1.train_tasks[0])
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    return env


def _mujoco_success(env_id: str, env: gym.Env) -> bool:
    u = env.unwrapped
    if env_id.startswith("Reacher"):
        gap, thr = u.get_body_com("fingertip") - u.get_body_com("target"), 0.02
    else:
        gap, thr = u.get_body_com("object") - u.get_body_com("goal"), 0.05
    return bool(np.linalg.norm(gap[:2]) < thr)


def evaluate_task(task: str, episodes: int, seed0: int = 0) -> dict[str, Any]:
    """Success rate, mean return and mean length of ``expert_for(task)`` over seeded episodes."""
    family, _, name = task.partition("/")
    expert = expert_for(task)
    if family == "metaworld":
        env = make_metaworld(name)
    else:
        if family == "robotics":
            import gymnasium_robotics

            gym.register_envs(gymnasium_robotics)
        env = gym.make(name)
    successes, evers, returns, lengths = [], [], [], []
    t0 = time.time()
    for i in range(episodes):
        seed = seed0 + i
        if family == "metaworld":
            env.seed(seed)
            obs, _ = env.reset()
        else:
            obs, _ = env.reset(seed=seed)
        expert.reset()
        ret, steps, success, ever = 0.0, 0, False, False
        while True:
            obs, reward, terminated, truncated, info = env.step(expert(obs))
            ret += float(reward)
            steps += 1
            if family == "metaworld":
                if info["success"] >= 1.0:
                    success = ever = True
                    break
                if truncated or terminated or steps >= _MAX_STEPS["metaworld"]:
                    break
                continue
            now = bool(info["is_success"]) if family == "robotics" else _mujoco_success(name, env)
            ever = ever or now
            if terminated or truncated:
                success = now
                break
        successes.append(success)
        evers.append(ever)
        returns.append(ret)
        lengths.append(steps)
    env.close()
    return {
        "task": task,
        "expert": expert.name,
        "episodes": episodes,
        "seeds": [seed0, seed0 + episodes - 1],
        "success_rate": float(np.mean(successes)),
        "n_success": int(np.sum(successes)),
        "success_any_step": float(np.mean(evers)),
        "mean_return": float(np.mean(returns)),
        "mean_length": float(np.mean(lengths)),
        "wall_s": round(time.time() - t0, 1),
    }


def format_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of :func:`evaluate_task` results."""
    lines = [
        "| task | expert | success | success at any step | mean return | mean length |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['expert']} | {r['n_success']}/{r['episodes']} "
            f"({100 * r['success_rate']:.0f} %) | {100 * r['success_any_step']:.0f} % | "
            f"{r['mean_return']:.2f} | "
            f"{r['mean_length']:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Evaluate the experts on seeded episodes.")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed0", type=int, default=0, help="episode i is reset with seed0 + i")
    p.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    p.add_argument("--json", type=str, default=None, help="write the results here")
    args = p.parse_args(argv)
    rows = []
    for task in args.tasks:
        r = evaluate_task(task, args.episodes, args.seed0)
        print(
            f"{task:40s} success {r['n_success']:3d}/{r['episodes']}  return "
            f"{r['mean_return']:9.2f}  length {r['mean_length']:6.1f}  ({r['wall_s']} s)",
            flush=True,
        )
        rows.append(r)
    print()
    print(format_table(rows))
    if args.json:
        meta = {
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
            "machine": f"{platform.node()} {platform.machine()} {platform.processor()}".strip(),
            "python": platform.python_version(),
            "episodes": args.episodes,
            "seed0": args.seed0,
        }
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "results": rows}, f, indent=2)
            f.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
