"""``geoaac_gym.harness.rundir``: the reader's duplicate and damage rules, the fsync-ed appender,
the lock, the resume check, the canonical order and the byte-stable, atomic packing."""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path

import pytest

from geoaac_gym.harness import rundir
from geoaac_gym.harness.rundir import (
    EPISODES_FILE,
    PACKED_FILE,
    RUN_FILE,
    EpisodeLog,
    canonical_order,
    check_resume,
    locked,
    pack_episodes,
    read_episodes,
    run_order,
    spec_extends,
    unpack_episodes,
)


def rec(i: int, method: str = "m", task: str = "t", **extra) -> dict:
    return {"task": task, "method": method, "episode": i, **extra}


def write(path: Path, records: list[dict], tail: str = "") -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + tail)
    return path


# --- duplicates ------------------------------------------------------------------------------


def test_each_duplicate_rule(tmp_path):
    path = write(tmp_path / EPISODES_FILE, [rec(0, v=1), rec(1), rec(0, v=2), rec(2)])
    assert read_episodes(path, duplicates="first") == [rec(0, v=1), rec(1), rec(2)]
    # the last record of a key, in the place of its first line
    assert read_episodes(path, duplicates="last") == [rec(0, v=2), rec(1), rec(2)]
    with pytest.raises(ValueError, match=r"episodes.jsonl:3: episode \('t', 'm', 0\) is written twice \(first on line 1\)"):  # fmt: skip
        read_episodes(path, duplicates="error")
    with pytest.raises(ValueError, match="duplicates must be one of"):
        read_episodes(path, duplicates="newest")
    with pytest.raises(TypeError):
        read_episodes(path)  # every caller says which rule it reads by


def test_keys_are_integers_and_required_fields_are_checked(tmp_path):
    path = write(tmp_path / EPISODES_FILE, [rec(0), rec(0.0, v=1)])  # 0.0: the same episode
    assert read_episodes(path, duplicates="first") == [rec(0)]
    write(path, [rec(0), {"task": "t", "episode": 1}])
    with pytest.raises(ValueError, match=r":2: episode record lacks method"):
        read_episodes(path, duplicates="first")
    write(path, [rec(0)])
    with pytest.raises(ValueError, match=r":1: episode record lacks success"):
        read_episodes(path, duplicates="first", required=("task", "success"))


# --- damaged lines ---------------------------------------------------------------------------


def test_strict_reading_drops_only_a_torn_or_garbled_last_line(tmp_path):
    good = [rec(0), rec(1)]
    text = "".join(json.dumps(e) + "\n" for e in good)
    path = tmp_path / EPISODES_FILE
    path.write_text(text + json.dumps(rec(2)))  # complete JSON, but no newline: torn
    assert read_episodes(path, duplicates="first") == good and path.read_text() != text
    assert read_episodes(path, duplicates="first", repair=True) == good
    assert path.read_text() == text
    path.write_text(text + "\n\x00\x00\n")  # a garbled last line (a crash) after a blank one
    assert read_episodes(path, duplicates="first", repair=True) == good
    assert path.read_text() == text + "\n"
    path.write_text(text + "[1, 2]\n")  # JSON, but no object
    assert read_episodes(path, duplicates="first") == good
    path.write_text(json.dumps(rec(0)) + "\nnot json\n" + json.dumps(rec(1)) + "\n")
    with pytest.raises(ValueError, match=r"episodes.jsonl:2: not an episode record"):
        read_episodes(path, duplicates="first")
    assert read_episodes(tmp_path / "missing.jsonl", duplicates="first") == []


def test_lenient_reading_skips_every_bad_line_with_one_warning(tmp_path):
    path = tmp_path / EPISODES_FILE
    path.write_text(
        json.dumps(rec(0)) + "\n" + '{"task": "x", "me' + json.dumps(rec(9)) + "\n[3]\n"
        + json.dumps(rec(1))  # complete, without its newline: kept
    )  # fmt: skip
    before = path.read_text()
    with pytest.warns(UserWarning, match=r"skipped 2 unreadable line\(s\).*line\(s\) 2, 3$"):
        assert read_episodes(path, duplicates="last", bad_lines="skip") == [rec(0), rec(1)]
    assert path.read_text() == before  # never repaired
    with pytest.raises(ValueError, match="repair=True needs a plain file"):
        read_episodes(path, duplicates="last", bad_lines="skip", repair=True)


def test_packed_files_read_like_plain_ones(tmp_path):
    write(tmp_path / EPISODES_FILE, [rec(1), rec(0)])
    plain = read_episodes(tmp_path / EPISODES_FILE, duplicates="first")
    (tmp_path / PACKED_FILE).write_bytes(gzip.compress((tmp_path / EPISODES_FILE).read_bytes()))
    assert read_episodes(tmp_path / PACKED_FILE, duplicates="first") == plain
    assert rundir.episodes_path(tmp_path) == tmp_path / EPISODES_FILE  # plain first
    (tmp_path / EPISODES_FILE).unlink()
    assert rundir.episodes_path(tmp_path) == tmp_path / PACKED_FILE
    with pytest.raises(ValueError, match="repair=True needs a plain file"):
        read_episodes(tmp_path / PACKED_FILE, duplicates="first", repair=True)


# --- writing ---------------------------------------------------------------------------------


def test_the_log_appends_whole_lines_and_fsyncs_every_write(tmp_path, monkeypatch):
    path = write(tmp_path / EPISODES_FILE, [rec(0)])
    synced = []
    real = os.fsync

    def fsync(fd):
        synced.append(os.fstat(fd).st_size)  # what is on disk when fsync runs
        real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    with EpisodeLog(path) as log:
        log.write([rec(1), rec(2)])
        log.write([])  # nothing: no write, no fsync
        log.write([rec(3)])
    sizes = [len("".join(json.dumps(rec(i)) + "\n" for i in range(n))) for n in (3, 4)]
    assert synced == sizes
    assert read_episodes(path, duplicates="error") == [rec(i) for i in range(4)]


def test_the_lock_refuses_a_second_holder(tmp_path):
    with locked(tmp_path), pytest.raises(ValueError, match="another sweep is running"):
        with locked(tmp_path):
            pass
    with locked(tmp_path):  # released
        pass


def test_resume_check(tmp_path):
    spec = {"policy": "p", "selectors": ["a", "b"], "episodes": 2}
    check_resume(tmp_path, None, spec, "sha")  # a fresh directory
    run = {"spec": {**spec, "selectors": ["a"]}, "policy_sha256": "sha"}
    check_resume(tmp_path, run, spec, "sha")  # more selectors: extended in place
    assert spec_extends(run["spec"], spec) and not spec_extends(spec, run["spec"])
    with pytest.raises(ValueError, match=r"other settings: .*--episodes \(2 there, 3 now\)"):
        check_resume(tmp_path, run, {**spec, "episodes": 3}, "sha")
    # --num-envs changes no record: a run resumes across it
    check_resume(tmp_path, {"spec": {**spec, "num_envs": 1}}, {**spec, "num_envs": 10}, "sha")
    with pytest.raises(ValueError, match=r"--no-stop-on-success: stop_on_success \(True there"):
        check_resume(tmp_path, {"spec": {**spec, "stop_on_success": True}}, spec, "sha")
    with pytest.raises(ValueError, match="the checkpoint 'p' changed"):
        check_resume(tmp_path, run, spec, "other-sha")
    check_resume(tmp_path, {"spec": spec}, spec, "sha")  # no fingerprint saved: accepted
    write(tmp_path / EPISODES_FILE, [rec(0)])
    with pytest.raises(ValueError, match=f"has {EPISODES_FILE} but no {RUN_FILE}"):
        check_resume(tmp_path, None, spec, "sha")


# --- order and packing -----------------------------------------------------------------------


def test_canonical_order_follows_the_spec_then_names(tmp_path):
    (tmp_path / RUN_FILE).write_text(
        json.dumps({"spec": {"tasks": ["b", "a"], "selectors": ["geoaac", "fixed-4"]}})
    )
    assert run_order(tmp_path) == (["b", "a"], ["geoaac", "fixed-4"])
    episodes = [rec(1, "fixed-4", "a"), rec(0, "zz", "b"), rec(0, "fixed-4", "b"), rec(3, "x", "c")]
    episodes += [rec(2, "geoaac", "b"), rec(0, "aa", "b")]
    ordered = canonical_order(episodes, *run_order(tmp_path))
    assert [(e["task"], e["method"], e["episode"]) for e in ordered] == [
        ("b", "geoaac", 2), ("b", "fixed-4", 0), ("b", "aa", 0), ("b", "zz", 0),
        ("a", "fixed-4", 1), ("c", "x", 3),
    ]  # fmt: skip
    assert run_order(tmp_path / "nothing") == ([], [])


def test_pack_has_no_timestamp_keeps_first_records_and_is_atomic(tmp_path, monkeypatch):
    write(tmp_path / EPISODES_FILE, [rec(1), rec(0, v=1), rec(0, v=2)], tail='{"torn')
    packed = pack_episodes(tmp_path)
    data = packed.read_bytes()
    assert data[4:8] == b"\0\0\0\0"  # gzip MTIME: none, so the same episodes give the same bytes
    lines = gzip.decompress(data).decode().splitlines()
    assert [json.loads(x) for x in lines] == [rec(0, v=1), rec(1)]
    assert not (tmp_path / EPISODES_FILE).exists()

    unpack_episodes(tmp_path)
    assert read_episodes(tmp_path / EPISODES_FILE, duplicates="error") == [rec(0, v=1), rec(1)]
    write(tmp_path / EPISODES_FILE, [rec(0, v=1), rec(1), rec(2)])

    def fail(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)  # the rename of the temporary file fails
    with pytest.raises(OSError, match="disk full"):
        pack_episodes(tmp_path)
    assert packed.read_bytes() == data and (tmp_path / EPISODES_FILE).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == [EPISODES_FILE, PACKED_FILE]
