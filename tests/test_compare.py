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

TASK = "metaworld/reach-v3"


def episodes_of(run_dir: Path) -> list[dict]:
    lines = (run_dir / "episodes.jsonl").read_text().splitlines()
    return [json.loads(line) for line in lines if line.strip()]


def table_cells(stdout: str, methods: list[str]) -> dict[str, tuple[int, int]]:
    """The ``k/n`` cells of the printed success table's row for TASK, by method."""
    lines = stdout.splitlines()
    header = next(i for i, line in enumerate(lines) if line.split()[:1] == ["task"])
    assert lines[header].split()[1:] == methods
    row = next(line for line in lines[header + 1 :] if line.startswith(TASK))
    cells = re.findall(r"(\d+)/(\d+) \(\d+%\)", row)
    assert len(cells) == len(methods), row
    return {m: (int(k), int(n)) for m, (k, n) in zip(methods, cells, strict=True)}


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
    for method in methods:
        mine = [e for e in episodes if e["method"] == method]
        row = next(line for line in lines[cost:] if line.startswith(f"| {method} |"))
        cols = [c.strip() for c in row.strip("|").split("|")]
        assert float(cols[2]) == pytest.approx(sum(e["inferences"] for e in mine) / 2, abs=0.005)
        assert float(cols[3]) == pytest.approx(sum(e["length"] for e in mine) / 2, abs=0.05)
    assert f"{cells['geoaac'][0]}/2" in report
    assert "4 episodes in" in stdout and "report:" in stdout

    # Rerunning resumes: nothing left to run, the same table.
    assert cli.main([*argv, "--out", str(out)]) == 0
    assert table_cells(capsys.readouterr().out, methods) == cells
    assert len(episodes_of(out)) == 4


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
            ({k: v for k, v in e.items() if k != "seconds"} for e in episodes_of(tmp_path / run)),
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
    assert not (tmp_path / "run" / "episodes.jsonl").exists()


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
