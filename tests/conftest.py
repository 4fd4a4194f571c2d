"""Test-suite set-up: the helper modules ``reference`` (the naive reference implementation)
and ``tiny_policies`` (small untrained flow policies) are importable.

pytest runs with ``--import-mode=importlib`` and ``tests`` is no package, so the folder is put
on ``sys.path`` for those helper modules (``tests/reference.py``, ``tests/tiny_policies.py``).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
