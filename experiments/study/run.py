"""Run the study: ``geoaac-gym study`` with this folder's configuration (``config.py``).

::

    python experiments/study/run.py --list          # every regime and its geoaac-gym sweep
    python experiments/study/run.py hold-4          # run, resume or extend one regime
    python experiments/study/run.py --all           # everything (resumable: kill it and rerun)
    python experiments/study/run.py --summary       # only rebuild results/study/summary.md
    python experiments/study/run.py hold-4 --rerun ms   # MS's episodes again, after a fix

Every other option of ``geoaac-gym study`` passes through (``--help`` lists them). The
command replaces this process, so Ctrl-C reaches it directly.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

CONFIG = Path(__file__).resolve().with_name("config.py")


def main(argv: list[str]) -> None:
    """Replace this process with ``geoaac-gym study --config CONFIG ARGV...``; the config
    is named relative to the working directory, as ``run.json`` records the command."""
    config = os.path.relpath(CONFIG)
    command = [sys.executable, "-m", "geoaac_gym.cli", "study", "--config", config, *argv]
    os.execv(sys.executable, command)


if __name__ == "__main__":
    main(sys.argv[1:])
