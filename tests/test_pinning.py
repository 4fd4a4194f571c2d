"""Pinning tests: behaviour the architecture refactor (issue 12) must keep, black-box.

Each test here kills mutants a mutation pass over the harness found surviving: the episode
seeds and policy noise of :func:`evaluate` (a committed golden record), ``stop_on_success``
and "any step successful" (a stub env that succeeds mid-episode), the record order with
batched envs, a sweep record's fields in their order, the resume rules of a sweep
(duplicates, re-emitted keys, fsync before an episode is reported, a changed checkpoint,
``stop_on_success`` passed through), the study's packing (no gzip timestamp, temp + rename)
and summary (wins / losses / p), collect's durable writes, the async wrapper's queue across
``reset`` and a Pareto rival at exactly equal cost.

They use public entry points only; where a fault is injected it is at the ``os`` level
(``os.fsync``, ``os.replace``), so that the tests survive functions moving between modules.

The golden record ``tests/data/evaluate_golden.json`` is regenerated (only when the change
of records is intended) with ``python tests/test_pinning.py``.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from tiny_policies import random_policy, saved_random_policy

import geoaac_gym
from geoaac_gym.envs.collect import CollectConfig, collect
from geoaac_gym.harness import evaluation
from geoaac_gym.harness.evaluation import TIMING_FIELDS, evaluate
from geoaac_gym.harness.report import pareto_positions
from geoaac_gym.harness.study import import_config, pack_episodes, unpack_episodes, write_summary
from geoaac_gym.harness.sweep import SweepSpec, run_sweep

TASK = "metaworld/reach-v3"
GOLDEN = Path(__file__).parent / "data" / "evaluate_golden.json"
#: The golden runs: name -> evaluate() arguments (policy: ``random_policy(TASK)``).
GOLDEN_RUNS: dict[str, dict[str, Any]] = {
    "geoaac": dict(selector="geoaac", episodes=3, seed=7, max_episode_steps=24),
    "fixed-4": dict(selector="fixed-4", episodes=3, seed=7, max_episode_steps=24),
}
#: Episode limit of the stub env's episodes.
STUB_STEPS = 24

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def policy():
    """The tiny random-weight MetaWorld-shaped policy (obs 39, action 4)."""
    return random_policy(TASK)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


def strip(records: list[Any]) -> list[dict[str, Any]]:
    """Records (or episode dicts) without the wall time."""
    dicts = [r if isinstance(r, dict) else r.to_dict() for r in records]
    return [{k: v for k, v in d.items() if k not in TIMING_FIELDS} for d in dicts]


# --- a stub env that succeeds at one step mid-episode ----------------------------------------


def success_step(seed: int) -> int:
    """The one control step (1-based) at which the stub env's episode reset with ``seed``
    reports success: 3 .. 15, well before the episode limit."""
    return 3 + int(seed) % 13


class SucceedsOnce(gym.Env):
    """MetaWorld-shaped (obs 39, action 4): ``info["success"]`` is true at exactly one step."""

    observation_space = spaces.Box(-np.inf, np.inf, (39,), np.float64)
    action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t, self.at = 0, success_step(seed or 0)
        self.obs = self.np_random.normal(size=39)
        return self.obs.copy(), {}

    def step(self, action):
        self.t += 1
        self.obs = 0.9 * self.obs
        self.obs[:4] += np.asarray(action, dtype=np.float64)
        return self.obs.copy(), float(np.sum(action)), False, False, {"success": self.t == self.at}


@pytest.fixture
def stub_env(monkeypatch: pytest.MonkeyPatch) -> str:
    """``TASK`` made as :class:`SucceedsOnce` (the catalogue name, another env behind it)."""
    spec = gym.envs.registration.EnvSpec(
        TASK,
        entry_point=SucceedsOnce,
        max_episode_steps=STUB_STEPS,
        disable_env_checker=True,
        order_enforce=False,
    )
    monkeypatch.setitem(gym.registry, TASK, spec)
    return TASK


# --- evaluate: the golden record -------------------------------------------------------------


def golden_runs(policy) -> dict[str, list[dict[str, Any]]]:
    runs = {}
    for name, kwargs in GOLDEN_RUNS.items():
        kwargs = dict(kwargs)
        result = evaluate(policy, TASK, kwargs.pop("selector"), **kwargs)
        runs[name] = strip(result.records)
    return runs


def assert_records_match(got: list[dict[str, Any]], want: list[dict[str, Any]]) -> None:
    """Equal, up to float rounding in the return and the diagnostics; everything discrete
    (seeds, horizons, lengths, success) exactly.

    torch's CPU kernels differ in the last bits between CPUs, and the drift grows along an
    episode: the golden record (written on an Intel Xeon) and an AMD EPYC differ by 1.3e-6
    relative in a return and by 6e-4 relative in a late chunk's motion M. So the return is
    compared to 1e-5 relative and the diagnostics to 1e-3, as the study's reproduction test
    does (``tests/test_study.py::test_committed_episodes_reproduce``)."""
    assert [(r["episode"], r["seed"]) for r in got] == [(r["episode"], r["seed"]) for r in want]
    for a, b in zip(got, want, strict=True):
        assert a["episode_return"] == pytest.approx(b["episode_return"], rel=1e-5, abs=1e-9)
        assert a.keys() == b.keys()
        assert a["diagnostics"].keys() == b["diagnostics"].keys()
        for key, values in b["diagnostics"].items():
            assert a["diagnostics"][key] == pytest.approx(values, rel=1e-3, abs=1e-3), key
        skip = ("episode_return", "diagnostics")
        assert {k: v for k, v in a.items() if k not in skip} == {
            k: v for k, v in b.items() if k not in skip
        }


@pytest.fixture(scope="module")
def golden() -> dict[str, list[dict[str, Any]]]:
    return json.loads(GOLDEN.read_text())["runs"]


@pytest.mark.parametrize("name", list(GOLDEN_RUNS))
def test_evaluate_reproduces_the_golden_record(policy, golden, name):
    """Seeds ``episode_seed(seed, i)``, noise from ``policy_rng`` of each episode's seed."""
    kwargs = dict(GOLDEN_RUNS[name])
    result = evaluate(policy, TASK, kwargs.pop("selector"), **kwargs)
    assert_records_match(strip(result.records), golden[name])
    returns = [r["episode_return"] for r in golden[name]]
    assert len(set(returns)) == len(returns)  # the golden episodes differ from one another


def test_batched_and_reordered_runs_give_the_golden_records(policy, golden):
    kwargs = dict(GOLDEN_RUNS["geoaac"])
    selector = kwargs.pop("selector")
    batched = evaluate(policy, TASK, selector, num_envs=2, **kwargs)
    assert_records_match(strip(batched.records), golden["geoaac"])
    # Episode i is episode i whatever ran beside it; records come in episode_ids' order.
    picked = evaluate(policy, TASK, selector, num_envs=2, episode_ids=[2, 0], **kwargs)
    assert_records_match(strip(picked.records), [golden["geoaac"][2], golden["geoaac"][0]])


# --- evaluate: success and stop_on_success ---------------------------------------------------


def test_success_mid_episode_counts_and_stop_on_success_false_runs_on(policy, stub_env):
    result = evaluate(policy, stub_env, "fixed-4", episodes=4, seed=3, stop_on_success=False)
    for record in result.records:
        assert success_step(record.seed) < STUB_STEPS - 4  # not in the last decision
        assert record.success is True  # "any step successful", not the last decision's
        assert record.length == STUB_STEPS and record.inferences == STUB_STEPS // 4


def test_stop_on_success_ends_the_episode_after_the_successful_decision(policy, stub_env):
    result = evaluate(policy, stub_env, "fixed-4", episodes=4, seed=3)  # stop_on_success=True
    for record in result.records:
        decisions = math.ceil(success_step(record.seed) / 4)  # the chunk runs whole
        assert record.success is True
        assert (record.length, record.inferences) == (4 * decisions, decisions)


def test_batched_records_come_in_episode_order_not_finish_order(policy, stub_env):
    finished: list[int] = []
    kwargs = dict(episodes=6, seed=3)
    batched = evaluate(
        policy, stub_env, "fixed-4", num_envs=2, progress=lambda r: finished.append(r.episode),
        **kwargs,
    )  # fmt: skip
    assert finished != sorted(finished)  # the test's premise: episodes finish out of order
    assert [r.episode for r in batched.records] == list(range(6))
    serial = evaluate(policy, stub_env, "fixed-4", num_envs=1, **kwargs)
    assert strip(batched.records) == strip(serial.records)


# --- sweep: resume -----------------------------------------------------------------------------


def sweep_spec(checkpoint: Path, **kwargs: Any) -> SweepSpec:
    options = dict(tasks=[TASK], selectors=["fixed-4"], episodes=3, seed=11)
    return SweepSpec(str(checkpoint), **{**options, **kwargs})


def test_resume_keeps_the_first_record_of_a_duplicated_key(tmp_path, checkpoint, stub_env):
    run_dir = tmp_path / "run"
    first = run_sweep(sweep_spec(checkpoint), run_dir)
    path = run_dir / "episodes.jsonl"
    written = [json.loads(line) for line in path.read_text().splitlines()]
    duplicate = {**written[0], "episode_return": -123.0, "seconds": -1.0}
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(duplicate) + "\n")
    before = path.read_bytes()
    # A resumed sweep keeps the first record of a key written twice; it runs and writes nothing.
    again = run_sweep(sweep_spec(checkpoint), run_dir)
    assert again == first and again[0]["episode_return"] != -123.0
    assert path.read_bytes() == before


def test_a_unit_re_emitting_a_done_key_writes_it_once(tmp_path, checkpoint, stub_env, monkeypatch):
    run_dir = tmp_path / "run"
    full = run_sweep(sweep_spec(checkpoint), run_dir)
    path = run_dir / "episodes.jsonl"
    kept = [line for line in path.read_text().splitlines() if json.loads(line)["episode"] != 2]
    path.write_text("".join(line + "\n" for line in kept))

    real = evaluation.evaluate
    replayed: list[list[int]] = []

    def replaying(policy, task, selector="fixed-8", *, episode_ids=None, **kwargs):
        ids = [0, *(i for i in episode_ids if i != 0)]  # also runs the done episode 0 again
        replayed.append(ids)
        return real(policy, task, selector, episode_ids=ids, **kwargs)

    for module in list(sys.modules.values()):  # wherever evaluate is imported from
        if module.__name__.startswith("geoaac_gym") and getattr(module, "evaluate", None) is real:
            monkeypatch.setattr(module, "evaluate", replaying)
    episodes = run_sweep(sweep_spec(checkpoint), run_dir)
    assert replayed == [[0, 2]]
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    assert [e["episode"] for e in lines] == [0, 1, 2]  # episode 0 not written twice
    assert lines[:2] == [json.loads(line) for line in kept]
    assert strip(episodes) == strip(full)


def test_each_episode_is_fsynced_before_it_is_reported(tmp_path, checkpoint, stub_env, monkeypatch):
    synced: dict[tuple[int, int], int] = {}  # (device, inode) -> largest size fsynced
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        st = os.fstat(fd)
        key = (st.st_dev, st.st_ino)
        synced[key] = max(synced.get(key, -1), st.st_size)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    path = tmp_path / "run" / "episodes.jsonl"
    unsynced: list[int] = []

    def progress(episode: dict[str, Any]) -> None:
        st = os.stat(path)
        if synced.get((st.st_dev, st.st_ino), -1) < st.st_size:
            unsynced.append(episode["episode"])

    episodes = run_sweep(sweep_spec(checkpoint), tmp_path / "run", progress=progress)
    assert len(episodes) == 3 and unsynced == []


def test_a_sweep_record_is_its_method_then_its_episode(tmp_path, checkpoint, stub_env):
    """An ``episodes.jsonl`` line: task, the label, the method's typed fields, the record."""
    run_sweep(sweep_spec(checkpoint, episodes=1), tmp_path / "run")
    (line,) = (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()
    record = json.loads(line)
    assert list(record) == [
        "task",
        "method",
        "method_base",
        "method_kind",
        "method_family",
        "method_options",
        "method_control_of",
        "samples_per_decision",
        "episode",
        "seed",
        "success",
        "episode_return",
        "length",
        "inferences",
        "horizons",
        "seconds",
        "diagnostics",
        "phases",
        "policy_seconds",
    ]
    assert {k: record[k] for k in list(record)[:8]} == {
        "task": TASK,
        "method": "fixed-4",
        "method_base": "fixed",
        "method_kind": "fixed",
        "method_family": "fixed",
        "method_options": {"h": 4},
        "method_control_of": None,
        "samples_per_decision": 0,
    }


def test_resume_refuses_a_changed_checkpoint_config(tmp_path, checkpoint, stub_env):
    ckpt = Path(shutil.copytree(checkpoint, tmp_path / "ckpt"))
    run_dir = tmp_path / "run"
    run_sweep(sweep_spec(ckpt, episodes=2), run_dir)
    before = (run_dir / "episodes.jsonl").read_bytes()
    config = ckpt / "config.json"
    config.write_text(config.read_text() + "\n")  # the same settings, other bytes
    with pytest.raises(ValueError, match=r"the checkpoint .* changed since .*config\.json"):
        run_sweep(sweep_spec(ckpt, episodes=2), run_dir)
    assert (run_dir / "episodes.jsonl").read_bytes() == before


def test_sweep_passes_stop_on_success_through(tmp_path, checkpoint, stub_env):
    on = run_sweep(sweep_spec(checkpoint), tmp_path / "on")
    off = run_sweep(sweep_spec(checkpoint, stop_on_success=False), tmp_path / "off")
    assert all(e["success"] for e in on + off)
    assert [e["length"] for e in on] == [4 * math.ceil(success_step(e["seed"]) / 4) for e in on]
    assert [e["length"] for e in off] == [STUB_STEPS] * 3


# --- study: packing and the summary ------------------------------------------------------------


def write_plain(run_dir: Path, n: int = 3) -> list[dict[str, Any]]:
    run_dir.mkdir(parents=True, exist_ok=True)
    records = [
        {"task": TASK, "method": "fixed-4", "episode": i, "seed": i, "success": i % 2 == 0}
        for i in range(n)
    ]
    (run_dir / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    return records


def test_pack_has_no_timestamp_and_is_byte_identical_later(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    records = write_plain(run_dir)
    packed = pack_episodes(run_dir)
    data = packed.read_bytes()
    assert data[:3] == b"\x1f\x8b\x08"  # gzip, deflate
    assert data[4:8] == b"\x00\x00\x00\x00"  # MTIME 0
    assert not data[3] & 0x08  # no file name in the header
    assert [json.loads(x) for x in gzip.decompress(data).splitlines()] == records
    unpack_episodes(run_dir)
    later = time.time() + 10_000.0
    monkeypatch.setattr(time, "time", lambda: later)  # packing much later: the same bytes
    assert pack_episodes(run_dir).read_bytes() == data


def test_pack_is_temp_and_rename_an_interrupted_pack_leaves_both_files(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    write_plain(run_dir, 2)
    old = pack_episodes(run_dir).read_bytes()  # an earlier pack ...
    unpack_episodes(run_dir)
    write_plain(run_dir, 3)  # ... and a resumed run that appended since
    plain = (run_dir / "episodes.jsonl").read_bytes()

    def failing_replace(src, dst, *args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="No space left"):
        pack_episodes(run_dir)
    assert (run_dir / "episodes.jsonl.gz").read_bytes() == old  # not half-written
    assert (run_dir / "episodes.jsonl").read_bytes() == plain  # not removed
    monkeypatch.undo()
    assert len(gzip.decompress(pack_episodes(run_dir).read_bytes()).splitlines()) == 3


def mcnemar(b: int, c: int) -> float:
    n = b + c
    return min(1.0, 2 * sum(math.comb(n, k) for k in range(min(b, c) + 1)) / 2**n)


def test_summary_reports_pooled_wins_losses_and_exact_p(tmp_path):
    tasks = ("metaworld/reach-v3", "metaworld/push-v3")
    successes = {  # per task, ten paired episodes
        "geoaac": ("1111110000", "1100000000"),
        "fixed-8": ("0000111000", "0111000000"),  # A: 4 wins, 1 loss; B: 1 win, 2 losses
        "ms": ("0000000000", "1111111111"),  # A: 6 wins, 0 losses; B: 0 wins, 8 losses
    }
    horizons = {"geoaac": [4, 8], "fixed-8": [8], "ms": [2, 6]}
    run_dir = tmp_path / "results" / "clean"
    run_dir.mkdir(parents=True)
    with open(run_dir / "episodes.jsonl", "w", encoding="utf-8") as f:
        for method, per_task in successes.items():
            for task, flags in zip(tasks, per_task, strict=True):
                for i, flag in enumerate(flags):
                    record = {
                        "task": task, "method": method, "episode": i, "seed": 100 + i,
                        "success": flag == "1", "horizons": horizons[method],
                        "inferences": len(horizons[method]), "length": 16,
                    }  # fmt: skip
                    f.write(json.dumps(record) + "\n")
    config = import_config(
        Path(__file__).resolve().parents[1] / "experiments" / "study" / "config.py"
    )
    write_summary(config.STUDY, tmp_path / "results")
    rows = json.loads((tmp_path / "results" / "summary.json").read_text())
    assert [r["regime"] for r in rows] == ["clean"]
    methods = rows[0]["methods"]
    assert (methods["fixed-8"]["wins"], methods["fixed-8"]["losses"]) == (5, 3)
    assert methods["fixed-8"]["p_value"] == pytest.approx(mcnemar(5, 3), rel=1e-12)
    assert (methods["ms"]["wins"], methods["ms"]["losses"]) == (6, 8)
    assert methods["ms"]["p_value"] == pytest.approx(mcnemar(6, 8), rel=1e-12)
    assert methods["geoaac"]["wins"] is None  # the reference is not tested against itself
    assert methods["geoaac"]["mean_success"] == pytest.approx((0.6 + 0.2) / 2)
    text = (tmp_path / "results" / "summary.md").read_text()
    assert f"5/3 (p={mcnemar(5, 3):.2g})" in text and f"6/8 (p={mcnemar(6, 8):.2g})" in text


# --- collect: durable, atomic writes -----------------------------------------------------------


def test_collect_fsyncs_and_renames_every_file_it_writes(tmp_path, monkeypatch):
    synced: set[tuple[int, int]] = set()
    renamed: list[tuple[Path, Path]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd: int) -> None:
        st = os.fstat(fd)
        synced.add((st.st_dev, st.st_ino))
        real_fsync(fd)

    def replace(src, dst, *args, **kwargs):
        renamed.append((Path(src), Path(dst)))
        real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    out = tmp_path / "demos"
    config = CollectConfig(episodes=1, max_episode_steps=20, include_failures=True)
    manifest = collect(out, ["mujoco/Reacher-v5"], config, progress=False)
    assert manifest["tasks"]["mujoco/Reacher-v5"]["episodes"] == 1
    staged = sorted((out / "staging").rglob("*.npz"))
    ours = [out / "manifest.json", *(out / "staging").rglob("config.json"), *staged]
    assert len(staged) == 1 and len(ours) == 3
    for path in ours:
        st = os.stat(path)
        assert (st.st_dev, st.st_ino) in synced, f"{path} was not fsynced"
        sources = [src for src, dst in renamed if dst == path]
        assert sources, f"{path} was written in place, not renamed from a temporary file"
        assert all(src != path and src.parent == path.parent for src in sources)
        assert not any(src.exists() for src in sources)  # no temporary file left behind


# --- wrapper: the async queue does not survive reset -------------------------------------------


def test_async_reset_drops_the_queued_actions():
    def make():
        return geoaac_gym.make("Reacher-v5", selector="fixed-8", inference_delay=2, delay_mode="async")  # fmt: skip

    first = {"actions": np.full((16, 2), 0.9)}
    second = {"actions": np.full((16, 2), -0.5)}
    env = make()
    env.reset(seed=3)
    env.step(first)  # queues first's actions 8 and 9 for the next step
    env.reset(seed=5)
    obs, _, _, _, info = env.step(second)
    fresh = make()
    fresh.reset(seed=5)
    expected, _, _, _, fresh_info = fresh.step(second)
    np.testing.assert_array_equal(obs, expected)  # the lead was hold actions, not first's
    assert info["substep_rewards"] == fresh_info["substep_rewards"]


# --- report: a Pareto rival at exactly equal cost ----------------------------------------------


def test_a_fixed_horizon_of_exactly_equal_cost_is_the_rival():
    summaries = {
        "fixed-4": {"mean_inferences": 20.0, "rate": 0.95, "adaptive": False},
        "fixed-8": {"mean_inferences": 10.0, "rate": 0.90, "adaptive": False},
        "fixed-16": {"mean_inferences": 5.0, "rate": 0.50, "adaptive": False},
        "below": {"mean_inferences": 10.0, "rate": 0.80, "adaptive": True},
        "on": {"mean_inferences": 10.0, "rate": 0.90, "adaptive": True},
        "above": {"mean_inferences": 10.0, "rate": 0.92, "adaptive": True},
    }
    got = pareto_positions(summaries)
    assert {m: (p["position"], p["rival"]) for m, p in got.items()} == {
        "below": ("below", "fixed-8"),
        "on": ("on", "fixed-8"),
        "above": ("above", "fixed-8"),
    }
    assert got["on"]["rival_inferences"] == 10.0 and got["on"]["rival_rate"] == 0.90


if __name__ == "__main__":  # regenerate the golden record (only when a change is intended)
    import torch

    torch.set_num_threads(1)
    GOLDEN.parent.mkdir(exist_ok=True)
    about = (
        f"evaluate() of tests/tiny_policies.random_policy({TASK!r}) on {TASK}; "
        "regenerate with `python tests/test_pinning.py` (tests/test_pinning.py)"
    )
    runs = golden_runs(random_policy(TASK))
    GOLDEN.write_text(
        json.dumps({"about": about, "args": GOLDEN_RUNS, "runs": runs}, indent=1) + "\n"
    )
    print(f"wrote {GOLDEN}")
