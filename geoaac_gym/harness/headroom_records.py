"""The decisions file of a headroom run (:mod:`geoaac_gym.harness.headroom`): its records'
key, and how it is read back.

A record is one JSON line, written whole with its newline last; bytes after the last newline
are a write cut by a kill. A decision is keyed by ``(task, episode, decision)``; a key written
twice keeps its first record (the run never writes one twice).

>>> decision_key({"task": "metaworld/reach-v3", "episode": 2, "decision": 7, "q_base": 1.0})
('metaworld/reach-v3', 2, 7)
"""

from __future__ import annotations

import gzip
import json
import os
from pathlib import Path
from typing import Any

__all__ = [
    "DECISIONS_FILE",
    "KEY_FIELDS",
    "Key",
    "decision_key",
    "decisions_path",
    "read_decisions",
]

DECISIONS_FILE = "decisions.jsonl"
#: The fields of a decision's key.
KEY_FIELDS = ("task", "episode", "decision")

Key = tuple[str, int, int]  # (task, episode, decision)


def decision_key(record: dict[str, Any]) -> Key:
    """``(task, episode, decision)`` of a decision record."""
    return (record["task"], int(record["episode"]), int(record["decision"]))


def decisions_path(path: str | os.PathLike[str]) -> Path:
    """The decisions file of an output directory (plain, else ``.gz``), or ``path`` itself."""
    path = Path(path)
    if not path.is_dir():
        return path
    plain, packed = path / DECISIONS_FILE, path / (DECISIONS_FILE + ".gz")
    return plain if plain.is_file() or not packed.is_file() else packed


def read_decisions(path: str | os.PathLike[str], *, repair: bool = False) -> list[dict[str, Any]]:
    """The decision records of a decisions file (``.gz`` too), in file order, the first
    line of a key kept; ``[]`` without a file. A last line without its newline is a write cut
    by a kill: dropped (and cut out of the file with ``repair=True``); any other line that is
    not a JSON object is a ``ValueError`` naming it."""
    path = Path(path)
    if not path.is_file():
        return []
    data = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
    whole = data[: data.rfind(b"\n") + 1]
    if repair and len(whole) < len(data) and path.suffix != ".gz":
        with open(path, "r+b") as f:
            f.truncate(len(whole))
            f.flush()
            os.fsync(f.fileno())
    records: dict[Key, dict[str, Any]] = {}
    for number, line in enumerate(whole.splitlines(), 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            key = decision_key(record)
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(
                f"{path}:{number}: not a decision record ({type(exc).__name__}: {exc}); the file "
                "is damaged: rerun with overwrite (--overwrite) or repair it by hand"
            ) from None
        records.setdefault(key, record)
    return list(records.values())
