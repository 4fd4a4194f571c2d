"""The wheel a user installs: every package, the bundled checkpoints and experts, no warnings."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_holds_every_package_and_the_bundled_data_and_builds_quietly(tmp_path: Path) -> None:
    tracked = subprocess.run(
        ["git", "-C", str(ROOT), "ls-files", "-co", "--exclude-standard"],
        capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    source = tmp_path / "src"
    for name in tracked:
        if name.startswith(("results/", "tests/", "experiments/")) or not (ROOT / name).is_file():
            continue  # measurements, tests and experiments are not part of the wheel
        (source / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, source / name)
    packages = {p.parent for p in source.rglob("__init__.py")}  # before the build adds build/
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-w", str(tmp_path / "dist"), str(source)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr[-2000:]
    log = build.stdout + build.stderr
    assert "BuildBackendWarning" not in log and "would be ignored" not in log, log[-3000:]
    (wheel,) = (tmp_path / "dist").glob("geoaac_gym-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())

    for package in packages:
        rel = package.relative_to(source)
        folder = {"envs": "geoaac_gym/envs", "policies": "geoaac_gym/policies"}.get(
            rel.parts[0], rel.parts[0]
        )
        installed = "/".join((folder, *rel.parts[1:]))
        assert f"{installed}/__init__.py" in names, installed
    for checkpoint in (ROOT / "policies" / "checkpoints").iterdir():
        for file in checkpoint.iterdir():
            assert f"geoaac_gym/policies/checkpoints/{checkpoint.name}/{file.name}" in names
    for file in (ROOT / "envs" / "experts_data").iterdir():
        assert f"geoaac_gym/envs/experts_data/{file.name}" in names
    for rule in (ROOT / "geoaac_gym" / "selectors" / "learned_rules").iterdir():
        for file in rule.iterdir():
            assert f"geoaac_gym/selectors/learned_rules/{rule.name}/{file.name}" in names
