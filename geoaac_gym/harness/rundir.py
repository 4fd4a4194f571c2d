"""The run directory: the one module that knows its files and how they are read and written.

::

    RUN_DIR/
      run.json            the sweep's spec, the commands that wrote to it, versions, commit,
                          the checkpoint's fingerprint, times, episodes done, the backend
                          and workers (a ray run's cluster as ``ray_address``, ``local``
                          for a private local Ray)
      episodes.jsonl      one JSON object per finished episode, appended and fsync-ed
      episodes.jsonl.gz   the packed form: the same lines in canonical order, gzip without a
                          timestamp (the same episodes give the same bytes)
      .lock               held (flock) while a sweep writes
      rerun.json          while methods dropped by drop_methods are being run again
      reruns.jsonl        one line per finished rerun
      report/             the report (geoaac_gym.harness.report)

An episode is keyed by ``(task, method, episode)``; :func:`read_episodes` takes the rule by
which a key written twice is read (:data:`DUPLICATES`).

>>> canonical_key(["b", "a"], ["geoaac", "fixed-4"])({"task": "a", "method": "x", "episode": 2})
(1, 'a', 2, 'x', 2)
"""

from __future__ import annotations

import contextlib
import gzip
import io
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.utils.io_utils import atomic_write, atomic_write_bytes
from geoaac_gym.utils.resume import changed_settings
from geoaac_gym.utils.validation import check_choice

__all__ = [
    "BAD_LINES",
    "DUPLICATES",
    "EPISODES_FILE",
    "FORMAT_VERSION",
    "KEY_FIELDS",
    "LOCK_FILE",
    "PACKED_FILE",
    "REPORT_DIR",
    "RERUNS_FILE",
    "RERUN_FILE",
    "RUN_FILE",
    "UNRECORDED_SETTINGS",
    "EpisodeLog",
    "canonical_key",
    "canonical_order",
    "check_resume",
    "check_writable",
    "drop_methods",
    "episode_key",
    "episodes_path",
    "finish_rerun",
    "locked",
    "pack_episodes",
    "read_episodes",
    "read_run",
    "run_order",
    "spec_extends",
    "unpack_episodes",
]

#: Version of the ``RUN_DIR`` layout (``run.json["format"]``).
FORMAT_VERSION = 1
RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
PACKED_FILE = EPISODES_FILE + ".gz"
LOCK_FILE = ".lock"
RERUN_FILE = "rerun.json"
RERUNS_FILE = "reruns.jsonl"
REPORT_DIR = "report"
#: The fields of an episode's key.
KEY_FIELDS = ("task", "method", "episode")
#: The rules :func:`read_episodes` reads a key written twice by.
DUPLICATES = ("error", "first", "last")
#: What :func:`read_episodes` does with a damaged line that is not the last.
BAD_LINES = ("raise", "skip")
#: Spec settings that change no episode's record: a run resumes across another value.
UNRECORDED_SETTINGS = ("num_envs",)
#: The options of the spec settings named otherwise than ``--field-name``.
_SPEC_OPTIONS = {
    "tasks": "--task",
    "selectors": "--selector",
    "stop_on_success": "--no-stop-on-success: stop_on_success",
}

Key = tuple[str, str, int]  # (task, method, episode)


def episode_key(episode: dict[str, Any]) -> Key:
    """``(task, method, episode)`` of an episode record."""
    return (episode["task"], episode["method"], int(episode["episode"]))


# --- reading ---------------------------------------------------------------------------------


def episodes_path(path: str | os.PathLike) -> Path:
    """The episodes file of a run directory (plain, else packed) or ``path`` itself."""
    path = Path(path)
    if not path.is_dir():
        return path
    plain, packed = path / EPISODES_FILE, path / PACKED_FILE
    return plain if plain.is_file() or not packed.is_file() else packed


def read_episodes(
    path: str | os.PathLike,
    *,
    duplicates: str,
    bad_lines: str = "raise",
    repair: bool = False,
    required: Sequence[str] = KEY_FIELDS,
) -> list[dict[str, Any]]:
    """The episode dicts of an episodes file (``.gz`` too), in file order; ``[]`` if there
    is none. Unknown keys are kept.

    A torn last line (bytes after the last newline: a write cut by a kill) or a garbled one
    is dropped.

    Args:
        path: the file (:func:`episodes_path` finds a run directory's).
        duplicates: the record of a key written twice: ``"first"`` (later lines ignored: the
            sweep's resume), ``"last"`` (the last, in the place of the first: the report) or
            ``"error"`` (a ``ValueError``).
        bad_lines: a damaged line that is not the last: ``"raise"`` a ``ValueError``, or
            ``"skip"`` every such line with one warning (a complete last line without its
            newline is then kept).
        repair: cut a torn or garbled last line out of the file (plain files and
            ``bad_lines="raise"`` only).
        required: the keys every record must have (a ``ValueError`` naming the line if not).
    """
    check_choice(duplicates, "duplicates", DUPLICATES)
    check_choice(bad_lines, "bad_lines", BAD_LINES)
    path = Path(path)
    if not path.exists():
        return []
    packed = path.suffix == ".gz"
    if repair and (packed or bad_lines == "skip"):
        raise ValueError("repair=True needs a plain file and bad_lines='raise'")
    data = gzip.decompress(path.read_bytes()) if packed else path.read_bytes()
    parsed, good_end, skipped = _parse_lines(path, data, bad_lines == "skip")
    if skipped:
        warnings.warn(
            f"{path}: skipped {len(skipped)} unreadable line(s) (truncated or interleaved "
            f"writes): line(s) {', '.join(map(str, skipped[:10]))}"
            + (" ..." if len(skipped) > 10 else ""),
            stacklevel=3,
        )
    if repair and good_end < len(data):
        with open(path, "r+b") as f:
            f.truncate(good_end)
            f.flush()
            os.fsync(f.fileno())
    return _deduplicated(path, parsed, duplicates, required)


def _parse_lines(
    path: Path, data: bytes, skip: bool
) -> tuple[list[tuple[int, dict[str, Any]]], int, list[int]]:
    """``([(line number, record)], end of the last good line, skipped line numbers)``."""
    # Lines are written whole, newline last: bytes after the last newline are a torn write
    # (kept as a line when skipping: a complete record without its newline is read).
    lines = data.split(b"\n")
    if not skip or not lines[-1].strip():
        lines = lines[:-1]
    parsed: list[tuple[int, dict[str, Any]]] = []
    skipped: list[int] = []
    good_end = offset = 0  # good_end: the end of the last line that parsed
    for number, line in enumerate(lines, 1):
        offset += len(line) + 1
        if not line.strip():
            good_end = offset
            continue
        try:
            record = json.loads(line)
            if not isinstance(record, dict):
                raise ValueError("not a JSON object")
        except ValueError as exc:
            if skip:
                skipped.append(number)
                continue
            if number == len(lines) and not data[offset:].strip():
                break  # the last line, garbled by a crash: dropped like a torn one
            raise ValueError(
                f"{path}:{number}: not an episode record ({exc}); the file is damaged: "
                "rerun with --overwrite (or repair it by hand)"
            ) from None
        parsed.append((number, record))
        good_end = offset
    return parsed, min(good_end, len(data)), skipped


def _deduplicated(
    path: Path, parsed: list[tuple[int, dict[str, Any]]], duplicates: str, required: Sequence[str]
) -> list[dict[str, Any]]:
    records: dict[Key, dict[str, Any]] = {}
    lines: dict[Key, int] = {}
    for number, record in parsed:
        missing = [key for key in required if key not in record]
        if missing:
            raise ValueError(f"{path}:{number}: episode record lacks {', '.join(missing)}")
        key = episode_key(record)
        if key not in records:
            records[key], lines[key] = record, number
        elif duplicates == "last":
            records[key] = record
        elif duplicates == "error":
            raise ValueError(
                f"{path}:{number}: episode {key} is written twice (first on line {lines[key]})"
            )
    return list(records.values())


# --- writing ---------------------------------------------------------------------------------


class EpisodeLog:
    """Appends episode lines to an episodes file; every write is flushed and fsync-ed."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.file = open(path, "a", encoding="utf-8")  # noqa: SIM115 - closed by close()

    def write(self, episodes: Sequence[dict[str, Any]]) -> None:
        """Append one line per episode, then flush and fsync."""
        if not episodes:
            return
        self.file.write("".join(json.dumps(e) + "\n" for e in episodes))
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> EpisodeLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@contextlib.contextmanager
def locked(run_dir: str | os.PathLike) -> Iterator[None]:
    """Hold ``RUN_DIR/.lock``: a second sweep on the same dir would write duplicates."""
    run_dir = Path(run_dir)
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    with open(run_dir / LOCK_FILE, "a") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise ValueError(
                f"another sweep is running in {run_dir} (it holds {LOCK_FILE})"
            ) from None
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def check_writable(path: Path) -> str | None:
    """Why ``path`` cannot be a run directory, or ``None``."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        return f"--out {path}: cannot write there ({exc.strerror or exc})"
    return None


# --- run.json and resume ---------------------------------------------------------------------


def read_run(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """``run.json`` of ``run_dir`` (``{}`` if it is no object); ``None`` if there is none."""
    path = Path(run_dir) / RUN_FILE
    if not path.exists():
        return None
    try:
        run = json.loads(path.read_text())
    except ValueError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); rerun with --overwrite") from None
    return run if isinstance(run, dict) else {}


def spec_extends(saved: object, wanted: dict[str, Any]) -> bool:
    """Whether spec dict ``wanted`` is ``saved`` with more selectors: the run can be extended
    in place.

    >>> spec_extends({"episodes": 2, "selectors": ["a"]}, {"episodes": 2, "selectors": ["a", "b"]})
    True
    """
    if not isinstance(saved, dict) or not isinstance(saved.get("selectors"), list):
        return False
    same_rest = {k: v for k, v in saved.items() if k != "selectors"} == {
        k: v for k, v in wanted.items() if k != "selectors"
    }
    return same_rest and set(saved["selectors"]) <= set(wanted["selectors"])


def check_resume(
    run_dir: Path, run: dict[str, Any] | None, spec: dict[str, Any], sha: str | None
) -> None:
    """Refuse to add episodes of spec dict ``spec`` (checkpoint fingerprint ``sha``) to a run
    dir that holds another spec's (``run``: its :func:`read_run`). The settings of
    :data:`UNRECORDED_SETTINGS` may differ, and more selectors extend the run in place.

    Raises:
        ValueError: naming each option that differs, with both values.
    """
    hint = "rerun with the same options to resume, or pass --overwrite, or choose another --out"
    if run is None:
        if (run_dir / EPISODES_FILE).exists():
            raise ValueError(f"{run_dir} has {EPISODES_FILE} but no {RUN_FILE}; {hint}")
        return
    saved = run.get("spec")
    saved = _recorded(saved if isinstance(saved, dict) else {})
    wanted = _recorded(spec)
    if saved != wanted and not spec_extends(saved, wanted):
        changes = changed_settings(saved, wanted, _SPEC_OPTIONS)
        raise ValueError(f"{run_dir} holds a sweep with other settings: {changes}; {hint}")
    if run.get("policy_sha256") not in (None, sha):
        raise ValueError(
            f"the checkpoint {spec.get('policy')!r} changed since {run_dir} was started (its "
            f"config.json sha256 differs); {hint}"
        )


def _recorded(spec: dict[str, Any]) -> dict[str, Any]:
    """The settings of spec dict ``spec`` that its records depend on."""
    return {k: v for k, v in spec.items() if k not in UNRECORDED_SETTINGS}


# --- canonical order -------------------------------------------------------------------------


def canonical_key(
    tasks: Sequence[str], methods: Sequence[str]
) -> Callable[[dict[str, Any]], tuple[int, str, int, str, int]]:
    """The sort key of the canonical order: task, then method (both in the given order;
    others after them, by name), then episode."""
    task_rank = {t: i for i, t in enumerate(tasks)}
    method_rank = {m: i for i, m in enumerate(methods)}

    def key(e: dict[str, Any]) -> tuple[int, str, int, str, int]:
        t, m = e["task"], e["method"]
        return (
            task_rank.get(t, len(task_rank)),
            t,
            method_rank.get(m, len(method_rank)),
            m,
            int(e["episode"]),
        )

    return key


def canonical_order(
    episodes: Sequence[dict[str, Any]], tasks: Sequence[str], methods: Sequence[str]
) -> list[dict[str, Any]]:
    """``episodes`` in the canonical order (:func:`canonical_key`)."""
    return sorted(episodes, key=canonical_key(tasks, methods))


def run_order(run_dir: str | os.PathLike) -> tuple[list[str], list[str]]:
    """The tasks and methods (selector labels) of ``run.json``'s spec; ``([], [])`` without."""
    from geoaac_gym.selectors import make_selector

    try:
        spec = json.loads((Path(run_dir) / RUN_FILE).read_text())["spec"]
        return list(spec["tasks"]), [make_selector(s).label for s in spec["selectors"]]
    except (OSError, ValueError, KeyError, TypeError):
        return [], []


# --- packing ---------------------------------------------------------------------------------


def pack_episodes(run_dir: str | os.PathLike) -> Path | None:
    """``episodes.jsonl`` -> ``episodes.jsonl.gz``, written atomically: the canonical order of
    ``run.json``'s spec, gzip without a timestamp (the same episodes give the same bytes),
    the first record of a key kept (a torn last line is cut). The plain file is removed.
    Returns the packed path, or ``None`` when there is nothing to pack."""
    run_dir = Path(run_dir)
    plain, packed = run_dir / EPISODES_FILE, run_dir / PACKED_FILE
    if not plain.exists():
        return packed if packed.exists() else None
    episodes = read_episodes(plain, duplicates="first", repair=True)
    episodes = canonical_order(episodes, *run_order(run_dir))
    text = "".join(json.dumps(e, sort_keys=False) + "\n" for e in episodes).encode()
    buffer = io.BytesIO()
    with gzip.GzipFile(fileobj=buffer, mode="wb", mtime=0, filename="") as gz:
        gz.write(text)
    atomic_write_bytes(packed, buffer.getvalue())
    plain.unlink()
    return packed


def unpack_episodes(run_dir: str | os.PathLike) -> None:
    """``episodes.jsonl.gz`` -> ``episodes.jsonl`` unless the plain file (the newer) exists."""
    run_dir = Path(run_dir)
    plain, packed = run_dir / EPISODES_FILE, run_dir / PACKED_FILE
    if plain.exists() or not packed.exists():
        return
    with gzip.open(packed, "rb") as src:
        atomic_write(plain, lambda dst: shutil.copyfileobj(src, dst), "wb")


# --- reruns ----------------------------------------------------------------------------------


def drop_methods(run_dir: str | os.PathLike, methods: Sequence[str]) -> dict[str, Any]:
    """Start running ``methods`` (labels) of ``run_dir`` again: their episodes are removed
    (the rest packed in canonical order), so that resuming the sweep runs them afresh, and
    :data:`RERUN_FILE` says so. Interrupted, the rerun resumes: while that file names the same
    methods, nothing more is dropped (the episodes already rerun are kept). Returns the
    marker (``{"methods", "dropped", "started", "git"}``); :func:`finish_rerun` logs it when
    the run is complete.
    """
    from geoaac_gym.utils.io_utils import write_json
    from geoaac_gym.utils.provenance import git_commit

    run_dir = Path(run_dir)
    methods = sorted(set(methods))
    marker_path = run_dir / RERUN_FILE
    if marker_path.exists():
        marker = json.loads(marker_path.read_text())
        if marker.get("methods") == methods:
            return marker  # an interrupted rerun: resume it
        raise ValueError(
            f"{run_dir} is still rerunning {marker.get('methods')} ({RERUN_FILE}); finish that "
            f"rerun (run the same command again) before rerunning {methods}"
        )
    unpack_episodes(run_dir)
    plain = run_dir / EPISODES_FILE
    episodes = read_episodes(plain, duplicates="first", repair=True)
    kept = [e for e in episodes if e["method"] not in methods]
    marker = {
        "methods": methods,
        "dropped": len(episodes) - len(kept),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "git": git_commit(),
    }
    write_json(marker_path, marker)  # first: a kill after it resumes, never drops twice
    text = "".join(json.dumps(e) + "\n" for e in kept)
    atomic_write_bytes(plain, text.encode())
    pack_episodes(run_dir)
    return marker


def finish_rerun(run_dir: str | os.PathLike) -> dict[str, Any] | None:
    """Log the rerun of :data:`RERUN_FILE` in :data:`RERUNS_FILE` (with ``finished``) and
    remove the marker; ``None`` when no rerun is under way. Call it when the run is complete."""
    run_dir = Path(run_dir)
    marker_path = run_dir / RERUN_FILE
    if not marker_path.exists():
        return None
    marker = json.loads(marker_path.read_text())
    marker["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    with open(run_dir / RERUNS_FILE, "a", encoding="utf-8") as f:
        f.write(json.dumps(marker) + "\n")
    marker_path.unlink()
    return marker
