"""``geoaac-gym compare`` / ``eval`` end to end: real MetaWorld envs, the bundled MT10 policy.

Short seeded runs (reach-v3, 2 episodes of about 50 steps each); the numbers the commands
print and write are checked against ``episodes.jsonl``, and bad command lines must fail with
exit status 2 and a message that says what is wrong.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

from geoaac_gym import cli
from geoaac_gym.harness.evaluation import TIMING_FIELDS

TASK = "metaworld/reach-v3"


def episodes_of(run_dir: Path) -> list[dict]:
    lines = (run_dir / "episodes.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def table_cells(stdout: str, methods: list[str]) -> dict[str, tuple[int, int]]:
    """The ``rate (k/n)`` cells (the report's form) of the printed success table's row for
    TASK, by method; the rate must be ``k/n`` in %, and the table must end with the cost rows."""
    lines = stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:1] == ["task"])
    assert lines[header].split()[1:] == methods
    row = next(line for line in lines[header + 1 :] if line.startswith(TASK))
    cells = re.findall(r"(\d+\.\d) \((\d+)/(\d+)\)", row)
    assert len(cells) == len(methods), row
    for rate, k, n in cells:
        assert float(rate) == pytest.approx(100 * int(k) / int(n), abs=0.05)
    names = [" ".join(line.split()[: -len(methods)]) for line in lines[header + 1 : header + 5]]
    assert names[-2:] == ["inferences / episode", "mean horizon"], names
    return {m: (int(k), int(n)) for m, (_, k, n) in zip(methods, cells, strict=True)}


def test_compare_writes_a_report_that_matches_the_episodes(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["compare", "--task", TASK, "--episodes", "2", "--selector", "fixed-8"]
    argv += ["--selector", "geoaac", "--seed", "5", "--num-envs", "2", "--quiet"]
    assert cli.main([*argv, "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    for path in ("run.json", "episodes.jsonl", "report/report.md", "report/table.csv"):
        assert (out / path).is_file(), path

    episodes = episodes_of(out)
    methods = ["fixed-8", "geoaac"]
    assert sorted((e["method"], e["episode"]) for e in episodes) == [
        (m, i) for m in methods for i in (0, 1)
    ]
    cells = table_cells(stdout, methods)
    for method in methods:
        mine = [e for e in episodes if e["method"] == method]
        assert cells[method] == (sum(e["success"] for e in mine), len(mine))
        for e in mine:  # each record adds up
            assert e["inferences"] == len(e["horizons"])
            assert sum(e["horizons"][:-1]) < e["length"] <= sum(e["horizons"])
    assert {e["horizons"][0] for e in episodes if e["method"] == "fixed-8"} == {8}

    # The report's cost table: inferences and env steps per episode, from the same records.
    report = (out / "report" / "report.md").read_text()
    lines = report.splitlines()
    cost = next(i for i, line in enumerate(lines) if "| inferences / episode |" in line)
    header = [c.strip() for c in lines[cost].strip("|").split("|")]
    inferences, steps = header.index("inferences / episode"), header.index("env steps / episode")
    for method in methods:
        mine = [e for e in episodes if e["method"] == method]
        row = next(line for line in lines[cost:] if line.startswith(f"| {method} |"))
        cols = [c.strip() for c in row.strip("|").split("|")]
        mean_inferences = sum(e["inferences"] for e in mine) / 2
        assert float(cols[inferences]) == pytest.approx(mean_inferences, abs=0.005)
        assert float(cols[steps]) == pytest.approx(sum(e["length"] for e in mine) / 2, abs=0.05)
    assert f"{cells['geoaac'][0]}/2" in report
    assert "ran 4 episodes in " in stdout and f"(4/4 done) -> {out}" in stdout
    assert "report:" in stdout

    # Rerunning resumes: nothing left to run, the same table; the words say so.
    assert cli.main([*argv, "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert table_cells(captured.out, methods) == cells
    assert "nothing to do: all 4 episodes already done" in captured.err
    assert "ran 0 episodes in " in captured.out and "(4/4 done)" in captured.out
    assert len(episodes_of(out)) == 4


def test_the_default_backend_is_a_worker_per_core(monkeypatch):
    from geoaac_gym.harness.cores import WORKERS_VARIABLE, default_workers, resolve_backend

    monkeypatch.delenv(WORKERS_VARIABLE)
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert resolve_backend(None, None) == ("process", 2)
    assert resolve_backend("process", None) == ("process", 2)
    assert resolve_backend(None, 3) == ("process", 3)  # --workers 3 alone: a pool
    assert resolve_backend("inprocess", None) == resolve_backend(None, 1) == ("inprocess", 1)
    assert resolve_backend("ray", None) == ("ray", 1)
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0}, raising=False)
    assert resolve_backend(None, None) == ("inprocess", 1)  # one core: the cheap start
    monkeypatch.setenv(WORKERS_VARIABLE, "3")
    assert default_workers() == 3 and resolve_backend(None, None) == ("process", 3)
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv(WORKERS_VARIABLE, bad)
        with pytest.raises(
            ValueError, match=f"GEOAAC_GYM_WORKERS must be an integer >= 1, got '{bad}'"
        ):
            default_workers()


def test_compare_uses_the_cores_by_default_with_the_serial_records(tmp_path, capsys, monkeypatch):
    from geoaac_gym.harness.cores import WORKERS_VARIABLE

    monkeypatch.delenv(WORKERS_VARIABLE)
    monkeypatch.setattr("os.sched_getaffinity", lambda pid: {0, 1}, raising=False)
    argv = ["compare", "--task", TASK, "--episodes", "2", "--selector", "fixed-8"]
    argv += ["--selector", "geoaac", "--seed", "5", "--num-envs", "2", "--quiet"]
    assert cli.main([*argv, "--out", str(tmp_path / "default")]) == 0
    assert cli.main([*argv, "--out", str(tmp_path / "serial"), "--backend", "inprocess"]) == 0
    capsys.readouterr()
    runs = {
        name: json.loads((tmp_path / name / "run.json").read_text())
        for name in ("default", "serial")
    }
    assert [(r["backend"], r["workers"]) for r in runs.values()] == [
        ("process", 2),
        ("inprocess", 1),
    ]

    def records(name: str) -> dict:
        return {
            (e["task"], e["method"], e["episode"]): {
                k: v for k, v in e.items() if k not in TIMING_FIELDS
            }
            for e in episodes_of(tmp_path / name)
        }

    assert len(records("default")) == 4 and records("default") == records("serial")


def test_eval_is_seeded_and_records_videos(tmp_path, capsys):
    pytest.importorskip("moviepy")
    argv = ["eval", "--task", TASK, "--episodes", "2", "--selector", "fixed-4", "--quiet"]
    argv += ["--num-envs", "1", "--seed", "9"]
    videos = tmp_path / "videos"
    assert cli.main([*argv, "--out", str(tmp_path / "a"), "--video", str(videos)]) == 0
    captured = capsys.readouterr()
    assert "differs" not in captured.err  # the filmed reruns replayed the swept episodes
    assert f"videos: 2 episodes -> {videos}" in captured.out
    names = sorted(p.name for p in videos.iterdir())
    assert names == [f"metaworld-reach-v3-fixed-4-episode-{i}.mp4" for i in (0, 1)]
    assert all(p.stat().st_size > 1000 for p in videos.iterdir())

    assert cli.main([*argv, "--out", str(tmp_path / "b"), "--num-envs", "2"]) == 0
    capsys.readouterr()

    def strip(run: str) -> list[dict]:
        return sorted(
            (
                {k: v for k, v in e.items() if k not in TIMING_FIELDS}
                for e in episodes_of(tmp_path / run)
            ),
            key=lambda e: e["episode"],
        )

    assert strip("a") == strip("b")  # num_envs does not change the records
    assert not (tmp_path / "a" / "report").exists()  # eval writes no report unless --report


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--selector", "fixed-x"], "unknown selector 'fixed-x'"),
        (["--task", "metaworld/no-such-task-v3"], "unknown task 'metaworld/no-such-task-v3'"),
        (["--policy", "{tmp}/no-checkpoint"], "no bundled policy or checkpoint directory"),
        (["--out", "{tmp}/a-file/run"], "Not a directory"),
        (["--episodes", "0"], "episodes must be an integer >= 1"),
        (
            ["--task", "robotics/FetchPush-v4"],
            "metaworld-mt10 was not trained on robotics/FetchPush-v4 (its tasks: "
            "metaworld/reach-v3, ",
        ),
        (
            ["--task", "robotics/FetchPush-v4"],
            "the bundled policy `fetch` knows it: --policy fetch",
        ),
        (["--task", "push-v3"], "--task push-v3: unknown task 'push-v3'"),
        (["--task", "push-v3"], "Did you mean metaworld/push-v3"),
        (["--suite", "mt10"], "--suite mt10: unknown suite 'mt10'. Did you mean metaworld-mt10?"),
    ],
)
@pytest.mark.parametrize("command", ["eval", "compare"])
def test_command_line_errors(tmp_path, capsys, command, extra, message):
    (tmp_path / "a-file").write_text("not a directory")
    argv = [command, "--out", str(tmp_path / "run"), "--episodes", "1", "--quiet"]
    if "--task" not in extra:
        argv += ["--task", TASK]
    argv += [e.format(tmp=tmp_path) for e in extra]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"geoaac-gym {command}: error:" in err and message in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "run").exists()  # a failed command leaves no empty run directory


def test_eval_video_errors(tmp_path, capsys, monkeypatch):
    argv = ["eval", "--task", TASK, "--episodes", "1", "--out", str(tmp_path / "run"), "--quiet"]
    argv += ["--video", str(tmp_path / "videos")]
    assert cli.main([*argv, "--video-episodes", "0"]) == 2
    assert "--video-episodes must be an integer >= 1, got 0" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "moviepy", None)  # as if moviepy were not installed
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "needs moviepy: pip install 'geoaac-gym[video]'" in err
    assert not (tmp_path / "run").exists()  # refused before the sweep ran


def test_the_default_job_shows_the_trade_off_of_its_description():
    """The default tasks are the study's hold-4 tasks on its seed, so the committed episodes
    (results/study/hold-4, the first DEFAULT_EPISODES of each task) are the default job's:
    on them GeoAAC beats fixed-2 and fixed-4 in the paired test, and the short horizons cost
    several times the inferences, as the help says."""
    from geoaac_gym.harness.compare import (
        DEFAULT_DESCRIPTION,
        DEFAULT_EPISODES,
        DEFAULT_SELECTORS,
        DEFAULT_TASKS,
    )
    from geoaac_gym.harness.report import (
        POOLED,
        load_episodes,
        method_summaries,
        paired_comparisons,
    )
    from geoaac_gym.harness.sweep import SweepSpec

    study = Path(__file__).resolve().parents[1] / "results" / "study" / "hold-4"
    spec = json.loads((study / "run.json").read_text())["spec"]
    assert set(DEFAULT_TASKS) <= set(spec["tasks"]) and set(DEFAULT_SELECTORS) <= set(
        spec["selectors"]
    )
    # compare's default seed is the study's
    assert spec["seed"] == SweepSpec("p", list(DEFAULT_TASKS), ["geoaac"], 1).seed
    episodes = [
        e
        for e in load_episodes(study)
        if e["task"] in DEFAULT_TASKS
        and e["method"] in DEFAULT_SELECTORS
        and e["episode"] < DEFAULT_EPISODES
    ]
    assert len(episodes) == len(DEFAULT_TASKS) * len(DEFAULT_SELECTORS) * DEFAULT_EPISODES
    pooled = {r["method"]: r for r in paired_comparisons(episodes) if r["task"] == POOLED}
    assert pooled["fixed-2"]["p_value"] < 0.005 and pooled["fixed-4"]["p_value"] < 0.005
    assert pooled["fixed-2"]["wins"] > pooled["fixed-2"]["losses"]
    assert pooled["fixed-4"]["wins"] > pooled["fixed-4"]["losses"]
    cost = method_summaries(episodes)
    assert cost["fixed-2"]["mean_inferences"] > 4 * cost["geoaac"]["mean_inferences"]
    assert cost["geoaac"]["rate"] == 1.0 and cost["fixed-2"]["rate"] < 0.5
    for task in DEFAULT_TASKS:
        assert task.split("@")[0] in DEFAULT_DESCRIPTION
    assert "@delay-4" in DEFAULT_DESCRIPTION and ":data:" not in DEFAULT_DESCRIPTION
