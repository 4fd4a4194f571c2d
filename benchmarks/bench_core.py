"""Core benchmark: µs per horizon decision for each selector, and the wrapper's overhead.

Run from the repository root::

    .venv/bin/python benchmarks/bench_core.py              # prints the table
    .venv/bin/python benchmarks/bench_core.py --json out.json
    .venv/bin/python benchmarks/bench_core.py --quick      # fewer repeats (smoke test)

What is measured (see benchmarks/README.md):

1. Decision cost of each selector (fixed-8, geoaac, geoaac-uncorrected, ms, sa) at H=16,
   T=8, D=7, N=20 with ``ActionLayout(translation=(0,1,2), rotation=(3,4,5), gripper=6)``
   and bounds [-1, 1]: ``select`` on a pre-built ChunkPrediction (one decision); the loop
   of ``select`` over 64 pre-built predictions and ``select_batch`` on the pre-built
   ChunkBatch of the same 64, each divided by 64 (per env), timed side by side in the same
   run, and their ratio (batch / loop; the two give the same decisions bit for bit). Each
   number is the best (and median) of ``--repeats`` timeit repeats, each long enough.
2. Wrapper overhead on Reacher-v5 with Fixed(16) and chunks of 16: ``wrapper.step(chunk)``
   against a hand-written loop of ``env.step`` over the same 16 actions (reward summed,
   termination checked), on two envs reset with the same seed that therefore run the same
   trajectory. The two are timed in alternating blocks (order swapped every repeat) and the
   overhead is the median over repeats of (wrapper time / loop time - 1).

Targets: GeoAAC <= 50 µs per decision, <= 5 µs per env batched; wrapper overhead <= 10 %.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import timeit
import warnings
from typing import Any

import numpy as np

H, T, D, N, BATCH = 16, 8, 7, 20, 64
SELECTORS = ("fixed-8", "geoaac", "geoaac-uncorrected", "ms", "sa")
TARGETS = {"geoaac_single_us": 50.0, "geoaac_batch_us_per_env": 5.0, "wrapper_overhead_pct": 10.0}


# --- machine ----------------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    import gymnasium

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    info = {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores_logical": os.cpu_count(),
        "cores_usable": usable,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "gymnasium": gymnasium.__version__,
    }
    try:
        import mujoco

        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    return info


# --- selectors --------------------------------------------------------------------------------


def inputs(seed: int = 0):
    """Realistic-looking fields: small delta actions, a velocity trace whose later actions
    vary more over denoising (GeoAAC's boundary lands inside the chunk), N samples and a
    row-stochastic attention map. Returns (single dict, batch dict)."""
    rng = np.random.default_rng(seed)

    def one(lead: tuple[int, ...]) -> dict[str, np.ndarray]:
        actions = rng.uniform(-0.3, 0.3, (*lead, H, D))
        ramp = np.linspace(0.2, 2.0, H)[:, None]
        velocities = rng.normal(size=(*lead, T, H, D)) * ramp
        samples = actions[..., None, :, :] + 0.1 * rng.normal(size=(*lead, N, H, D))
        logits = rng.normal(scale=3.0, size=(*lead, H, H))
        attention = np.exp(logits - logits.max(axis=-1, keepdims=True))
        attention /= attention.sum(axis=-1, keepdims=True)
        return {
            "actions": actions,
            "velocities": velocities,
            "samples": np.clip(samples, -1, 1),
            "attention": attention,
        }

    return one(()), one((BATCH,))


def time_call(fn, repeats: int, min_time: float) -> tuple[float, float]:
    """(best, median) seconds per call over ``repeats`` timeit repeats of >= ``min_time`` each.

    The best repeat is what the targets are judged on, as timeit advises: on a shared VM
    interference only ever adds time. The median shows how much this run was disturbed."""
    timer = timeit.Timer(fn)
    number = 1
    while timer.timeit(number) < min_time:  # like Timer.autorange, with our own floor
        number *= 2
    per_call = [t / number for t in timer.repeat(repeats, number)]
    return min(per_call), statistics.median(per_call)


def bench_selectors(repeats: int, min_time: float) -> dict[str, dict[str, Any]]:
    from geoaac_gym import ActionLayout, ChunkBatch, ChunkPrediction
    from geoaac_gym.selectors import make_selector

    layout = ActionLayout(
        translation=(0, 1, 2), rotation=(3, 4, 5), gripper=6, low=-np.ones(D), high=np.ones(D)
    )
    single, batch = inputs()
    results = {}
    for name in SELECTORS:
        selector = make_selector(name)
        fields = ("actions", *selector.required_fields)
        pred = ChunkPrediction(**{k: single[k] for k in fields})
        chunks = ChunkBatch(**{k: batch[k] for k in fields})
        preds = [chunks[i] for i in range(BATCH)]  # built once: the loop times select alone
        horizon = selector.select(pred, layout).horizon
        horizons = [d.horizon for d in selector.select_batch(chunks, layout)]
        same = horizons == [selector.select(p, layout).horizon for p in preds]
        one, one_median = time_call(
            lambda s=selector, p=pred: s.select(p, layout), repeats, min_time
        )
        loop, loop_median = time_call(
            lambda s=selector, ps=preds: [s.select(p, layout) for p in ps], repeats, min_time
        )
        many, many_median = time_call(
            lambda s=selector, b=chunks: s.select_batch(b, layout), repeats, min_time
        )
        results[name] = {
            "single_us": one * 1e6,
            "single_us_median": one_median * 1e6,
            "loop_us_per_env": loop * 1e6 / BATCH,
            "loop_us_per_env_median": loop_median * 1e6 / BATCH,
            "batch_us_per_env": many * 1e6 / BATCH,
            "batch_us_per_env_median": many_median * 1e6 / BATCH,
            "batch_us_total": many * 1e6,
            "batch_vs_loop": many / loop,
            "batch_vs_loop_median": many_median / loop_median,
            "horizon_single": horizon,
            "horizon_batch_mean": float(np.mean(horizons)),
            "batch_horizons_equal_loop": same,
        }
    return results


# --- wrapper overhead -------------------------------------------------------------------------


def bench_wrapper(repeats: int, chunks_per_block: int) -> dict[str, Any]:
    """Pairs of short blocks (loop, wrapper; order swapped every pair) on two envs that run
    the same trajectory; the overhead is the median over pairs of wrapper / loop - 1, which
    a preemption hitting one block of a pair cannot move much."""
    import gymnasium as gym

    from geoaac_gym import ChunkedExecutionWrapper
    from geoaac_gym.selectors import Fixed

    steps_limit = 10**9  # no truncation inside the measurement
    plain = gym.make("Reacher-v5", max_episode_steps=steps_limit)
    wrapped = ChunkedExecutionWrapper(
        gym.make("Reacher-v5", max_episode_steps=steps_limit), Fixed(16), chunk_size=16
    )
    rng = np.random.default_rng(0)
    pool = rng.uniform(-1, 1, (64, 16, plain.action_space.shape[0])).astype(np.float32)
    wrapped_chunks = [{"actions": chunk} for chunk in pool]

    def run_loop(count: int, offset: int) -> float:
        start = time.perf_counter()
        for i in range(count):
            total = 0.0
            for action in pool[(offset + i) % len(pool)]:  # the hand-written chunk loop
                _, reward, terminated, truncated, _ = plain.step(action)
                total += float(reward)
                if terminated or truncated:
                    break
        return time.perf_counter() - start

    def run_wrapper(count: int, offset: int) -> float:
        start = time.perf_counter()
        for i in range(count):
            wrapped.step(wrapped_chunks[(offset + i) % len(pool)])
        return time.perf_counter() - start

    plain.reset(seed=0)
    wrapped.reset(seed=0)
    run_loop(chunks_per_block, 0)  # warm-up; the same actions on both: the same trajectory
    run_wrapper(chunks_per_block, 0)
    loops, wraps, ratios = [], [], []
    for rep in range(repeats):
        offset = (rep + 1) * chunks_per_block
        if rep % 2:
            w = run_wrapper(chunks_per_block, offset)
            p = run_loop(chunks_per_block, offset)
        else:
            p = run_loop(chunks_per_block, offset)
            w = run_wrapper(chunks_per_block, offset)
        loops.append(p)
        wraps.append(w)
        ratios.append(w / p - 1.0)
    same = bool(
        np.array_equal(plain.unwrapped.data.qpos, wrapped.unwrapped.data.qpos)
        and np.array_equal(plain.unwrapped.data.qvel, wrapped.unwrapped.data.qvel)
    )
    per_chunk = 1e6 / chunks_per_block
    quartiles = statistics.quantiles(ratios, n=4)
    return {
        "selector": "fixed-16",
        "chunk_size": 16,
        "env_steps_per_chunk": 16,
        "chunks_per_block": chunks_per_block,
        "pairs": repeats,
        "loop_us_per_chunk": statistics.median(loops) * per_chunk,
        "wrapper_us_per_chunk": statistics.median(wraps) * per_chunk,
        "overhead_us_per_chunk": statistics.median(w - p for w, p in zip(wraps, loops, strict=True))
        * per_chunk,
        "overhead_pct": statistics.median(ratios) * 100.0,
        "overhead_pct_q1": quartiles[0] * 100.0,
        "overhead_pct_q3": quartiles[2] * 100.0,
        "overhead_pct_of_minima": (min(wraps) / min(loops) - 1.0) * 100.0,
        "env_steps_per_s_loop": 16 * chunks_per_block / statistics.median(loops),
        "same_final_state": same,
    }


# --- where GeoAAC's time goes (--profile) -------------------------------------------------------


def _geoaac_stages(actions: np.ndarray, velocities: np.ndarray, batched: bool) -> dict:
    from geoaac_gym import ActionLayout, ChunkBatch, ChunkPrediction, geometry
    from geoaac_gym.selectors import GeoAAC

    layout = ActionLayout(
        translation=(0, 1, 2), rotation=(3, 4, 5), gripper=6, low=-np.ones(D), high=np.ones(D)
    )
    selector = GeoAAC()
    weights = geometry.temporal_weights(T)
    pred = (ChunkBatch if batched else ChunkPrediction)(actions, velocities=velocities)
    profile = geometry.prefix_geometry(velocities, None, weights)
    motion = geometry.chunk_motion(actions, layout)
    rotations = np.ascontiguousarray(actions[..., [3, 4, 5]])
    quats = geometry.axis_angle_to_quaternion(rotations)
    decide = selector.select_batch if batched else selector.select
    stages = {
        "select (whole decision)": lambda: decide(pred, layout),
        "prefix_geometry (Eqs. 2-5)": lambda: geometry.prefix_geometry(velocities, None, weights),
        "  local_variation (Eq. 2)": lambda: geometry.local_variation(velocities),
        "  prefix_velocity_norms": lambda: geometry.prefix_velocity_norms(velocities),
        "boundary (Eqs. 7-10)": lambda: geometry.boundary(profile),
        "  cumulative_evidence (Eq. 9)": lambda: geometry.cumulative_evidence(
            geometry.positive_growth(geometry.relative_growth(profile))
        ),
        "chunk_motion (Eq. 11)": lambda: geometry.chunk_motion(actions, layout),
        "  translation part only": lambda: geometry.chunk_motion(actions, ActionLayout()),
        "  axis_angle_to_quaternion": lambda: geometry.axis_angle_to_quaternion(rotations),
    }
    stages["  left-multiplication matrices L(q)"] = lambda: geometry.quaternion_left_matrix(quats)
    left = geometry.quaternion_left_matrix(quats)
    stages["  compose_left_matrices (log2 H matmuls)"] = lambda: geometry.compose_left_matrices(
        left
    )
    stages["motion_level + motion_lower_bound"] = lambda: (
        geometry.motion_level(motion, 3.0),
        geometry.motion_lower_bound(motion, H, 4, 3.0),
    )
    return stages


def profile_geoaac(repeats: int, min_time: float) -> dict[str, dict[str, float]]:
    """µs of each stage of one GeoAAC decision, single and batched (all 64 envs), through
    the geometry functions GeoAAC calls, on the same inputs as the selector benchmark."""
    single, batch = inputs()
    out = {}
    for label, data, batched in (("single", single, False), ("batch", batch, True)):
        stages = _geoaac_stages(data["actions"], data["velocities"], batched)
        out[label] = {
            name: time_call(fn, repeats, min_time)[0] * 1e6 for name, fn in stages.items()
        }
    return out


# --- report -----------------------------------------------------------------------------------


def verdict(value: float, target: float) -> str:
    return "PASS" if value <= target else "MISS"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", metavar="PATH", help="also write the numbers to PATH")
    parser.add_argument("--repeats", type=int, default=15, help="timeit repeats (best judged)")
    parser.add_argument("--min-time", type=float, default=0.1, help="seconds per repeat")
    parser.add_argument("--pairs", type=int, default=80, help="wrapper/loop block pairs")
    parser.add_argument("--chunks", type=int, default=25, help="chunks per timed block")
    parser.add_argument("--quick", action="store_true", help="3 repeats of 0.05 s (smoke test)")
    parser.add_argument(
        "--profile", action="store_true", help="also time each stage of a GeoAAC decision"
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.min_time, args.pairs, args.chunks = 3, 0.05, 10, 10

    warnings.simplefilter("ignore")  # Gymnasium's env-checker notes are not the point here
    info = machine()
    print("Machine")
    for key, value in info.items():
        print(f"  {key:<14} {value}")
    print(
        f"\nSelector decision cost (H={H}, T={T}, D={D}, N={N}; batch of {BATCH}; "
        f"best / median of {args.repeats} repeats)"
    )
    reference = np.ones(16)
    numpy_call_us = time_call(lambda: reference + reference, args.repeats, args.min_time)[0] * 1e6
    info["numpy_call_us"] = round(numpy_call_us, 3)
    print(f"  (machine speed reference: one small NumPy ufunc call = {numpy_call_us:.2f} µs)")
    selectors = bench_selectors(args.repeats, args.min_time)
    print(
        f"  {'selector':<20}{'µs / decision':>16}{'loop µs / env':>16}{'batch µs / env':>17}"
        f"{'batch / loop':>15}{'horizon':>9}"
    )
    for name, row in selectors.items():
        single = f"{row['single_us']:.1f} / {row['single_us_median']:.1f}"
        loop = f"{row['loop_us_per_env']:.1f} / {row['loop_us_per_env_median']:.1f}"
        batched = f"{row['batch_us_per_env']:.2f} / {row['batch_us_per_env_median']:.2f}"
        ratio = f"{row['batch_vs_loop']:.2f} / {row['batch_vs_loop_median']:.2f}"
        print(
            f"  {name:<20}{single:>16}{loop:>16}{batched:>17}{ratio:>15}{row['horizon_single']:>9d}"
        )
        if not row["batch_horizons_equal_loop"]:
            print(f"  WARNING: {name}: select_batch and the loop of select chose other horizons")
    print(f"  (loop and batch: the same {BATCH} envs, side by side in this run; best / median)")

    print(
        f"\nWrapper overhead on Reacher-v5, Fixed(16), chunks of 16 "
        f"({args.pairs} interleaved pairs of {args.chunks}-chunk blocks)"
    )
    wrapper = bench_wrapper(args.pairs, args.chunks)
    print(f"  hand-written env.step loop   {wrapper['loop_us_per_chunk']:9.1f} µs / chunk")
    print(f"  ChunkedExecutionWrapper.step {wrapper['wrapper_us_per_chunk']:9.1f} µs / chunk")
    print(
        f"  overhead                     {wrapper['overhead_us_per_chunk']:9.1f} µs / chunk = "
        f"{wrapper['overhead_pct']:.1f} % (median of pairs; quartiles "
        f"{wrapper['overhead_pct_q1']:.1f} .. {wrapper['overhead_pct_q3']:.1f}; "
        f"ratio of minima {wrapper['overhead_pct_of_minima']:.1f} %)"
    )
    print(f"  env steps/s (loop)           {wrapper['env_steps_per_s_loop']:9.0f}")
    if not wrapper["same_final_state"]:
        print("  WARNING: the two envs did not end in the same state")

    checks = {
        "geoaac_single_us": selectors["geoaac"]["single_us"],
        "geoaac_batch_us_per_env": selectors["geoaac"]["batch_us_per_env"],
        "wrapper_overhead_pct": wrapper["overhead_pct"],
    }
    labels = {
        "geoaac_single_us": "GeoAAC, one decision        ",
        "geoaac_batch_us_per_env": "GeoAAC, per env in a batch  ",
        "wrapper_overhead_pct": "wrapper overhead, Fixed(16) ",
    }
    units = {"geoaac_single_us": "µs", "geoaac_batch_us_per_env": "µs", "wrapper_overhead_pct": "%"}
    print("\nTargets")
    verdicts = {}
    for key, value in checks.items():
        verdicts[key] = verdict(value, TARGETS[key])
        print(
            f"  {labels[key]} {value:8.2f} {units[key]:<2} <= {TARGETS[key]:g} {units[key]:<2}"
            f"  {verdicts[key]}"
        )

    profile = None
    if args.profile:
        profile = profile_geoaac(args.repeats, args.min_time)
        print(f"\nGeoAAC stage by stage (µs; batch = all {BATCH} envs, not per env)")
        print(f"  {'stage':<38}{'single':>10}{'batch':>11}")
        for name in profile["single"]:
            print(f"  {name:<38}{profile['single'][name]:>10.1f}{profile['batch'][name]:>11.1f}")

    if args.json:
        payload = {
            "machine": info,
            "config": {"H": H, "T": T, "D": D, "N": N, "batch": BATCH, **vars(args)},
            "selectors": selectors,
            "wrapper": wrapper,
            "targets": TARGETS,
            "results": checks,
            "verdicts": verdicts,
            "geoaac_profile_us": profile,
        }
        with open(args.json, "w") as f:
            json.dump(payload, f, indent=2)
        print(f"\nwrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
