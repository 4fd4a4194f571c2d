"""``geoaac_gym.harness.sweep``: backends agree with ``evaluate``, pairing, resume after a kill, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import pytest
from tiny_policies import saved_random_policy

from geoaac_gym import cli
from geoaac_gym.envs.registry import episode_seed
from geoaac_gym.harness import backends, rundir, sweep
from geoaac_gym.harness.evaluation import TIMING_FIELDS, evaluate
from geoaac_gym.harness.rundir import read_episodes
from geoaac_gym.harness.sweep import SweepSpec, run_sweep, work_units
from geoaac_gym.policies import load
from geoaac_gym.selectors import method_spec
from geoaac_gym.selectors.methods import RECORD_FIELDS

TASK = "metaworld/reach-v3"
SELECTORS = ["fixed-4", "geoaac"]
EPISODES = 6
SEED = 11
STEPS = 20


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny policy with random weights, saved: it moves, so episodes differ by seed."""
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


def make_spec(checkpoint: Path, **kwargs) -> SweepSpec:
    options = dict(tasks=[TASK], selectors=SELECTORS, episodes=EPISODES, seed=SEED)
    return SweepSpec(str(checkpoint), **{**options, "max_episode_steps": STEPS, **kwargs})


def strip(episodes: list[dict]) -> list[dict]:
    return [{k: v for k, v in e.items() if k not in TIMING_FIELDS} for e in episodes]


@pytest.fixture(scope="module")
def reference(checkpoint: Path) -> list[dict]:
    """The episodes of plain ``evaluate`` calls, in the sweep's canonical order."""
    policy = load(str(checkpoint))
    episodes = []
    for selector in SELECTORS:
        result = evaluate(
            policy, TASK, selector, episodes=EPISODES, seed=SEED, max_episode_steps=STEPS
        )
        fields = method_spec(selector).record_fields()
        episodes += [
            {"task": TASK, "method": result.selector, **fields, **r.to_dict()}
            for r in result.records
        ]
    assert len({e["episode_return"] for e in episodes}) == len(episodes)  # all different
    return strip(episodes)


def file_episodes(run_dir: Path) -> list[dict]:
    lines = (run_dir / rundir.EPISODES_FILE).read_text().splitlines()
    return [json.loads(line) for line in lines]  # every line parses: valid JSONL


def canonical(episodes: list[dict]) -> list[dict]:
    order = {m: i for i, m in enumerate(SELECTORS)}
    return sorted(episodes, key=lambda e: (e["task"], order[e["method"]], e["episode"]))


# --- the spec and the units ------------------------------------------------------------------


def test_spec_round_trips_through_json(checkpoint):
    spec = make_spec(checkpoint, num_envs=2, stop_on_success=False)
    assert SweepSpec.from_dict(json.loads(json.dumps(spec.to_dict()))) == spec
    assert spec.methods == ("fixed-4", "geoaac") and spec.total_episodes == 2 * EPISODES


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"selectors": ["fixed-4", "bogus"]}, "selectors: unknown selector 'bogus'"),
        ({"selectors": ["fixed-4", "FIXED-4"]}, "name the same selector twice"),
        ({"selectors": []}, "selectors must name at least one selector"),
        ({"tasks": ["metaworld/nope-v3"]}, "tasks: unknown task 'metaworld/nope-v3'"),
        ({"tasks": [TASK + "@wobble-1"]}, "tasks: invalid perturbation spec 'wobble-1'"),
        ({"tasks": TASK}, "tasks must be a list of names"),
        ({"episodes": 0}, "episodes must be an integer >= 1, got 0"),
        ({"num_envs": 1.5}, "num_envs must be an integer >= 1"),
        ({"max_episode_steps": True}, "max_episode_steps must be an integer >= 1"),
        ({"policy": ""}, "policy must be a bundled name, a checkpoint directory or lerobot:DIR"),
    ],
)
def test_spec_errors_name_the_argument(checkpoint, change, message):
    fields = {**make_spec(checkpoint).to_dict(), **change}
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace("[", r"\[")):
        SweepSpec(**fields)


def test_units_cover_the_missing_episodes_block_by_block(checkpoint):
    spec = make_spec(checkpoint, num_envs=3)
    done = {(TASK, "geoaac", 1)}
    units = work_units(spec, done, block_size=2)  # blocks of max(num_envs, 2) = 3
    assert [(u.method, u.episode_ids) for u in units] == [
        ("fixed-4", (0, 1, 2)),
        ("geoaac", (0, 2, 3)),
        ("fixed-4", (3, 4, 5)),
        ("geoaac", (4, 5)),
    ]
    assert all(u.selector == u.method for u in units)


# --- results ---------------------------------------------------------------------------------


def test_inprocess_sweep_equals_evaluate_and_is_paired(tmp_path, checkpoint, reference):
    seen = []
    episodes = run_sweep(
        make_spec(checkpoint), tmp_path / "run", block_size=4, progress=seen.append
    )
    assert strip(episodes) == reference
    assert canonical(file_episodes(tmp_path / "run")) == episodes
    assert sorted(map(str, seen)) == sorted(map(str, episodes))  # each new episode, once
    # Paired: episode i has the same reset seed for every selector, and seeds differ across i.
    for i in range(EPISODES):
        seeds = {e["seed"] for e in episodes if e["episode"] == i}
        assert seeds == {episode_seed(SEED, i)}
    assert len({e["seed"] for e in episodes}) == EPISODES
    run = json.loads((tmp_path / "run" / rundir.RUN_FILE).read_text())
    assert run["spec"] == make_spec(checkpoint).to_dict()
    assert run["episodes_done"] == run["episodes_total"] == 2 * EPISODES
    assert {"command", "versions", "git", "started", "updated", "policy_sha256"} <= set(run)
    # the installed distribution's version ("2.11.0"; torch.__version__ may add "+cu130")
    assert run["versions"]["torch"] == metadata.version("torch")

    # A rerun of a complete sweep runs nothing and returns the same episodes.
    again = run_sweep(make_spec(checkpoint), tmp_path / "run", progress=seen.append)
    assert again == episodes and len(seen) == 2 * EPISODES


def test_resume_runs_only_the_missing_episodes(tmp_path, checkpoint, reference, monkeypatch):
    run_dir = tmp_path / "run"
    full = run_sweep(make_spec(checkpoint), run_dir)
    missing = {("fixed-4", 1), ("geoaac", 0), ("geoaac", 5)}
    kept = [e for e in full if (e["method"], e["episode"]) not in missing]
    (run_dir / rundir.EPISODES_FILE).write_text("".join(json.dumps(e) + "\n" for e in kept))
    ran = []
    run_unit = backends.run_unit
    monkeypatch.setattr(
        backends,
        "run_unit",
        lambda policy, spec, unit, **kw: (
            ran.extend((unit.method, i) for i in unit.episode_ids)
            or run_unit(policy, spec, unit, **kw)
        ),
    )
    episodes = run_sweep(make_spec(checkpoint), run_dir)
    assert sorted(ran) == sorted(missing)
    assert strip(episodes) == reference and file_episodes(run_dir)[: len(kept)] == kept


def test_process_pool_backend_gives_the_same_records(tmp_path, checkpoint, reference):
    # num_envs=2 and blocks of 2: batched, and several units per worker; same records.
    spec = make_spec(checkpoint, num_envs=2)
    episodes = run_sweep(spec, tmp_path / "run", backend="process", workers=2, block_size=2)
    assert strip(episodes) == reference
    assert canonical(file_episodes(tmp_path / "run")) == episodes


def test_ray_backend_gives_the_same_records(tmp_path, checkpoint, reference):
    ray = pytest.importorskip("ray")
    episodes = run_sweep(
        make_spec(checkpoint), tmp_path / "run", backend="ray", workers=2, block_size=3
    )
    assert strip(episodes) == reference
    assert canonical(file_episodes(tmp_path / "run")) == episodes
    assert not ray.is_initialized()  # the sweep shut down the Ray it started


# --- resume ----------------------------------------------------------------------------------


def test_resume_after_a_kill(tmp_path, checkpoint, reference):
    run_dir = tmp_path / "run"
    command = [
        sys.executable, "-m", "geoaac_gym.cli", "sweep", "--policy", str(checkpoint), "--task", TASK,
        "--selector", SELECTORS[0], "--selector", SELECTORS[1], "--episodes", str(EPISODES),
        "--seed", str(SEED), "--max-episode-steps", str(STEPS), "--block-size", "2",
        "--num-envs", "1", "--out", str(run_dir), "--quiet",
    ]  # fmt: skip
    episodes_file = run_dir / rundir.EPISODES_FILE
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # see one_torch_thread
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 60
        while not (episodes_file.exists() and episodes_file.read_bytes().count(b"\n") >= 2):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no episodes written in 60 s"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    before = file_episodes(run_dir)
    assert 2 <= len(before) < 2 * EPISODES  # killed mid-sweep
    with open(episodes_file, "ab") as f:  # a write cut by the kill
        f.write(b'{"task": "metaworld/reach-v3", "method": "fix')

    done = subprocess.run(command, capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stderr
    assert "fixed-4" in done.stdout and "geoaac" in done.stdout  # the success table

    after = file_episodes(run_dir)
    keys = [(e["task"], e["method"], e["episode"]) for e in after]
    assert len(keys) == len(set(keys)) == 2 * EPISODES  # every episode exactly once
    assert after[: len(before)] == before  # kept as written (seconds too): not rerun
    assert strip(canonical(after)) == reference  # what an uninterrupted run gives
    run = json.loads((run_dir / rundir.RUN_FILE).read_text())
    assert run["command"][:2] == ["geoaac-gym", "sweep"] and "--quiet" in run["command"]


def test_read_episodes_drops_a_torn_last_line_only(tmp_path):
    path = tmp_path / "episodes.jsonl"
    good = [{"task": "t", "method": "m", "episode": i} for i in range(2)]
    text = "".join(json.dumps(e) + "\n" for e in good)
    path.write_text(text + '{"task": "t", "meth')
    assert read_episodes(path, duplicates="first") == good and path.read_text() != text  # read only
    assert read_episodes(path, duplicates="first", repair=True) == good and path.read_text() == text
    path.write_text(text + "\x00\x00\x00\n")  # a garbled last line (a crash), then a newline
    assert read_episodes(path, duplicates="first", repair=True) == good and path.read_text() == text
    path.write_text(json.dumps(good[0]) + "\nnot json\n" + json.dumps(good[1]) + "\n")
    with pytest.raises(ValueError, match=r"episodes.jsonl:2: not an episode record"):
        read_episodes(path, duplicates="first")


def test_other_spec_is_refused_and_overwrite_starts_afresh(tmp_path, checkpoint, reference):
    run_dir = tmp_path / "run"
    first = make_spec(checkpoint, episodes=1, selectors=["fixed-4"])
    run_sweep(first, run_dir)
    other = make_spec(checkpoint, episodes=2, selectors=["geoaac"])
    with pytest.raises(
        ValueError, match=r"other settings: .*--episodes \(1 there, 2 now\).*--overwrite"
    ):
        run_sweep(other, run_dir)
    assert [e["method"] for e in file_episodes(run_dir)] == ["fixed-4"]  # left as it was
    episodes = run_sweep(other, run_dir, overwrite=True)
    assert file_episodes(run_dir) == episodes
    assert strip(episodes) == [e for e in reference if e["method"] == "geoaac"][:2]
    run = json.loads((run_dir / rundir.RUN_FILE).read_text())
    assert run["spec"] == other.to_dict()


def test_records_carry_the_method_fields_and_old_runs_resume(tmp_path, checkpoint, reference):
    run_dir = tmp_path / "run"
    full = run_sweep(make_spec(checkpoint), run_dir)
    for episode in full:
        spec = method_spec(episode["method"])
        assert {k: episode[k] for k in RECORD_FIELDS} == spec.record_fields()
    assert [e["method_kind"] for e in full] == ["fixed"] * EPISODES + ["adaptive"] * EPISODES
    # An older run's records lack the fields: it resumes as it is, its lines left untouched.
    old = [{k: v for k, v in e.items() if k not in RECORD_FIELDS} for e in full[1:]]
    path = run_dir / rundir.EPISODES_FILE
    path.write_text("".join(json.dumps(e) + "\n" for e in old))
    before = path.read_bytes()
    episodes = run_sweep(make_spec(checkpoint), run_dir)
    assert path.read_bytes().startswith(before)
    assert episodes[1:] == old and strip(episodes) == strip([full[0], *old])


def test_adding_selectors_extends_a_run_in_place(tmp_path, checkpoint, reference, monkeypatch):
    run_dir = tmp_path / "run"
    run_sweep(make_spec(checkpoint, selectors=["fixed-4"]), run_dir, command=["first"])
    ran = []
    run_unit = backends.run_unit
    monkeypatch.setattr(
        backends,
        "run_unit",
        lambda policy, spec, unit, **kw: (
            ran.append(unit.method) or run_unit(policy, spec, unit, **kw)
        ),
    )
    episodes = run_sweep(make_spec(checkpoint), run_dir, command=["second"])
    assert set(ran) == {"geoaac"}  # the fixed-4 episodes were kept, not rerun
    assert strip(episodes) == reference
    run = json.loads((run_dir / rundir.RUN_FILE).read_text())
    assert run["spec"] == make_spec(checkpoint).to_dict()
    assert run["commands"] == [["first"], ["second"]] and run["command"] == ["second"]
    # Dropping a selector is another spec, not an extension.
    with pytest.raises(ValueError, match="other settings"):
        run_sweep(make_spec(checkpoint, selectors=["geoaac"]), run_dir)


def test_selector_options_in_the_name_label_the_records(tmp_path, checkpoint):
    spec = make_spec(checkpoint, episodes=2, selectors=["geoaac", "geoaac[k_min=1,alpha=0.5]"])
    assert spec.methods == ("geoaac", "geoaac[alpha=0.5,k_min=1]")
    episodes = run_sweep(spec, tmp_path / "run")
    assert [e["method"] for e in episodes] == ["geoaac"] * 2 + ["geoaac[alpha=0.5,k_min=1]"] * 2
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['kmin'\]"):
        make_spec(checkpoint, selectors=["geoaac[kmin=1]"])
    # A bad option value fails with the spec too, before any run starts.
    with pytest.raises(ValueError, match=r"selectors: .*k_min must be an integer >= 1, got 'abc'"):
        make_spec(checkpoint, selectors=["geoaac[k_min=abc]"])


def test_a_running_sweep_locks_its_directory(tmp_path, checkpoint):
    (tmp_path / "run").mkdir()
    with rundir.locked(tmp_path / "run"), pytest.raises(ValueError, match="another sweep"):
        run_sweep(make_spec(checkpoint, episodes=1), tmp_path / "run")


# --- command line ----------------------------------------------------------------------------


def test_cli_errors_exit_nonzero_with_clear_messages(tmp_path, checkpoint, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    base = ["--policy", str(checkpoint), "--task", TASK, "--selector", "fixed-4"]
    base += ["--episodes", "1", "--out", str(tmp_path / "run")]
    cases = [
        (["--selector", "fixed-x"], "unknown selector 'fixed-x'"),
        (["--task", "metaworld/nope-v3"], "unknown task 'metaworld/nope-v3'"),
        (["--suite", "metaworld/reach-v3"], "is a task, not a suite"),
        (["--policy", str(tmp_path / "missing")], "no bundled policy or checkpoint directory"),
        (["--out", str(blocker / "run")], "cannot write there"),
        (["--episodes", "0"], "episodes must be an integer >= 1"),
        (
            ["--backend", "inprocess", "--workers", "2"],
            "--workers > 1 needs --backend process or ray",
        ),
        (["--threads", "0"], "--threads must be an integer >= 1, got 0"),
    ]
    for extra, message in cases:
        status = cli.main(["sweep", *base, *extra])
        err = capsys.readouterr().err
        assert status == 2 and message in err, (extra, err)
    assert not (tmp_path / "run").exists()  # no run directory left behind

    empty = tmp_path / "empty-ckpt"
    empty.mkdir()  # a directory that is no checkpoint
    assert cli.main(["sweep", *base, "--policy", str(empty)]) == 2
    assert "config.json" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # made for the run, removed again: nothing written

    assert cli.main(["sweep", *base, "--quiet"]) == 0
    assert cli.main(["sweep", *base, "--episodes", "2", "--quiet"]) == 2  # another spec in the dir
    assert "--overwrite" in capsys.readouterr().err
    assert cli.main(["sweep", *base, "--episodes", "2", "--overwrite"]) == 0
    out = capsys.readouterr().out
    assert "task" in out and "fixed-4" in out and "/2)" in out  # the success table
    assert "ran 2 episodes in " in out and f"(2/2 done) -> {tmp_path / 'run'}" in out


def test_a_rerun_resumes_across_num_envs_and_overwrite_starts_over(tmp_path, checkpoint, capsys):
    run_dir = tmp_path / "run"
    base = ["sweep", "--policy", str(checkpoint), "--task", TASK, "--selector", "fixed-4"]
    base += ["--episodes", "2", "--seed", str(SEED), "--max-episode-steps", str(STEPS)]
    base += ["--out", str(run_dir), "--quiet"]
    assert cli.main([*base, "--num-envs", "1"]) == 0
    whole = file_episodes(run_dir)
    episodes_file = run_dir / rundir.EPISODES_FILE
    episodes_file.write_text(json.dumps(whole[0]) + "\n")  # as if stopped after one episode
    capsys.readouterr()

    # the same command with another --num-envs (no record depends on it): resumed
    assert cli.main([*base, "--num-envs", "2"]) == 0
    captured = capsys.readouterr()
    assert "resuming: 1/2 episodes already done" in captured.err
    assert "ran 1 episode in " in captured.out
    resumed = file_episodes(run_dir)
    assert resumed[0] == whole[0] and strip(resumed) == strip(whole)  # kept, and the same records

    # an option that changes the records is refused, naming it and both values
    assert cli.main([*base, "--seed", str(SEED + 1)]) == 2
    assert f"--seed ({SEED} there, {SEED + 1} now)" in capsys.readouterr().err
    assert file_episodes(run_dir) == resumed

    # --overwrite starts over
    assert cli.main([*base, "--overwrite"]) == 0
    captured = capsys.readouterr()
    assert "resuming" not in captured.err and "ran 2 episodes in " in captured.out
    assert strip(file_episodes(run_dir)) == strip(whole)


# --- pinning: duplicates, re-emitted keys, the checkpoint, the options ------------------------


def test_resume_keeps_the_first_record_of_a_key_and_never_writes_one_twice(
    tmp_path, checkpoint, monkeypatch
):
    run_dir = tmp_path / "run"
    spec = make_spec(checkpoint, episodes=2, selectors=["fixed-4"])
    first = run_sweep(spec, run_dir)
    stale = {**first[0], "success": not first[0]["success"], "seconds": -1.0}
    with open(run_dir / rundir.EPISODES_FILE, "a") as f:  # a second line of episode 0
        f.write(json.dumps(stale) + "\n")
    assert run_sweep(spec, run_dir) == first  # the first line of a key is its record
    # A unit that hands back an episode already done (here: the stale copy) writes nothing.
    kept = [e for e in file_episodes(run_dir) if e["episode"] == 0]
    (run_dir / rundir.EPISODES_FILE).write_text("".join(json.dumps(e) + "\n" for e in kept))
    real = backends.run_unit

    def re_emitting(policy, spec, unit, on_episode=None):
        on_episode(stale)
        return real(policy, spec, unit, on_episode=on_episode)

    monkeypatch.setattr(backends, "run_unit", re_emitting)
    assert strip(run_sweep(spec, run_dir)) == strip(first)
    written = file_episodes(run_dir)
    assert written[:2] == kept and len(written) == 3  # episode 1 once, nothing of episode 0
    assert [e["episode"] for e in written[2:]] == [1]


def test_a_changed_checkpoint_is_refused(tmp_path, checkpoint):
    import shutil

    copy = tmp_path / "ckpt"
    shutil.copytree(checkpoint, copy)
    spec = make_spec(copy, episodes=1, selectors=["fixed-4"])
    run_sweep(spec, tmp_path / "run")
    config = copy / "config.json"
    config.write_text(config.read_text() + "\n")  # the same settings, another file: refused
    with pytest.raises(ValueError, match=r"the checkpoint .* changed since .*config.json sha256"):
        run_sweep(spec, tmp_path / "run")


def test_a_unit_passes_the_spec_to_evaluate(monkeypatch, checkpoint):
    from geoaac_gym.harness import evaluation

    calls = []

    class Record:
        def __init__(self, episode):
            self.episode = episode

        def to_dict(self):
            return {"episode": self.episode, "success": False}

    def fake(policy, task, selector, **kwargs):
        calls.append((policy, task, selector, kwargs))
        for i in kwargs["episode_ids"]:
            kwargs["progress"](Record(i))
        return type("Result", (), {"selector": "fixed-4"})()

    monkeypatch.setattr(evaluation, "evaluate", fake)
    spec = make_spec(checkpoint, num_envs=3, stop_on_success=False, seed=7)
    unit = sweep.WorkUnit(TASK, "fixed-4", "fixed-4", (4, 2))
    fields = method_spec("fixed-4").record_fields()
    seen = []
    episodes = backends.run_unit("POLICY", spec, unit, on_episode=seen.append)
    assert (
        episodes
        == seen
        == [
            {"task": TASK, "method": "fixed-4", **fields, "episode": i, "success": False}
            for i in (4, 2)
        ]
    )
    ((policy, task, selector, kwargs),) = calls
    assert (policy, task, selector) == ("POLICY", TASK, "fixed-4")
    assert {k: v for k, v in kwargs.items() if k != "progress"} == {
        "seed": 7, "num_envs": 3, "stop_on_success": False, "max_episode_steps": STEPS,
        "episode_ids": [4, 2],
    }  # fmt: skip
    with pytest.raises(RuntimeError, match="ran as 'fixed-4', not 'geoaac'"):
        backends.run_unit("POLICY", spec, sweep.WorkUnit(TASK, "geoaac", "geoaac", (0,)))
