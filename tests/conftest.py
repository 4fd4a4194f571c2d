"""Test-suite set-up: the helper modules ``reference`` (the naive reference implementation)
and ``tiny_policies`` (small untrained flow policies) are importable, the fixture
``one_torch_thread`` is shared, and ``GEOAAC_GYM_WORKERS=1`` keeps a command's sweep in this
process unless its test names a backend.

pytest runs with ``--import-mode=importlib`` and ``tests`` is no package, so the folder is put
on ``sys.path`` for those helper modules (``tests/reference.py``, ``tests/tiny_policies.py``).
"""

import os
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
# The cheap start (without it, one worker process per core: geoaac_gym.harness.cores).
os.environ["GEOAAC_GYM_WORKERS"] = "1"


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module, as sweep workers use: on 2 busy cores, 2 are 10x slower."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
