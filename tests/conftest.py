"""Test-suite set-up: the naive reference implementation is importable as ``reference``.

pytest runs with ``--import-mode=importlib`` and ``tests`` is no package, so the folder is put
on ``sys.path`` for that one helper module (``tests/reference.py``).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
