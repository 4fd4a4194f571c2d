"""What a run record stores about where its numbers came from: versions and the git commit."""

from __future__ import annotations

import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

__all__ = ["BASE_DISTRIBUTIONS", "git_commit", "versions"]

#: The distributions every run record lists (more can be asked for).
BASE_DISTRIBUTIONS = (
    "geoaac-gym", "gymnasium", "gymnasium-robotics", "metaworld", "mujoco", "numpy",
    "minari", "h5py",
)  # fmt: skip  # a table of names, several a line


def versions(*extra: str) -> dict[str, str]:
    """``{"python": ..., distribution: version}`` for :data:`BASE_DISTRIBUTIONS` and ``extra``
    (distributions that are not installed are left out).

    >>> v = versions("torch"); v["python"] == sys.version.split()[0] and "numpy" in v
    True
    """
    found = {"python": sys.version.split()[0]}
    for dist in (*BASE_DISTRIBUTIONS, *extra):
        try:
            found[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    return found


def git_commit(root: str | Path | None = None) -> dict[str, Any] | None:
    """``{"commit": sha, "dirty": bool}`` of the checkout holding this package (or ``root``);
    ``None`` when it is not a git checkout or git is missing. ``dirty`` ignores untracked
    files."""
    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    try:

        def git(*args: str) -> str:
            done = subprocess.run(
                ["git", "-C", str(root), *args],
                capture_output=True,
                text=True,
                timeout=10,
                check=True,
            )
            return done.stdout.strip()

        commit = git("rev-parse", "HEAD")
        status = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": bool(status)}
