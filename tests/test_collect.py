"""``geoaac-gym collect`` on real envs: round trip through Minari, determinism, resume, errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from geoaac_gym.cli import main
from geoaac_gym.envs import episode_seed
from geoaac_gym.envs.collect import (
    CollectConfig,
    CollectError,
    collect,
    dataset_id,
    load_demonstrations,
)

REACH = "metaworld/reach-v3"
ARRAYS = (
    "actions",
    "executed_actions",
    "rewards",
    "terminations",
    "truncations",
    "step_success",
)


def _run(out: Path, tasks=(REACH,), **options) -> dict:
    options.setdefault("episodes", 2)
    options.setdefault("max_episode_steps", 150)  # the reach expert succeeds in ~50 steps
    return collect(out, list(tasks), CollectConfig(**options), progress=False)


def _assert_same(a: list[dict], b: list[dict]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert (x["task"], x["seed"], x["index"], x["success"]) == (
            y["task"],
            y["seed"],
            y["index"],
            y["success"],
        )
        assert x["speed"] == y["speed"]
        obs_x, obs_y = x["observations"], y["observations"]
        if isinstance(obs_x, dict):
            assert obs_x.keys() == obs_y.keys()
            assert all(np.array_equal(obs_x[k], obs_y[k]) for k in obs_x)
        else:
            assert np.array_equal(obs_x, obs_y)
        for key in ARRAYS:
            assert np.array_equal(x[key], y[key]), key


def _check_episode(ep: dict, obs_dim: int | None, steps: int) -> None:
    assert ep["success"] is True
    T = len(ep["actions"])
    assert T == steps
    if obs_dim is not None:
        assert ep["observations"].shape == (T + 1, obs_dim)
    assert ep["actions"].shape == ep["executed_actions"].shape == (T, 4)
    assert ep["actions"].dtype == np.float32
    assert ep["rewards"].shape == ep["terminations"].shape == ep["truncations"].shape == (T,)
    assert ep["step_success"].shape == (T + 1,) and ep["step_success"].any()
    assert not ep["step_success"][0]


# --- round trip --------------------------------------------------------------------------------


def test_tiny_metaworld_run_round_trips_through_the_loader_and_minari(tmp_path, monkeypatch):
    manifest = _run(tmp_path)
    entry = manifest["tasks"][REACH]
    assert (entry["episodes"], entry["attempts"], entry["complete"]) == (2, 2, True)
    assert entry["dataset_id"] == dataset_id(REACH) == "metaworld/reach-v3/expert-v0"
    on_disk = json.loads((tmp_path / "manifest.json").read_text())
    assert on_disk["tasks"][REACH]["episodes"] == 2
    assert on_disk["versions"]["minari"] and on_disk["seed"] == 0

    episodes = load_demonstrations(tmp_path)
    assert [e["index"] for e in episodes] == [0, 1]
    for ep in episodes:
        _check_episode(ep, 39, 150)
        assert ep["task"] == REACH and ep["seed"] == episode_seed(0, ep["index"])
        assert ep["truncations"][-1] and not ep["terminations"].any()
        assert ep["speed"] == 1.0 and np.array_equal(ep["actions"], ep["executed_actions"])
    assert load_demonstrations(tmp_path, task=REACH)[0]["seed"] == episodes[0]["seed"]

    # The same data through Minari's own API, and the env it recovers replays the seed.
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    dataset = minari.load_dataset("metaworld/reach-v3/expert-v0")
    assert dataset.total_episodes == 2 and dataset.total_steps == 300
    first = dataset[0]
    assert np.array_equal(first.observations, episodes[0]["observations"])
    assert np.array_equal(first.actions, episodes[0]["actions"])
    assert first.infos["success"].shape == (151,)
    assert np.isnan(first.infos["executed_action"][0]).all()
    env = dataset.recover_environment()
    assert env.spec.id == REACH and env.spec.max_episode_steps == 150
    obs, _ = env.reset(seed=episodes[0]["seed"])
    assert np.array_equal(obs, episodes[0]["observations"][0])
    env.close()


def test_fetch_dict_and_flat_observations_round_trip(tmp_path):
    experts = pytest.importorskip("geoaac_gym.envs.experts")
    try:
        experts.expert_for("robotics/FetchReach-v4")
    except ValueError as exc:  # pragma: no cover - depends on the experts module
        pytest.skip(f"no FetchReach expert yet: {exc}")
    task = "robotics/FetchReach-v4"
    _run(tmp_path / "dict", tasks=[task], max_episode_steps=None)
    _run(tmp_path / "flat", tasks=[task], max_episode_steps=None, flat_obs=True)
    dict_eps = load_demonstrations(tmp_path / "dict")
    flat_eps = load_demonstrations(tmp_path / "flat")
    for ep in dict_eps:
        _check_episode(ep, None, 50)
        obs = ep["observations"]
        assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
        assert obs["observation"].shape == (51, 10) and obs["desired_goal"].shape == (51, 3)
    for d, f in zip(dict_eps, flat_eps, strict=True):
        _check_episode(f, 13, 50)
        o = d["observations"]
        assert np.array_equal(
            f["observations"], np.concatenate([o["observation"], o["desired_goal"]], axis=1)
        )
        assert np.array_equal(f["actions"], d["actions"])


# --- determinism and diversity -----------------------------------------------------------------


def test_same_command_twice_gives_identical_arrays(tmp_path):
    options = {"dart_noise": 0.1, "speed_range": (0.5, 1.5)}
    _run(tmp_path / "a", **options)
    _run(tmp_path / "b", **options)
    a, b = load_demonstrations(tmp_path / "a"), load_demonstrations(tmp_path / "b")
    _assert_same(a, b)
    _run(tmp_path / "c", seed=1, **options)
    c = load_demonstrations(tmp_path / "c")
    assert all(x["seed"] != y["seed"] for x, y in zip(a, c, strict=True))


def test_dart_labels_are_the_clean_expert_actions_and_speed_scales_translation(tmp_path):
    from geoaac_gym.envs.collect import expert_for_task

    _run(tmp_path, episodes=2, dart_noise=0.1, speed_range=(0.6, 0.8))
    expert = expert_for_task(REACH)  # MetaWorld's scripted experts are stateless
    for ep in load_demonstrations(tmp_path):
        assert 0.6 <= ep["speed"] <= 0.8
        scale = np.array([ep["speed"]] * 3 + [1.0])
        labels = np.stack(
            [np.clip(expert(o).astype(np.float64) * scale, -1, 1) for o in ep["observations"][:-1]]
        ).astype(np.float32)
        assert np.array_equal(ep["actions"], labels)  # the clean (scaled) expert action
        noise = ep["executed_actions"] - ep["actions"]
        inside = np.abs(ep["actions"]) < 0.5  # far from the bounds: the noise is not clipped
        assert inside.sum() > 100
        assert 0.08 < noise[inside].std() < 0.12 and abs(noise[inside].mean()) < 0.03
        assert ep["success"]


# --- relative paths (the documented commands) -------------------------------------------------


def test_relative_out_from_another_working_directory_collects_resumes_and_trains(
    tmp_path, monkeypatch
):
    """``collect --out data/mt10`` as the user guide writes it: relative to the working directory.

    Minari mishandles a relative ``MINARI_DATASETS_PATH`` (the first task's dataset failed with
    a doubled ``.../data/data/mt10/...`` path); the path is made absolute once, in ``collect``.
    """
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    tasks = ["--task", REACH, "--task", "metaworld/push-v3"]
    args = ["collect", *tasks, "--episodes", "2", "--stop-on-success", "--out", "data/mt10"]
    assert main([*args, "--quiet"]) == 0
    assert "MINARI_DATASETS_PATH" not in os.environ
    manifest = json.loads(Path("data/mt10/manifest.json").read_text())
    assert [manifest["tasks"][t]["status"] for t in (REACH, "metaworld/push-v3")] == ["done"] * 2
    for entry in manifest["tasks"].values():  # stored relative to DIR, so DIR can be moved
        assert entry["dataset_path"] == f"datasets/{entry['dataset_id']}"
        assert (tmp_path / "data/mt10" / entry["dataset_path"] / "data").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]  # nothing outside DIR
    first = load_demonstrations("data/mt10")
    assert [(e["task"], e["index"]) for e in first] == [
        (REACH, 0),
        (REACH, 1),
        ("metaworld/push-v3", 0),
        ("metaworld/push-v3", 1),
    ]
    assert all(e["success"] and e["terminations"][-1] for e in first)

    assert main([*args, "--quiet"]) == 0  # the same command again: resumes, reuses every episode
    manifest = json.loads(Path("data/mt10/manifest.json").read_text())
    assert [e["reused_episodes"] for e in manifest["tasks"].values()] == [2, 2]
    _assert_same(first, load_demonstrations(tmp_path / "data" / "mt10"))

    # ... and the next documented step reads it with the same relative path.
    pytest.importorskip("torch")
    from geoaac_gym.policies import load

    train = ["train", "--data", "data/mt10", "--out", "ckpt/mt10", "--steps", "4"]
    train += ["--batch-size", "8", "--save-every", "2", "--d-model", "16", "--num-layers", "1"]
    train += ["--num-heads", "2", "--obs-hidden", "16", "--eval-episodes", "0", "--threads", "1"]
    assert main([*train, "--quiet"]) == 0
    assert set(load("ckpt/mt10").tasks) == {REACH, "metaworld/push-v3"}


# --- resume ------------------------------------------------------------------------------------


def _cli() -> list[str]:
    script = Path(sys.executable).with_name("geoaac-gym")
    return [str(script)] if script.exists() else [sys.executable, "-m", "geoaac_gym.cli"]


def test_killed_run_resumes_without_losing_or_duplicating_episodes(tmp_path):
    out = tmp_path / "killed"
    args = ["collect", "--task", REACH, "--episodes", "6", "--out", str(out), "--quiet"]
    staging = out / "staging" / "metaworld__reach-v3"
    proc = subprocess.Popen(
        _cli() + args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path
    )
    try:
        deadline = time.monotonic() + 120
        while not list(staging.glob("ep_*.npz")):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no episode was staged in 120 s"
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    landed = sorted(staging.glob("ep_*.npz"))
    assert 1 <= len(landed) < 6, "the run finished before it was killed"
    interrupted = json.loads((out / "manifest.json").read_text())["tasks"][REACH]
    assert interrupted["status"] == "collecting"  # no dataset yet: the loader says so
    with pytest.warns(UserWarning, match="interrupted"):
        assert load_demonstrations(out) == []
    with pytest.raises(ValueError, match="rerun the collect command"):
        load_demonstrations(out, task=REACH)

    assert main(args) == 0  # the same command again
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["tasks"][REACH]["reused_episodes"] == len(landed)
    assert not list(staging.glob(".*tmp*"))
    resumed = load_demonstrations(out)
    assert [e["index"] for e in resumed] == list(range(6))

    fresh = tmp_path / "fresh"
    assert (
        main(["collect", "--task", REACH, "--episodes", "6", "--out", str(fresh), "--quiet"]) == 0
    )
    _assert_same(resumed, load_demonstrations(fresh))


def test_rerun_with_other_settings_is_refused_unless_overwrite(tmp_path):
    _run(tmp_path)
    with pytest.raises(CollectError, match="other settings.*dart_noise"):
        _run(tmp_path, dart_noise=0.1)
    manifest = collect(
        tmp_path,
        [REACH],
        CollectConfig(episodes=2, max_episode_steps=150, dart_noise=0.1),
        progress=False,
        overwrite=True,
    )
    assert manifest["tasks"][REACH]["reused_episodes"] == 0
    assert not np.array_equal(
        load_demonstrations(tmp_path)[0]["actions"],
        load_demonstrations(tmp_path)[0]["executed_actions"],
    )
    # More episodes with the same settings extend the run; fewer take a prefix.
    manifest = _run(tmp_path, episodes=3, dart_noise=0.1)
    assert manifest["tasks"][REACH]["reused_episodes"] == 2
    assert [e["index"] for e in load_demonstrations(tmp_path)] == [0, 1, 2]


# --- failures and bad input --------------------------------------------------------------------


def test_failures_are_dropped_unless_included(tmp_path, capsys):
    # Five steps are too few for the reach expert: every attempt fails.
    out = tmp_path / "dropped"
    code = main(
        ["collect", "--task", REACH, "--episodes", "2", "--max-attempts", "3"]
        + ["--max-episode-steps", "5", "--out", str(out), "--quiet"]
    )
    assert code == 1
    entry = json.loads((out / "manifest.json").read_text())["tasks"][REACH]
    assert (entry["episodes"], entry["attempts"], entry["complete"]) == (0, 3, False)
    assert load_demonstrations(out) == []
    assert "incomplete" in capsys.readouterr().err

    kept = tmp_path / "kept"
    manifest = _run(kept, max_episode_steps=5, include_failures=True)
    assert manifest["tasks"][REACH]["episodes"] == 2
    episodes = load_demonstrations(kept)
    assert [e["success"] for e in episodes] == [False, False]
    assert all(len(e["actions"]) == 5 and e["truncations"][-1] for e in episodes)


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (["--suite", "metaworld-mt11"], ["metaworld-mt10", "metaworld-mt50", "fetch", "mujoco"]),
        (["--task", "metaworld/reach-v9"], ["metaworld/reach-v3", "robotics/FetchPush-v4"]),
        (["--task", "metaworld-mt10"], ["--suite"]),
        ([], ["--suite", "--task"]),
    ],
)
def test_unknown_suite_or_task_is_a_clear_error(tmp_path, capsys, args, names):
    out = tmp_path / "out"
    assert main(["collect", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "error:" in err
    assert all(name in err for name in names), err
    assert not out.exists()


def test_task_without_expert_and_bad_options_are_refused(tmp_path):
    with pytest.raises(CollectError, match="FetchSlide-v4.*Tasks with experts"):
        collect(tmp_path, ["robotics/FetchSlide-v4"], CollectConfig(episodes=1))
    with pytest.raises(CollectError, match="unknown suite|unknown task"):
        collect(tmp_path, ["nope/task-v0"], CollectConfig(episodes=1))
    with pytest.raises(CollectError, match="joint torques"):
        collect(tmp_path, ["mujoco/Reacher-v5"], CollectConfig(speed_range=(0.5, 1.0)))
    for bad in ({"episodes": 0}, {"dart_noise": -1.0}, {"speed_range": (1.0, 0.5)}):
        with pytest.raises(ValueError, match=rf"^{next(iter(bad))} must be .*, got "):
            CollectConfig(**bad)
    assert not list(tmp_path.iterdir())


def test_help_lists_collect_without_importing_it():
    code = (
        "import sys, contextlib, io\n"
        "from geoaac_gym.cli import main\n"
        "buf = io.StringIO()\n"
        "with contextlib.redirect_stdout(buf): rc = main(['--help'])\n"
        "print(rc, 'collect' in buf.getvalue(), 'geoaac_gym.envs.collect' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["0", "True", "False"]


def test_unreadable_staged_episode_is_collected_again(tmp_path):
    _run(tmp_path)
    before = load_demonstrations(tmp_path)
    (tmp_path / "staging" / "metaworld__reach-v3" / "ep_000001.npz").write_bytes(b"not a zip")
    with pytest.warns(UserWarning, match="re-collecting unreadable"):
        manifest = _run(tmp_path)
    assert manifest["tasks"][REACH]["reused_episodes"] == 1
    _assert_same(before, load_demonstrations(tmp_path))


@pytest.mark.slow
def test_mt10_suite_collects_every_task(tmp_path):
    args = ["collect", "--suite", "metaworld-mt10", "--episodes", "2", "--out", str(tmp_path)]
    assert main([*args, "--quiet"]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert len(manifest["tasks"]) == 10
    episodes = load_demonstrations(tmp_path)
    assert len(episodes) == 20 and all(e["success"] for e in episodes)
    assert {e["task"] for e in episodes} == set(manifest["tasks"])


def test_every_file_is_written_atomically_and_stale_temporaries_are_removed(tmp_path, monkeypatch):
    """Staged episodes, the staging config and the manifest go through temp + fsync + rename
    (:mod:`geoaac_gym.utils.io_utils`); a rerun deletes the temporaries a killed run left."""
    from geoaac_gym.envs import collect as collect_module
    from geoaac_gym.utils import io_utils

    written = []

    def recording(real):
        def write(path, *args, **kwargs):
            written.append(Path(path).relative_to(tmp_path).as_posix())
            return real(path, *args, **kwargs)

        return write

    monkeypatch.setattr(collect_module, "atomic_write", recording(io_utils.atomic_write))
    monkeypatch.setattr(collect_module, "write_json", recording(io_utils.write_json))
    _run(tmp_path, episodes=1)
    staging = "staging/metaworld__reach-v3"
    assert f"{staging}/ep_000000.npz" in written and f"{staging}/config.json" in written
    assert written.count("manifest.json") == 2  # "collecting", then "done"
    staged = sorted(p.name for p in (tmp_path / staging).iterdir())
    assert staged == ["config.json", "ep_000000.npz"]  # no temporaries left
    stale = tmp_path / staging / ".ep_000001.npz.tmp-4242-0a1b2c3d"
    stale.write_bytes(b"half an episode")
    other = tmp_path / staging / ".notes.txt.tmp-1-ff"  # not an episode's: kept
    other.write_bytes(b"")
    assert _run(tmp_path, episodes=1)["tasks"][REACH]["reused_episodes"] == 1
    assert not stale.exists() and other.exists()
