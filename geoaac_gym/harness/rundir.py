"""The run directory: the one module that knows its files and how they are read and written."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["check_writable"]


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
