"""``--policy lerobot:DIR`` end to end: the tiny SmolVLA on ``metaworld/push-v3`` with pixels.

Two episodes each of GeoAAC, MS and SA (success is irrelevant with random weights: the
pipeline is the point): the records exist, their horizons are in 1..H, and a rerun gives
the same records. The fast tests run ``geoaac-gym eval`` and ``sweep`` in-process with
``--max-episode-steps 8``; the full-length ``eval`` in a subprocess (500-step episodes, 4-7
min on 2 busy cores) is marked slow. Skipped without LeRobot.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # before huggingface_hub is imported: no hub

import pytest

lerobot = pytest.importorskip("lerobot")

from lerobot_smolvla import tiny_smolvla  # noqa: E402

from geoaac_gym.cli import main  # noqa: E402
from geoaac_gym.harness.evaluation import TIMING_FIELDS  # noqa: E402

H = 8  # the tiny SmolVLA's chunk
TASK, SELECTORS = "metaworld/push-v3", ("geoaac", "ms", "sa")


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    return tiny_smolvla(tmp_path_factory.mktemp("smolvla"), chunk_size=H)


def _selector_args(selectors=SELECTORS):
    return [arg for name in selectors for arg in ("--selector", name)]


def _records(run_dir: Path) -> list[dict]:
    """The run's episode records, in a fixed order, without their measured times."""
    lines = (run_dir / "episodes.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines if line.strip()]
    for record in records:
        for field in TIMING_FIELDS:
            record.pop(field)
    return sorted(records, key=lambda r: (r["method"], r["episode"]))


def _check(records: list[dict], selectors=SELECTORS, max_length=500) -> None:
    assert sorted({r["method"] for r in records}) == sorted(selectors)
    for method in selectors:
        mine = [r for r in records if r["method"] == method]
        assert [r["episode"] for r in mine] == [0, 1] and all(r["task"] == TASK for r in mine)
        for r in mine:
            assert r["horizons"] and all(1 <= h <= H for h in r["horizons"]), method
            assert len(r["horizons"]) == r["inferences"]
            assert sum(r["horizons"]) >= r["length"] and 1 <= r["length"] <= max_length
    # SmolVLA's action tokens attend causally: SA's forward pointer holds at row 0 (μ_0 = 0),
    # so its horizon is 1 unless the backward pointer meets it (then H).
    assert {h for r in records if r["method"] == "sa" for h in r["horizons"]} <= {1, H}


@pytest.mark.parametrize("command", ["eval", "sweep"])
def test_short_episodes_run_and_rerun_identically(policy_dir, tmp_path, command):
    def run(out: Path) -> list[dict]:
        argv = [
            command, "--policy", f"lerobot:{policy_dir}", "--task", TASK, *_selector_args(),
            "--episodes", "2", "--max-episode-steps", "8", "--out", str(out), "--quiet",
        ]  # fmt: skip
        assert main(argv) == 0
        return _records(out)

    first = run(tmp_path / "first")
    _check(first, max_length=8)
    assert run(tmp_path / "second") == first
    assert json.loads((tmp_path / "first" / "run.json").read_text())["spec"]["policy"] == (
        f"lerobot:{policy_dir}"
    )


@pytest.mark.slow  # 6 episodes of 500 steps, then 2 again: 4-7 min on 2 busy cores
def test_eval_command_runs_full_episodes_and_reruns_identically(policy_dir, tmp_path):
    def run(out: Path, selectors) -> list[dict]:
        command = [
            sys.executable, "-m", "geoaac_gym.cli", "eval", "--policy", f"lerobot:{policy_dir}",
            "--task", TASK, *_selector_args(selectors), "--episodes", "2", "--out", str(out),
            "--quiet",
        ]  # fmt: skip
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=1500)
        assert done.returncode == 0, done.stderr[-3000:]
        return _records(out)

    records = run(tmp_path / "all", SELECTORS)
    _check(records)
    again = run(tmp_path / "geoaac", ("geoaac",))  # the shortest of the three to rerun
    assert again == [r for r in records if r["method"] == "geoaac"]
