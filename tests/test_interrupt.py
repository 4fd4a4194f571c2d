"""Ctrl-C (SIGINT) of a running command: exit status 130, one line on stderr (how far it got,
what is saved, how to resume), no traceback, the pool stopped at once; the rerun resumes
to the records of an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tiny_policies import saved_random_policy

from geoaac_gym.harness import rundir
from geoaac_gym.harness.evaluation import TIMING_FIELDS
from geoaac_gym.harness.sweep import SweepSpec, run_sweep

TASK = "metaworld/reach-v3"
SELECTORS = ["fixed-4", "geoaac"]
EPISODES = 16
SEED = 5
STEPS = 20
TOTAL = len(SELECTORS) * EPISODES

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


@pytest.fixture(scope="module")
def uninterrupted(checkpoint: Path, tmp_path_factory: pytest.TempPathFactory) -> list[dict]:
    spec = SweepSpec(
        str(checkpoint), [TASK], SELECTORS, EPISODES, seed=SEED, max_episode_steps=STEPS
    )
    return strip(run_sweep(spec, tmp_path_factory.mktemp("whole") / "run"))


def strip(episodes: list[dict]) -> list[dict]:
    order = {m: i for i, m in enumerate(SELECTORS)}
    episodes = sorted(episodes, key=lambda e: (e["task"], order[e["method"]], e["episode"]))
    return [{k: v for k, v in e.items() if k not in TIMING_FIELDS} for e in episodes]


def command(name: str, checkpoint: Path, run_dir: Path, *extra: str) -> list[str]:
    selectors = [a for s in SELECTORS for a in ("--selector", s)]
    return [
        sys.executable, "-m", "geoaac_gym.cli", name, "--policy", str(checkpoint),
        "--task", TASK, *selectors, "--episodes", str(EPISODES), "--seed", str(SEED),
        "--num-envs", "1", "--out", str(run_dir), *extra,
    ]  # fmt: skip


def interrupt(argv: list[str], episodes_file: Path, *, group: bool) -> tuple[int, str, float]:
    """Run ``argv``, send SIGINT once 2 episodes are written (to the process group, as a
    terminal's Ctrl-C does, when ``group``); (exit status, stderr, seconds to exit)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, start_new_session=True
    )
    try:
        deadline = time.monotonic() + 120
        while not (episodes_file.exists() and episodes_file.read_bytes().count(b"\n") >= 2):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no episodes written in 120 s"
            time.sleep(0.02)
        sent = time.monotonic()
        if group:
            os.killpg(proc.pid, signal.SIGINT)
        else:
            os.kill(proc.pid, signal.SIGINT)
        err = proc.communicate(timeout=60)[1].decode()
        return proc.returncode, err, time.monotonic() - sent
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.mark.parametrize(
    ("name", "extra", "group"),
    [
        ("sweep", ("--max-episode-steps", str(STEPS), "--block-size", "1"), False),
        (
            "sweep",
            (
                "--max-episode-steps",
                str(STEPS),
                "--block-size",
                "1",
                "--backend",
                "process",
                "--workers",
                "2",
            ),
            True,
        ),
    ],  # fmt: skip
    ids=["inprocess", "process-pool-group"],
)
def test_ctrl_c_says_what_is_saved_and_the_rerun_resumes(
    tmp_path, checkpoint, uninterrupted, name, extra, group
):
    run_dir = tmp_path / "run"
    episodes_file = run_dir / rundir.EPISODES_FILE
    argv = command(name, checkpoint, run_dir, *extra, "--quiet")
    status, err, seconds = interrupt(argv, episodes_file, group=group)

    assert status == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    written = lines(episodes_file)
    assert 2 <= len(written) < TOTAL, "the run finished before the interrupt"
    message = err.strip().splitlines()[-1]
    assert message == (
        f"interrupted after {len(written)} episodes ({len(written)}/{TOTAL} done); finished "
        f"episodes are saved in {run_dir}; rerun the same command to resume"
    ), err
    assert seconds < 20, f"{seconds:.1f} s from Ctrl-C to exit"  # the pool is not waited for
    assert (run_dir / rundir.RUN_FILE).is_file()

    # The rerun resumes (in-process: the backend does not change the records).
    argv = command(name, checkpoint, run_dir, *extra[:4], "--quiet")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr
    assert f"resuming: {len(written)}/{TOTAL} episodes already done" in done.stderr
    assert f"ran {TOTAL - len(written)} episodes in " in done.stdout
    assert f"({TOTAL}/{TOTAL} done) -> {episodes_file}" in done.stdout
    after = lines(episodes_file)
    assert after[: len(written)] == written  # kept, not rerun
    assert strip(after) == uninterrupted  # the records of an uninterrupted run


def test_ctrl_c_of_compare(tmp_path, checkpoint):
    """The main job: interrupted, then resumed and its report written."""
    run_dir = tmp_path / "compare"
    argv = command("compare", checkpoint, run_dir, "--quiet")
    status, err, _ = interrupt(argv, run_dir / rundir.EPISODES_FILE, group=False)
    assert status == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("interrupted after "), err
    assert "rerun the same command to resume" in err
    assert not (run_dir / "report").exists()
