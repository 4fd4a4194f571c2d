"""Evaluation benchmark: env steps per second of ``evaluate`` against the raw env, and the
speed-up of side-by-side envs (in-process, SyncVectorEnv, AsyncVectorEnv).

Run from the repository root (``MUJOCO_GL=egl``)::

    .venv/bin/python benchmarks/bench_eval.py                  # table (~2 min)
    .venv/bin/python benchmarks/bench_eval.py --json out.json  # also write every number
    .venv/bin/python benchmarks/bench_eval.py --quick          # smoke test

What is measured, with the bundled ``metaworld-mt10`` policy and torch threads = 1:

1. **Throughput against the raw env** (``--task``, default metaworld/reach-v3; ``--episodes``
   seeded episodes of ``--steps`` steps each, ``stop_on_success=False`` so every episode
   runs its full length; ``num_envs=1``, ``vector="none"``), for fixed-16 and geoaac:

   * *raw*: the registry env (``gym.make(task)``, the env ``evaluate`` wraps), reset with
     the same seeds and stepped as many steps, with the scripted expert's actions; only
     ``step`` is timed (the expert's actions are computed outside the timer);
   * *evaluate*: env steps / the episodes' seconds (the records' ``seconds``: from the end
     of an episode's reset to its last step, as for *raw*; env construction is a one-off);
   * *evaluate without inference*: the same, minus the time spent in ``predict_batch``
     (timed by a proxy around the policy): the cost of the env + wrapper + selector path.

   Raw and evaluate runs alternate, ``--repeats`` times; the best of each is reported (on a
   shared machine interference only ever adds time). Target: evaluate >= 80 % of raw (with
   inference: a property of the policy's size; without it: of geoaac-gym's own overhead).
2. **Side-by-side envs**: ``num_envs = 1`` and 2 with ``vector = "none"`` (one batched
   inference per round, envs stepped in turn), ``"sync"`` (the same through
   ``SyncVectorEnv``) and ``"async"`` (``AsyncVectorEnv``: the two envs step in two worker
   processes while this one waits), on the same episodes (geoaac). Rate = env steps / wall
   time of the whole ``evaluate`` call; *steady* = steps / the stepping window (first episode's
   start to last episode's end: no env construction, worker start-up or close) and *setup*
   = wall - window. The speed-up is rate(2) / rate(1) of the same mode.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_core import machine  # noqa: E402

SELECTORS = ("fixed-16", "geoaac")
MODES = ("none", "sync", "async")
TARGET_RATIO = 0.80


class TimedPolicy:
    """Forwards everything to ``policy`` and adds up the seconds spent in ``predict_batch``."""

    def __init__(self, policy: Any) -> None:
        self._policy = policy
        self.seconds = 0.0
        self.calls = 0

    def predict_batch(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return self._policy.predict_batch(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start
            self.calls += 1

    def __getattr__(self, name: str) -> Any:
        return getattr(self._policy, name)


def raw_rate(task: str, seeds: list[int], lengths: list[int]) -> float:
    """Env steps / second of the bare registry env over the given episodes."""
    import gymnasium as gym

    from geoaac_gym.envs.experts import expert_for

    env = gym.make(task)  # what geoaac_gym.make wraps (TimeLimit, SuccessInfo, seeding)
    expert = expert_for(task)
    timed = 0.0
    steps = 0
    for seed, length in zip(seeds, lengths, strict=True):
        expert.reset()
        obs, _ = env.reset(seed=seed)  # untimed, as an episode's seconds start after it
        for _ in range(length):
            action = np.asarray(expert(obs), dtype=np.float32)
            start = time.perf_counter()
            obs, _, terminated, truncated, _ = env.step(action)
            timed += time.perf_counter() - start
            steps += 1
            if terminated or truncated:
                break
    env.close()
    return steps / timed


def bench_throughput(
    policy: Any, task: str, episodes: int, steps: int, repeats: int
) -> dict[str, Any]:
    from geoaac_gym.envs.registry import episode_seed
    from geoaac_gym.harness.evaluation import evaluate

    seed = 1000
    seeds = [episode_seed(seed, i) for i in range(episodes)]
    raw: list[float] = []
    rows: dict[str, dict[str, list[float]]] = {
        s: {"rate": [], "rate_no_inference": [], "inference_share": []} for s in SELECTORS
    }
    calls: dict[str, int] = {}
    for _ in range(repeats):
        raw.append(raw_rate(task, seeds, [steps] * episodes))
        for selector in SELECTORS:
            timed = TimedPolicy(policy)
            result = evaluate(
                timed, task, selector, episodes=episodes, seed=seed,
                stop_on_success=False, max_episode_steps=steps,
            )  # fmt: skip
            env_steps = sum(r.length for r in result.records)
            seconds = sum(r.seconds for r in result.records)
            rows[selector]["rate"].append(env_steps / seconds)
            rows[selector]["rate_no_inference"].append(env_steps / (seconds - timed.seconds))
            rows[selector]["inference_share"].append(timed.seconds / seconds)
            calls[selector] = timed.calls
    best_raw = max(raw)
    out: dict[str, Any] = {"raw_steps_per_s": best_raw, "raw_all": raw, "selectors": {}}
    for selector, row in rows.items():
        rate, bare = max(row["rate"]), max(row["rate_no_inference"])
        out["selectors"][selector] = {
            "steps_per_s": rate,
            "steps_per_s_no_inference": bare,
            "ratio": rate / best_raw,
            "ratio_no_inference": bare / best_raw,
            "inference_share": min(row["inference_share"]),
            "inferences_per_run": calls[selector],
            "all": row,
        }
    return out


def bench_vector(policy: Any, task: str, episodes: int, steps: int, repeats: int) -> dict:
    from geoaac_gym.harness.evaluation import evaluate

    def run(mode: str, num_envs: int) -> tuple[float, float, int]:
        """(wall, stepping window, env steps) of one evaluate call.

        The window runs from the first episode's start (after its reset) to the last
        episode's end, from the records' seconds and the times they were reported: the
        wall time without env construction, worker start-up and close."""
        finished: list[tuple[float, float]] = []
        start = time.perf_counter()
        result = evaluate(
            policy, task, "geoaac", episodes=episodes, seed=2000, num_envs=num_envs,
            stop_on_success=False, max_episode_steps=steps, vector=mode,
            progress=lambda r: finished.append((time.perf_counter(), r.seconds)),
        )  # fmt: skip
        wall = time.perf_counter() - start
        window = max(t for t, _ in finished) - min(t - s for t, s in finished)
        return wall, window, sum(r.length for r in result.records)

    run("async", 2)  # warm-up: starts the forkserver, fills the OS caches
    out: dict[str, Any] = {}
    records: dict[str, Any] = {}
    for mode in MODES:
        for num_envs in (1, 2):
            walls, windows = [], []
            total = 0
            for _ in range(repeats):
                wall, window, total = run(mode, num_envs)
                walls.append(wall)
                windows.append(window)
            wall, window = min(walls), min(windows)
            records[f"{mode}/{num_envs}"] = {
                "wall_s": wall,
                "setup_s": wall - window,
                "env_steps": total,
                "steps_per_s": total / wall,
                "steady_steps_per_s": total / window,
                "all_wall_s": walls,
                "all_window_s": windows,
            }
        one, two = records[f"{mode}/1"], records[f"{mode}/2"]
        out[mode] = {
            "speedup": two["steps_per_s"] / one["steps_per_s"],
            "steady_speedup": two["steady_steps_per_s"] / one["steady_steps_per_s"],
        }
    return {"runs": records, "speedups": out}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", metavar="PATH", help="also write the numbers to PATH")
    parser.add_argument("--task", default="metaworld/reach-v3", help="default metaworld/reach-v3")
    parser.add_argument("--episodes", type=int, default=6, help="episodes per run (default 6)")
    parser.add_argument("--steps", type=int, default=200, help="steps per episode (default 200)")
    parser.add_argument("--repeats", type=int, default=3, help="repeats; the best is reported")
    parser.add_argument("--quick", action="store_true", help="2 episodes of 50 steps, 1 repeat")
    args = parser.parse_args(argv)
    if args.quick:
        args.episodes, args.steps, args.repeats = 2, 50, 1

    import torch

    from geoaac_gym.policies import load

    torch.set_num_threads(1)  # as the CLI's default: small models, a busy machine
    warnings.simplefilter("ignore")
    info = machine()
    info["torch"] = torch.__version__
    info["torch_threads"] = torch.get_num_threads()
    print("Machine")
    for key, value in info.items():
        print(f"  {key:<14} {value}")
    policy = load("metaworld-mt10")

    print(
        f"\nThroughput on {args.task}: {args.episodes} episodes x {args.steps} steps, "
        f"num_envs=1, best of {args.repeats}"
    )
    through = bench_throughput(policy, args.task, args.episodes, args.steps, args.repeats)
    raw = through["raw_steps_per_s"]
    print(f"  raw env.step (expert actions)     {raw:9.0f} steps/s")
    print(f"  {'selector':<10}{'evaluate':>10}{'% raw':>8}{'no infer.':>11}{'% raw':>8}"
          f"{'infer. share':>14}{'inferences':>12}")  # fmt: skip
    for selector, row in through["selectors"].items():
        print(
            f"  {selector:<10}{row['steps_per_s']:>10.0f}{100 * row['ratio']:>7.0f}%"
            f"{row['steps_per_s_no_inference']:>11.0f}{100 * row['ratio_no_inference']:>7.0f}%"
            f"{100 * row['inference_share']:>13.0f}%{row['inferences_per_run']:>12d}"
        )
    print(f"  target: evaluate >= {100 * TARGET_RATIO:.0f} % of raw")
    for selector, row in through["selectors"].items():
        verdicts = [
            ("with inference", row["ratio"]),
            ("without inference", row["ratio_no_inference"]),
        ]
        line = ", ".join(
            f"{label} {'PASS' if ratio >= TARGET_RATIO else 'MISS'}" for label, ratio in verdicts
        )
        print(f"    {selector:<10}{line}")

    print(
        f"\nSide-by-side envs (geoaac, {args.episodes} episodes x {args.steps} steps, "
        f"best of {args.repeats}; rate = env steps / wall of the evaluate call)"
    )
    vector = bench_vector(policy, args.task, args.episodes, args.steps, args.repeats)
    print(f"  {'vector':<8}{'envs':>5}{'wall s':>9}{'setup s':>9}{'steps/s':>10}{'steady':>9}")
    for key, row in vector["runs"].items():
        mode, num_envs = key.split("/")
        print(
            f"  {mode:<8}{num_envs:>5}{row['wall_s']:>9.2f}{row['setup_s']:>9.2f}"
            f"{row['steps_per_s']:>10.0f}{row['steady_steps_per_s']:>9.0f}"
        )
    for mode, row in vector["speedups"].items():
        print(
            f"  speed-up of 2 envs over 1, {mode:<6}: {row['speedup']:.2f}x "
            f"(steady, setup excluded: {row['steady_speedup']:.2f}x)"
        )

    if args.json:
        payload = {
            "machine": info,
            "config": vars(args),
            "throughput": through,
            "vector": vector,
            "target_ratio": TARGET_RATIO,
        }
        with open(args.json, "w") as f:
            json.dump(payload, f, indent=2)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
