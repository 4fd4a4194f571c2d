"""The default ``geoaac-gym compare``, in this process against the default backend, in one run.

Run from the repository root (``MUJOCO_GL=egl``)::

    .venv/bin/python benchmarks/bench_compare.py                 # both variants (~4 min, 2 cores)
    .venv/bin/python benchmarks/bench_compare.py --rounds 2      # A B, then B A
    .venv/bin/python benchmarks/bench_compare.py --json out.json # also write every number
    .venv/bin/python benchmarks/bench_compare.py --quick         # smoke test: 2 episodes

Each variant is the command a user types, run as a fresh process into a fresh run directory,
one after the other so that both see the same machine: ``--backend inprocess`` (one process,
what ``compare`` did before it used the cores) and no backend option at all (the default: a
worker process per core, :func:`geoaac_gym.harness.cores.resolve_backend`;
``GEOAAC_GYM_WORKERS`` is removed from the environment). *wall* is the command's wall time,
start-up and report included; *CPU s* the CPU time of its processes (workers included). Every run's ``episodes.jsonl`` must hold the first run's
records, bit for bit but for the timing fields (``seconds``, ``policy_seconds``): the script
says how many match and fails if one does not. Other work on a shared machine slows both
variants, so each run also gives *others*: the cores the rest of the machine kept busy on
average while it ran (``/proc/stat``'s busy time less the CPU time of the command's own
processes, sampled every 0.2 s), beside the load average before it; ``--rounds 2`` runs the
variants A B B A, so that a change of load hits both.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_core import machine  # noqa: E402

from geoaac_gym.harness.evaluation import TIMING_FIELDS  # noqa: E402

#: (name, the options it adds to ``geoaac-gym compare``).
VARIANTS = (
    ("in-process (--backend inprocess)", ["--backend", "inprocess"]),
    ("default (a worker per core)", []),
)
#: ``--quick``: the default job cut to two episodes per task and method.
QUICK = ["--episodes", "2", "--num-envs", "2"]


def machine_busy_seconds() -> float:
    """The CPU seconds every core of the machine has been busy since boot (``/proc/stat``)."""
    with open("/proc/stat") as f:
        ticks = [int(x) for x in f.readline().split()[1:]]
    return (sum(ticks) - ticks[3] - ticks[4]) / os.sysconf("SC_CLK_TCK")  # not idle, iowait


def process_times() -> dict[int, tuple[int, float]]:
    """``{pid: (parent pid, CPU seconds so far)}`` of every process."""
    tick, out = os.sysconf("SC_CLK_TCK"), {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # it ended
            continue
        out[int(entry)] = (int(fields[1]), (int(fields[11]) + int(fields[12])) / tick)
    return out


class TreeCPU:
    """The CPU seconds of the process ``root`` and its descendants, sampled in a thread
    until :meth:`stop` (a process's last sample counts: at most one period of it is lost)."""

    def __init__(self, root: int, period: float = 0.2) -> None:
        self.root, self.period, self.seen = root, period, {root: 0.0}
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._sample, daemon=True)
        self.thread.start()

    def _sample(self) -> None:
        while not self.done.wait(self.period):
            times = process_times()
            for pid, (parent, seconds) in sorted(times.items()):
                if pid in self.seen or parent in self.seen:
                    self.seen[pid] = max(self.seen.get(pid, 0.0), seconds)

    def stop(self) -> float:
        self.done.set()
        self.thread.join()
        return sum(self.seen.values())


def run_variant(options: list[str], out: Path) -> dict[str, Any]:
    """Run ``geoaac-gym compare OPTIONS --out OUT --overwrite`` as a new process; its wall
    time, the cores others kept busy meanwhile, what ``run.json`` says it ran with, and its
    records by key."""
    env = {k: v for k, v in os.environ.items() if k != "GEOAAC_GYM_WORKERS"}
    command = [sys.executable, "-m", "geoaac_gym.cli", "compare", *options]
    command += ["--out", str(out), "--overwrite", "--quiet"]
    load, busy = os.getloadavg(), machine_busy_seconds()
    started = time.perf_counter()
    process = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    tree = TreeCPU(process.pid)
    _, stderr = process.communicate()
    wall = time.perf_counter() - started
    own = tree.stop()
    others = (machine_busy_seconds() - busy - own) / wall
    if process.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({process.returncode}):\n{stderr}")
    run = json.loads((out / "run.json").read_text())
    records = {}
    for line in (out / "episodes.jsonl").read_text().splitlines():
        episode = json.loads(line)
        key = (episode["task"], episode["method"], episode["episode"])
        records[key] = {k: v for k, v in episode.items() if k not in TIMING_FIELDS}
    return {
        "command": command[2:],
        "backend": run["backend"],
        "workers": run["workers"],
        "wall_s": round(wall, 1),
        "own_cpu_s": round(own, 1),
        "others_cores": round(max(others, 0.0), 2),
        "load_before": [round(x, 2) for x in load],
        "records": records,
    }


def run_rounds(rounds: int, extra: list[str], base: Path) -> list[dict[str, Any]]:
    """``rounds`` rounds of every variant, the order reversed every other round."""
    runs = []
    order = list(enumerate(VARIANTS))
    for round_ in range(rounds):
        for index, (name, options) in order[::-1] if round_ % 2 else order:
            result = run_variant([*options, *extra], base / f"variant-{index}")
            runs.append({"variant": name, "round": round_, **result})
    return runs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=1, help="rounds of both variants")
    parser.add_argument("--json", metavar="PATH", help="also write every number to PATH")
    parser.add_argument("--quick", action="store_true", help="2 episodes per task and method")
    parser.add_argument(
        "--workdir", metavar="DIR", help="where the run directories go (default: a temporary one)"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-compare-") as temporary:
        runs = run_rounds(args.rounds, QUICK if args.quick else [], Path(args.workdir or temporary))
    reference = runs[0]["records"]
    same = min(sum(reference[k] == run["records"].get(k) for k in reference) for run in runs)
    complete = all(len(run.pop("records")) == len(reference) for run in runs)
    info = machine()
    print(f"machine: {info['cpu']}, {info['cores_usable']} usable cores, {info['platform']}")
    print(
        f"{'variant':34} {'backend':10} {'workers':>7} {'wall s':>7} {'CPU s':>6} {'others':>6}"
        "  load before (1/5/15 min)"
    )
    for run in runs:
        load = " / ".join(f"{x:.2f}" for x in run["load_before"])
        print(
            f"{run['variant']:34} {run['backend']:10} {run['workers']:>7} {run['wall_s']:>7.1f}"
            f" {run['own_cpu_s']:>6.1f} {run['others_cores']:>6.2f}  {load}"
        )
    serial, default = (min(r["wall_s"] for r in runs if r["variant"] == n) for n, _ in VARIANTS)
    print(
        f"best wall: {serial:.1f} s in-process, {default:.1f} s default ({serial / default:.2f}x);"
        f" identical records: {same}/{len(reference)} in every run (timing fields aside)"
    )
    if args.json:
        summary = {"machine": info, "runs": runs, "identical": same, "records": len(reference)}
        Path(args.json).write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if complete and same == len(reference) else 1


if __name__ == "__main__":
    sys.exit(main())
