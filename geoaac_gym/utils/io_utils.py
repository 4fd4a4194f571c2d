"""Atomic, durable writes: a reader sees the old file or the new one, never half of either.

Every write goes to a temporary file in the target's directory (``os.replace`` is atomic only
within one file system), is flushed and fsynced, renamed over the target, and the directory is
fsynced so that the rename survives a power cut. Temporary files are named
``.<name>.tmp-<pid>-<random>``; :func:`remove_stale_temporaries` deletes those a killed
process left behind.

>>> import tempfile, os
>>> path = write_json(os.path.join(tempfile.mkdtemp(), "run.json"), {"seed": 0})
>>> path.read_text()
'{\\n  "seed": 0\\n}\\n'
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

__all__ = [
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_text",
    "fsync_dir",
    "remove_stale_temporaries",
    "write_json",
]

TEMP_MARK = ".tmp-"


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """Make renames in ``directory`` durable (POSIX); a no-op where directories cannot be
    opened (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(
    path: str | os.PathLike[str], write: Callable[[IO[Any]], object], mode: str = "wb"
) -> Path:
    """Call ``write(f)`` on a temporary file opened with ``mode`` and rename it to ``path``.

    The parent directory must exist. On any error (``KeyboardInterrupt`` included) the
    temporary file is removed and ``path`` is left as it was. Returns ``path``.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    tmp = path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}")
    try:
        encoding = None if "b" in mode else "utf-8"
        with open(tmp, "x" + mode[1:], encoding=encoding) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see the module)."""
    return atomic_write(path, lambda f: f.write(data), "wb")


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see the module)."""
    return atomic_write(path, lambda f: f.write(text), "w")


def write_json(path: str | os.PathLike[str], data: Any) -> Path:
    """Write ``data`` as indented JSON with a final newline, atomically."""
    return atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def remove_stale_temporaries(directory: str | os.PathLike[str], pattern: str = "*") -> int:
    """Delete the temporary files :func:`atomic_write` left in ``directory`` (a killed writer);
    ``pattern`` narrows them by target name. Returns how many were removed."""
    removed = 0
    for tmp in Path(directory).glob(f".{pattern}{TEMP_MARK}*"):
        tmp.unlink(missing_ok=True)
        removed += 1
    return removed
