"""Policy benchmark: milliseconds per chunk of the reference flow policy.

Run from the repository root::

    .venv/bin/python benchmarks/bench_policy.py                    # the bundled MT10 policy
    .venv/bin/python benchmarks/bench_policy.py --policy CKPT --json out.json --threads 2

For B = 1 and 16 observations and N = 1 and 20 samples per observation, the time of one
``predict_batch`` call (T = 8 Euler steps, the velocity trace recorded; with and without the
attention map), the best and the median over ``--repeats`` repeats. "per chunk" divides by B:
the cost of one decision of one env. Inference only: no env. One torch thread unless
``--threads N`` (``--threads 0``: torch's default, one per core), as the evaluation commands
run and as the documented figures (benchmarks/README.md) were measured.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_core import machine  # noqa: E402


def time_call(fn, repeats: int) -> tuple[float, float]:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times), statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    import torch

    from geoaac_gym.policies import load

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy", default="metaworld-mt10", help="bundled name or checkpoint dir")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch threads (default 1, as the evaluation commands and the documented figures; "
        "0: torch's default, one per core)",
    )  # fmt: skip
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args(argv)
    if args.threads < 0:
        parser.error(f"--threads must be an integer >= 0, got {args.threads}")
    if args.threads:
        torch.set_num_threads(args.threads)
    policy = load(args.policy)
    task = policy.tasks[0] if policy.tasks else None
    obs = np.random.default_rng(0).normal(size=(16, policy.config.obs_dim))
    rows = []
    for b in (1, 16):
        for n in (1, 20):
            for attention in (False, True):
                rngs = [np.random.default_rng(i) for i in range(b)]

                def call(b=b, n=n, attention=attention, rngs=rngs):
                    policy.predict_batch(
                        obs[:b], tasks=task, num_samples=n, record_attention=attention, rngs=rngs
                    )

                best, median = time_call(call, args.repeats)
                rows.append(
                    {
                        "B": b,
                        "N": n,
                        "attention": attention,
                        "ms_call_best": 1e3 * best,
                        "ms_call_median": 1e3 * median,
                        "ms_per_chunk_best": 1e3 * best / b,
                    }
                )
                print(
                    f"B={b:2d} N={n:2d} attention={attention!s:5}  {1e3 * best:8.2f} ms/call (median {1e3 * median:8.2f})  {1e3 * best / b:7.2f} ms/chunk"
                )
    info = {
        **machine(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "policy": args.policy,
        "parameters": sum(p.numel() for p in policy.model.parameters()),
        "config": policy.config.to_dict(),
    }
    print(
        f"\n{info['cpu']}, {info['cores_usable']} usable cores, torch {info['torch']} with {info['torch_threads']} threads"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": info, "rows": rows}, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
