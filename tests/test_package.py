"""The package as a user meets it: install layout, import cost, README and example scripts."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_python(code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, cwd="/"
    )


def test_import_does_not_load_torch_or_mujoco():
    out = run_python(
        "import sys, geoaac_gym; "
        "print(sorted(m for m in ('torch', 'mujoco', 'metaworld', 'scipy') if m in sys.modules))"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_subpackages_install_under_geoaac_gym_only():
    out = run_python(
        "import importlib.util as u, geoaac_gym.envs, geoaac_gym.policies; "
        "print(u.find_spec('envs') is None, u.find_spec('policies') is None)"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "True"]


def test_chunked_id_is_registered_on_import():
    out = run_python(
        "import gymnasium as gym, geoaac_gym; "
        "env = gym.make('geoaac_gym/Chunked-v0', env_id='Reacher-v5', selector='fixed-4'); "
        "print(type(env.unwrapped).__name__, env.get_wrapper_attr('selector').label)"
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ReacherEnv", "fixed-4"]


def test_readme_usage_example_runs():
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert blocks, "the README has no python usage example"
    out = run_python(blocks[0])
    assert out.returncode == 0, out.stderr
    lines = out.stdout.split("\n")
    assert len([line for line in lines if line.strip()]) >= 1


def test_readme_strategy_table_names_every_selector():
    """Each name of ``SELECTOR_NAMES`` (its base, before any options) has a row."""
    from geoaac_gym.selectors import SELECTOR_NAMES

    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Strategies", 1)[1].split("\n## ", 1)[0]
    first_cells = re.findall(r"^\| (.+?) \|", section, flags=re.M)
    named = {n.split("[")[0] for cell in first_cells for n in re.findall(r"`([^`]+)`", cell)}
    missing = [n for n in SELECTOR_NAMES if n.split("[")[0] not in named]
    assert not missing, f"the README's strategy table lacks {missing}"


@pytest.mark.parametrize("page", ["README.md", "docs/guide.md"])
def test_relative_links_resolve(page):
    """Every relative link of the README and the user guide names a file or folder."""
    path = ROOT / page
    targets = re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", path.read_text())
    missing = [t for t in targets if not (path.parent / t).exists()]
    assert targets and not missing, f"{page} links to missing {missing}"


@pytest.mark.parametrize("selector", ["fixed-4", "geoaac", "ms", "sa"])
def test_example_script_runs_every_selector(selector):
    out = subprocess.run(
        [
            sys.executable,
            str(ROOT / "examples" / "chunked_selectors.py"),
            "--episodes",
            "1",
            "--selectors",
            selector,
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    row = [line for line in out.stdout.splitlines() if line.startswith(selector)]
    assert len(row) == 1
    inferences = float(row[0].split()[-3])
    assert 50 / 16 <= inferences <= 50  # Reacher's 50 steps in chunks of 1..16
