"""Evaluation benchmark: the whole loop's throughput (episodes / s, share of the raw env
rate, inference included) at num_envs 1, 10 and 25, in-process and on a process pool; the
batched selector path against deciding env by env; and, on request, the older sections.

Run from the repository root (``MUJOCO_GL=egl``)::

    .venv/bin/python benchmarks/bench_eval.py                  # the whole loop (~3 min, 2 cores)
    .venv/bin/python benchmarks/bench_eval.py --episodes 50 --steps 100
    .venv/bin/python benchmarks/bench_eval.py --json out.json  # also write every number
    .venv/bin/python benchmarks/bench_eval.py --quick          # smoke test (~1 min)
    .venv/bin/python benchmarks/bench_eval.py --sections single,vector  # the older sections

Everything with the bundled ``metaworld-mt10`` policy and one torch thread per process, on
``--task`` (default metaworld/push-v3), ``--episodes`` seeded episodes of exactly ``--steps``
env steps (``stop_on_success=False``, so every selector and every ``num_envs`` does the same
env work), selectors ``--selectors`` (default fixed-8 and geoaac).

**loop** (the default section): the whole ``evaluate`` loop, inference included.

* *raw*: the registry env (``gym.make(task)``, what ``evaluate`` wraps) stepped through the
  same episodes (same reset seeds and policy noise, the same number of steps) with the
  policy's own actions, 8 of each chunk (the ``fixed-8`` episodes: a MetaWorld step costs
  more or less with the contacts the actions make, so the expert's actions would be another
  workload); every ``step`` and the resets of all but the first episode are timed,
  inference is not. *% raw* is against this rate, resets included as they are in the steady
  window; the step-only rate is printed beside it.
* *in-process*, for each ``--num-envs`` (default 1, 10, 25): one ``evaluate(num_envs=n)``
  call. *wall*: the whole call (env construction included: ~0.5 s per MetaWorld env here);
  *steady*: the stepping window, first episode's start (after its reset) to last episode's
  end. Rates: episodes (and env steps) / steady seconds; *% raw* = steady env steps / s over
  the raw rate; *infer.* = the share of the window spent in ``predict_batch`` (a proxy
  around the policy times it).
* *batched vs one-by-one* (the same run, at ``--compare-at`` envs, default 10): with several
  envs, ``evaluate`` decides a round with one ``selector.select_batch``; the *one-by-one*
  row runs the same episodes with the selector declared stateful (``stateful = True`` on
  each instance), which makes ``evaluate`` decide env by env in each wrapper's ``step``, the
  path before batching. *same* says whether the two gave identical records (horizons,
  diagnostics, returns): they must. *us/dec*: the seconds in ``select`` / ``select_batch``
  (timed by instance attributes around them) per decision, in the loop itself; the summary
  gives the selector's ratio and its share of the window beside the whole loop's ratio.
* *process*: the same episodes as a sweep of all ``--selectors`` on
  ``geoaac_gym.harness.backends.run_units("process", workers=2)`` (``geoaac-gym sweep
  --backend process --workers 2``): one pool per ``--process-num-envs`` (default 1 and 25:
  a pool's start-up takes 10-30 s on the shared 2-core VM), units of ``ceil(episodes / 2)``
  episodes per selector (so each worker steps ``min(n, that)`` envs), one torch thread per
  worker. Its wall time includes spawning the workers, loading the
  policy in each and building their envs; *start-up* (printed) is the wall time of a pool
  that runs one 1-step episode per worker, and *steady* = wall - start-up (approximate).
  The in-process time it is compared with is the sum of the in-process times (wall, and
  steady) of the selectors at that ``num_envs``: the same episodes.

Rates are from one run each (``--repeats`` to take the best of several): on a shared
machine interference only ever adds time, so compare rows of one run, not across runs.

**single** (``--sections single``): env steps / s of ``evaluate`` at ``num_envs=1`` against
the raw env, with and without the inference time, for fixed-16 and geoaac, best of
``--repeats`` alternating runs (target: >= 80 % of raw).

**vector** (``--sections vector``): ``num_envs = 1`` and 2 with ``vector = "none"``, ``"sync"``
and ``"async"`` on the same episodes (geoaac): rate = env steps / wall of the call; *steady*
= steps / the stepping window; *setup* = wall - window; speed-up = rate(2) / rate(1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_core import machine  # noqa: E402

POLICY = "metaworld-mt10"
SELECTORS = ("fixed-16", "geoaac")  # the "single" section's
MODES = ("none", "sync", "async")
TARGET_RATIO = 0.80
SECTIONS = ("loop", "single", "vector")
WORKERS = 2
SEED = 1000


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
    """Env steps / second of the bare registry env over the given episodes, driven by the
    scripted expert (only ``step`` is timed)."""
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


def raw_policy_times(
    policy: Any, task: str, seeds: list[int], length: int, horizon: int = 8
) -> tuple[int, float, float]:
    """(env steps, seconds in ``step``, seconds in the resets of all episodes but the first)
    of the bare registry env driven by ``policy``'s chunks, ``horizon`` actions of each
    (clipped, as the wrapper does), with each episode's own noise (``policy_rng``): the
    episodes ``evaluate`` runs with ``fixed-<horizon>``, the same env work (a MetaWorld step
    costs more or less with the contacts the actions make). Inference is not timed."""
    import gymnasium as gym

    from geoaac_gym.seeding import policy_rng

    env = gym.make(task)  # what geoaac_gym.make wraps (TimeLimit, SuccessInfo, seeding)
    space = env.action_space
    tasks = task if policy.tasks else None
    stepping = resetting = 0.0
    steps = 0
    for episode, seed in enumerate(seeds):
        rng = policy_rng(seed)
        start = time.perf_counter()
        obs, _ = env.reset(seed=seed)
        if episode:  # the first reset is before any episode's clock starts, as in evaluate
            resetting += time.perf_counter() - start
        done, left = False, length
        while not done and left:
            rows = np.asarray(obs, dtype=np.float64)[None]
            chunk = policy.predict_batch(rows, tasks=tasks, rngs=[rng]).actions[0]
            for action in np.clip(chunk[: min(horizon, left)], space.low, space.high):
                start = time.perf_counter()
                obs, _, terminated, truncated, _ = env.step(action.astype(space.dtype))
                stepping += time.perf_counter() - start
                steps, left = steps + 1, left - 1
                if terminated or truncated:
                    done = True
                    break
    env.close()
    return steps, stepping, resetting


# --- loop: the whole evaluate loop ------------------------------------------------------------


@dataclasses.dataclass
class LoopRun:
    """One timed run of the loop: an ``evaluate`` call or a process-pool sweep."""

    backend: str
    num_envs: int
    selector: str
    path: str  # "single" (one env), "batched", "one-by-one"; "sweep" for the process pool
    wall_s: float
    steady_s: float
    episodes: int
    env_steps: int
    inference_s: float | None = None
    selector_s: float | None = None  # in select / select_batch
    decisions: int | None = None
    same_records: bool | None = None  # one-by-one: identical to the batched run's records

    @property
    def us_per_decision(self) -> float | None:
        if self.selector_s is None or not self.decisions:
            return None
        return 1e6 * self.selector_s / self.decisions

    @property
    def episodes_per_s(self) -> float:
        return self.episodes / self.steady_s

    @property
    def steps_per_s(self) -> float:
        return self.env_steps / self.steady_s


class SelectorClock:
    """Adds up the seconds one run's selectors spend deciding, and the decisions they make."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self.decisions = 0

    def factory(self, name: str, one_by_one: bool = False) -> Callable[[], Any]:
        """A factory of ``name``'s selector whose ``select`` and ``select_batch`` are timed
        (instance attributes: the type and the label stay). ``one_by_one``: declared stateful
        too, so that ``evaluate`` leaves every decision to the env's own ``step`` (the path
        before one ``select_batch`` per round)."""
        from geoaac_gym.selectors import make_selector

        def make() -> Any:
            selector = make_selector(name)
            if one_by_one:
                selector.stateful = True  # this instance only: one decision per step
            select, select_batch = selector.select, selector.select_batch

            def timed_select(pred: Any, layout: Any = None) -> Any:
                start = time.perf_counter()
                decision = select(pred, layout)
                self.seconds += time.perf_counter() - start
                self.decisions += 1
                return decision

            def timed_select_batch(batch: Any, layout: Any = None) -> Any:
                start = time.perf_counter()
                decisions = select_batch(batch, layout)
                self.seconds += time.perf_counter() - start
                self.decisions += len(decisions)
                return decisions

            selector.select, selector.select_batch = timed_select, timed_select_batch
            return selector

        return make


def _records(result: Any) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.to_dict().items() if k != "seconds"} for r in result.records]


def run_inprocess(
    policy: Any, task: str, name: str, num_envs: int, args: argparse.Namespace, path: str
) -> tuple[LoopRun, list[dict[str, Any]]]:
    """One timed ``evaluate`` of selector ``name`` (``path="one-by-one"``: declared
    stateful) and its records."""
    from geoaac_gym.harness.evaluation import evaluate

    timed, clock = TimedPolicy(policy), SelectorClock()
    finished: list[tuple[float, float]] = []
    start = time.perf_counter()
    result = evaluate(
        timed, task, clock.factory(name, path == "one-by-one"), episodes=args.episodes,
        seed=SEED, num_envs=num_envs, stop_on_success=False, max_episode_steps=args.steps,
        progress=lambda r: finished.append((time.perf_counter(), r.seconds)),
    )  # fmt: skip
    wall = time.perf_counter() - start
    window = max(t for t, _ in finished) - min(t - s for t, s in finished)
    run = LoopRun(
        "inprocess", num_envs, name, path, wall, window, args.episodes,
        sum(r.length for r in result.records), timed.seconds, clock.seconds, clock.decisions,
    )  # fmt: skip
    return run, _records(result)


def run_process(
    task: str, selectors: tuple[str, ...], num_envs: int, episodes: int, steps: int, seed: int
) -> tuple[float, int]:
    """(wall, env steps) of a sweep of ``selectors`` on a process pool of :data:`WORKERS`."""
    from geoaac_gym.harness.backends import run_units
    from geoaac_gym.harness.sweep import SweepSpec, work_units

    spec = SweepSpec(
        POLICY, [task], list(selectors), episodes, seed=seed, num_envs=num_envs,
        stop_on_success=False, max_episode_steps=steps,
    )  # fmt: skip
    units = work_units(spec, block_size=math.ceil(episodes / WORKERS))
    got: list[dict[str, Any]] = []
    start = time.perf_counter()
    run_units("process", None, spec, units, WORKERS, got.extend)
    wall = time.perf_counter() - start
    assert len(got) == spec.total_episodes, (len(got), spec.total_episodes)
    return wall, sum(e["length"] for e in got)


def bench_loop(policy: Any, task: str, args: argparse.Namespace) -> dict[str, Any]:
    from geoaac_gym.seeding import episode_seed

    selectors, episodes, steps, seed = tuple(args.selectors), args.episodes, args.steps, SEED
    seeds = [episode_seed(seed, i) for i in range(episodes)]
    # The raw rate with the resets of episodes 2.. included, as the steady window has them.
    times = [raw_policy_times(policy, task, seeds, steps) for _ in range(args.repeats)]
    raw = max(n / (stepping + resetting) for n, stepping, resetting in times)
    raw_steps_only = max(n / stepping for n, stepping, _ in times)
    print(f"  raw env: {raw:.0f} steps/s with resets, {raw_steps_only:.0f} steps/s step only")
    print(LOOP_HEADER)
    runs: list[LoopRun] = []

    def best(name: str, num_envs: int, path: str) -> tuple[LoopRun, list[dict[str, Any]]]:
        tries = [
            run_inprocess(policy, task, name, num_envs, args, path) for _ in range(args.repeats)
        ]
        return min(tries, key=lambda t: t[0].steady_s)

    for num_envs in args.num_envs if "inprocess" in args.backends else ():
        for name in selectors:
            run, records = best(name, num_envs, "single" if num_envs == 1 else "batched")
            runs.append(run)
            print_loop_row(run, raw)
            if num_envs == args.compare_at and num_envs > 1:
                run, alone = best(name, num_envs, "one-by-one")
                run.same_records = alone == records
                runs.append(run)
                print_loop_row(run, raw)
    startup = None
    if "process" in args.backends:
        # A pool that runs one 1-step episode per worker: spawn, imports, policy, one env.
        startup, _ = run_process(task, selectors[:1], 1, WORKERS, 1, seed)
        print(f"  process pool start-up (2 workers, one 1-step episode each): {startup:.1f} s")
        for num_envs in args.process_num_envs:
            wall, env_steps = min(
                (run_process(task, selectors, num_envs, episodes, steps, seed)
                 for _ in range(args.repeats)),
                key=lambda t: t[0],
            )  # fmt: skip
            steady = max(wall - startup, 1e-9)
            runs.append(LoopRun("process", num_envs, "+".join(selectors), "sweep", wall, steady,
                                episodes * len(selectors), env_steps))  # fmt: skip
            print_loop_row(runs[-1], raw)
    return {
        "raw_steps_per_s": raw,
        "raw_steps_per_s_step_only": raw_steps_only,
        "process_startup_s": startup,
        "runs": [{**dataclasses.asdict(r), "episodes_per_s": r.episodes_per_s,
                  "steps_per_s": r.steps_per_s, "share_of_raw": r.steps_per_s / raw}
                 for r in runs],
        "ratios": loop_ratios(runs),
    }  # fmt: skip


def loop_ratios(runs: list[LoopRun]) -> dict[str, Any]:
    """Side-by-side ratios of one run: batched over one-by-one (steady episodes / s), and the
    process pool's wall over the in-process walls of the same episodes (its speed-up)."""
    out: dict[str, Any] = {"batched_over_one_by_one": {}, "process_speedup": {}}
    by_key = {(r.backend, r.num_envs, r.selector, r.path): r for r in runs}
    for r in runs:
        if r.path == "one-by-one":
            batched = by_key[("inprocess", r.num_envs, r.selector, "batched")]
            out["batched_over_one_by_one"][f"{r.selector}/{r.num_envs}"] = {
                "speedup": batched.episodes_per_s / r.episodes_per_s,
                "us_per_decision": batched.us_per_decision,
                "us_per_decision_one_by_one": r.us_per_decision,
                "selector_speedup": r.selector_s / batched.selector_s,
                "selector_share": batched.selector_s / batched.steady_s,
                "selector_share_one_by_one": r.selector_s / r.steady_s,
                "same_records": r.same_records,
            }
        if r.backend == "process":
            inprocess = [
                x for x in runs if x.backend == "inprocess" and x.num_envs == r.num_envs
                and x.path in ("single", "batched")
            ]  # fmt: skip
            if inprocess:
                out["process_speedup"][str(r.num_envs)] = {
                    "wall": sum(x.wall_s for x in inprocess) / r.wall_s,
                    "steady": sum(x.steady_s for x in inprocess) / r.steady_s,
                }
    return out


LOOP_HEADER = (
    f"  {'backend':<10}{'envs':>5} {'selector':<16}{'path':<11}{'wall s':>8}{'steady s':>9}"
    f"{'episodes/s':>11}{'steps/s':>9}{'% raw':>7}{'infer.':>8}{'us/dec':>8}{'same':>6}"
)


def print_loop_row(r: LoopRun, raw: float) -> None:
    infer = "" if r.inference_s is None else f"{100 * r.inference_s / r.steady_s:.0f}%"
    decide = "" if r.us_per_decision is None else f"{r.us_per_decision:.1f}"
    same = {None: "", True: "yes", False: "NO"}[r.same_records]
    print(
        f"  {r.backend:<10}{r.num_envs:>5} {r.selector:<16}{r.path:<11}{r.wall_s:>8.1f}"
        f"{r.steady_s:>9.1f}{r.episodes_per_s:>11.2f}{r.steps_per_s:>9.0f}"
        f"{100 * r.steps_per_s / raw:>6.0f}%{infer:>8}{decide:>8}{same:>6}",
        flush=True,
    )


def print_loop_summary(loop: dict[str, Any]) -> None:
    ratios = loop["ratios"]
    for key, row in ratios["batched_over_one_by_one"].items():
        selector, num_envs = key.rsplit("/", 1)
        verdict = "identical records" if row["same_records"] else "RECORDS DIFFER"
        print(
            f"  {selector} at {num_envs} envs, one select_batch per round vs one select per env:"
            f" selector {row['us_per_decision']:.1f} vs {row['us_per_decision_one_by_one']:.1f}"
            f" us per decision ({row['selector_speedup']:.2f}x; "
            f"{100 * row['selector_share']:.2f} % vs "
            f"{100 * row['selector_share_one_by_one']:.2f} % of the window), whole loop "
            f"{row['speedup']:.3f}x episodes/s; {verdict}"
        )
    for num_envs, row in ratios["process_speedup"].items():
        print(
            f"  process pool (2 workers) vs in-process at {num_envs} env(s): {row['wall']:.2f}x "
            f"wall, {row['steady']:.2f}x steady (start-up excluded)"
        )


# --- single and vector: the older sections ------------------------------------------------------


def bench_throughput(
    policy: Any, task: str, episodes: int, steps: int, repeats: int
) -> dict[str, Any]:
    from geoaac_gym.harness.evaluation import evaluate
    from geoaac_gym.seeding import episode_seed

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


def print_single(through: dict[str, Any]) -> None:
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


def print_vector(vector: dict[str, Any]) -> None:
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


def _csv(kind: Callable[[str], Any]) -> Callable[[str], list[Any]]:
    def parse(text: str) -> list[Any]:
        return [kind(x) for x in text.split(",") if x]

    return parse


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", metavar="PATH", help="also write the numbers to PATH")
    parser.add_argument(
        "--sections",
        type=_csv(str),
        default=["loop"],
        help=f"comma-separated, of {', '.join(SECTIONS)} (default loop)",
    )
    parser.add_argument(
        "--task", default=None, help="default metaworld/push-v3 (loop), metaworld/reach-v3 (others)"
    )
    parser.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="episodes per run (default 25 for loop, 6 for the others)",
    )
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="steps per episode (default 60 for loop, 200 for the others)",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="repeats, the best reported (default 1 for loop, 3 for the others)",
    )
    parser.add_argument(
        "--selectors",
        type=_csv(str),
        default=["fixed-8", "geoaac"],
        help="loop: comma-separated selector names (default fixed-8,geoaac)",
    )
    parser.add_argument(
        "--num-envs",
        type=_csv(int),
        default=[1, 10, 25],
        help="loop: comma-separated num_envs (default 1,10,25)",
    )
    parser.add_argument(
        "--compare-at",
        type=int,
        default=10,
        help="loop: num_envs of the batched vs one-by-one rows (default 10)",
    )
    parser.add_argument(
        "--process-num-envs",
        type=_csv(int),
        default=[1, 25],
        help="loop: num_envs of the process-pool sweeps (default 1,25)",
    )
    parser.add_argument(
        "--backends",
        type=_csv(str),
        default=["inprocess", "process"],
        help="loop: inprocess and/or process (default both)",
    )
    parser.add_argument("--quick", action="store_true",
                        help="smoke test: loop 4 episodes x 20 steps at 1 and 2 envs (process: 2); others "
                             "2 x 50, 1 repeat")  # fmt: skip
    args = parser.parse_args(argv)
    unknown = set(args.sections) - set(SECTIONS)
    if unknown:
        parser.error(f"--sections must be among {', '.join(SECTIONS)}, got {sorted(unknown)}")
    if args.quick:
        args.episodes, args.steps, args.repeats = args.episodes or 4, args.steps or 20, 1
        args.num_envs, args.process_num_envs, args.compare_at = [1, 2], [2], 2
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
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
    policy = load(POLICY)
    payload: dict[str, Any] = {"machine": info, "config": vars(args), "target_ratio": TARGET_RATIO}

    if "loop" in args.sections:
        loop_args = argparse.Namespace(**vars(args))
        loop_args.episodes = args.episodes or 25
        loop_args.steps = args.steps or 60
        loop_args.repeats = args.repeats or 1
        task = args.task or "metaworld/push-v3"
        print(
            f"\nWhole loop on {task}: {loop_args.episodes} episodes x {loop_args.steps} steps "
            f"(stop_on_success=False), policy {POLICY}, best of {loop_args.repeats}"
        )
        loop = bench_loop(policy, task, loop_args)
        print_loop_summary(loop)
        payload["loop"] = {"task": task, **loop}

    task = args.task or "metaworld/reach-v3"
    episodes, steps, repeats = args.episodes or 6, args.steps or 200, args.repeats or 3
    if args.quick:
        episodes, steps = 2, 50
    if "single" in args.sections:
        print(
            f"\nThroughput on {task}: {episodes} episodes x {steps} steps, num_envs=1, "
            f"best of {repeats}"
        )
        through = bench_throughput(policy, task, episodes, steps, repeats)
        print_single(through)
        payload["throughput"] = through
    if "vector" in args.sections:
        print(
            f"\nSide-by-side envs (geoaac, {episodes} episodes x {steps} steps, best of "
            f"{repeats}; rate = env steps / wall of the evaluate call)"
        )
        vector = bench_vector(policy, task, episodes, steps, repeats)
        print_vector(vector)
        payload["vector"] = vector

    if args.json:
        with open(args.json, "w") as f:
            json.dump(payload, f, indent=2)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
