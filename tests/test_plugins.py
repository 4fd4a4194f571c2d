"""Your own selector: ``package.module:Class[opts]`` and the ``geoaac_gym.selectors`` entry points,
through make_selector, geoaac_gym.make, evaluate, SweepSpec, the process backend and the CLI."""

from __future__ import annotations

import importlib.metadata
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from tiny_policies import random_policy, saved_random_policy

import geoaac_gym
from geoaac_gym import ChunkPrediction, cli
from geoaac_gym.harness.evaluation import evaluate
from geoaac_gym.harness.sweep import SweepSpec, run_sweep
from geoaac_gym.selectors import ENTRY_POINT_GROUP, make_selector

ROOT = Path(__file__).resolve().parents[1]
TASK = "metaworld/reach-v3"
MODULE = "geoaac_test_plugin"  # written to a temporary folder: a real, importable module

PLUGIN = '''
from geoaac_gym import Decision
from geoaac_gym.selectors import HorizonSelector


class Halfway(HorizonSelector):
    """Execute round(fraction * H) actions."""

    name = "halfway"

    def __init__(self, fraction: float = 0.5, k_min: int = 1):
        if not 0 < fraction <= 1:
            raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
        self.fraction, self.k_min = fraction, k_min

    def _select(self, pred, layout, step):
        horizon = max(self.k_min, round(self.fraction * pred.horizon))
        return Decision(min(horizon, pred.horizon), {"fraction": self.fraction})


class Abstract(HorizonSelector):
    name = "abstract"


class NotASelector:
    pass
'''

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """The module ``geoaac_test_plugin`` on ``sys.path`` (spawned workers inherit it)."""
    folder = tmp_path / "plugins"
    folder.mkdir()
    (folder / f"{MODULE}.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.delitem(sys.modules, MODULE, raising=False)
    yield importlib.import_module(MODULE)
    sys.modules.pop(MODULE, None)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


def fake_entry_points(monkeypatch: pytest.MonkeyPatch, **points: str) -> None:
    """Installed plugins ``name = "module:Class"`` as importlib.metadata would list them."""
    listed = [importlib.metadata.EntryPoint(n, v, ENTRY_POINT_GROUP) for n, v in points.items()]

    def entry_points(**kwargs):
        assert kwargs == {"group": ENTRY_POINT_GROUP}
        return importlib.metadata.EntryPoints(listed)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)


def test_module_class_names_a_selector_with_options(plugin):
    selector = make_selector(f"{MODULE}:Halfway[fraction=0.25]")
    assert type(selector) is plugin.Halfway and selector.fraction == 0.25
    assert selector.label == "halfway[fraction=0.25]" == plugin.Halfway(fraction=0.25).label
    assert make_selector(f"{MODULE}:Halfway").label == "halfway" == plugin.Halfway().label
    assert make_selector(f" {MODULE}:Halfway [k_min=2]").label == "halfway[k_min=2]"
    assert make_selector(f"{MODULE}:Halfway", fraction=0.75).label == "halfway[fraction=0.75]"
    pred = ChunkPrediction(np.zeros((16, 4)))
    assert selector.select(pred).horizon == 4
    env = geoaac_gym.make("Reacher-v5", selector=f"{MODULE}:Halfway[fraction=0.25]", chunk_size=8)
    assert env.selector.label == "halfway[fraction=0.25]"
    env.reset(seed=0)
    assert env.step({"actions": np.zeros((8, 2))})[4]["horizon"] == 2


@pytest.mark.parametrize(
    ("name", "message"),
    [
        (
            "no_such_plugin_module:Halfway",
            r"cannot import module 'no_such_plugin_module' \(No module named "
            r"'no_such_plugin_module'\)\. A selector given as 'package\.module:Class' must be "
            r"importable by that name, in this process and in every worker of the process/Ray "
            r"backends: install the package that holds it, or put its folder on PYTHONPATH",
        ),
        (f"{MODULE}:Nope", f"module '{MODULE}' has no 'Nope'"),
        (f"{MODULE}:NotASelector", "is not a HorizonSelector subclass"),
        (f"{MODULE}:Abstract", "does not implement _select"),
        (
            f"{MODULE}:Halfway[speed=2]",
            r"unknown option\(s\) \['speed'\]; .* \['fraction', 'k_min'\]",
        ),
        (f"{MODULE}:Halfway[fraction=2]", r"fraction must be in \(0, 1\], got 2"),
        (":Halfway", "a selector class is named 'package.module:Class'"),
    ],
)
def test_module_class_errors_say_what_to_do(plugin, name, message):
    with pytest.raises(ValueError, match=message) as err:
        make_selector(name)
    assert repr(name) in str(err.value)


def test_a_module_in_the_working_directory_gets_a_pythonpath_hint(tmp_path, monkeypatch):
    (tmp_path / "my_rules_not_on_path.py").write_text(PLUGIN)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    with pytest.raises(ValueError, match=r"is in the current directory, .* PYTHONPATH=\."):
        make_selector("my_rules_not_on_path:Halfway")


def test_entry_points_name_installed_selectors(plugin, monkeypatch):
    fake_entry_points(
        monkeypatch, halfway=f"{MODULE}:Halfway", geoaac=f"{MODULE}:Halfway", broken="gone:X"
    )
    selector = make_selector("halfway[fraction=0.25]")
    assert type(selector) is plugin.Halfway and selector.label == "halfway[fraction=0.25]"
    assert type(make_selector("HalfWay")) is plugin.Halfway  # names are case-insensitive
    assert make_selector("geoaac").label == "geoaac"  # built-in names come first
    with pytest.raises(
        ValueError, match=r"'geoaac_gym\.selectors' \(broken, geoaac, halfway\)"
    ) as err:
        make_selector("halfwya")
    assert "Did you mean 'halfway'?" in str(err.value)
    assert "'package.module:Class'" in str(err.value)
    with pytest.raises(ValueError, match="cannot import module 'gone'") as err:
        make_selector("broken")
    assert "(the 'geoaac_gym.selectors' entry point 'broken' = 'gone:X')" in str(err.value)


def test_unknown_names_list_plugins_or_say_none_are_installed(monkeypatch):
    fake_entry_points(monkeypatch)
    with pytest.raises(ValueError, match=r"entry-point group 'geoaac_gym\.selectors' \(none"):
        make_selector("no-such-rule")


def test_evaluate_and_sweep_spec_take_module_class_names(plugin, checkpoint):
    policy = random_policy(TASK)
    name = f"{MODULE}:Halfway[fraction=0.25]"
    by_name = evaluate(policy, TASK, name, episodes=2, seed=3, max_episode_steps=24, num_envs=2)
    assert by_name.selector == "halfway[fraction=0.25]"
    assert all(set(r.horizons) == {4} for r in by_name.records)  # H = 16
    instance = evaluate(
        policy, TASK, plugin.Halfway(fraction=0.25), episodes=2, seed=3, max_episode_steps=24
    )
    assert instance.selector == by_name.selector
    assert [r.to_dict()["success"] for r in instance.records] == [
        r.to_dict()["success"] for r in by_name.records
    ]
    spec = SweepSpec(str(checkpoint), [TASK], ["fixed-8", name, f"{MODULE}:Halfway"], episodes=1)
    assert spec.methods == ("fixed-8", "halfway[fraction=0.25]", "halfway")
    with pytest.raises(ValueError, match="selectors: selector 'nope_module:X': cannot import"):
        SweepSpec(str(checkpoint), [TASK], ["nope_module:X"], episodes=1)


def test_process_pool_workers_import_the_module(plugin, checkpoint, tmp_path):
    spec = SweepSpec(
        str(checkpoint), [TASK], [f"{MODULE}:Halfway[fraction=0.5]"], episodes=1,
        max_episode_steps=16,
    )  # fmt: skip
    episodes = run_sweep(spec, tmp_path / "run", backend="process", workers=1)
    assert [(e["method"], e["horizons"]) for e in episodes] == [("halfway[fraction=0.5]", [8, 8])]


def test_cli_eval_runs_a_module_class_selector_and_resumes(plugin, checkpoint, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["eval", "--policy", str(checkpoint), "--task", TASK, "--episodes", "1", "--quiet"]
    argv += ["--num-envs", "1", "--selector", f"{MODULE}:Halfway[fraction=0.25]", "--out", str(out)]
    assert cli.main(argv) == 0
    assert "halfway[fraction=0.25]" in capsys.readouterr().out
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert [r["method"] for r in records] == ["halfway[fraction=0.25]"]
    assert set(records[0]["horizons"]) == {4}  # H = 16
    spec = json.loads((out / "run.json").read_text())["spec"]
    assert spec["selectors"] == [f"{MODULE}:Halfway[fraction=0.25]"]  # as given, for resume
    assert cli.main(argv) == 0  # resumes: nothing left to run
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 1


def test_cli_names_a_module_that_cannot_be_imported(checkpoint, tmp_path, capsys):
    argv = ["eval", "--policy", str(checkpoint), "--task", TASK, "--episodes", "1", "--quiet"]
    argv += ["--selector", "no_such_plugin_module:Halfway", "--out", str(tmp_path / "run")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "cannot import module 'no_such_plugin_module'" in err and "Traceback" not in err


def test_guide_selector_example_runs(tmp_path, monkeypatch, capsys):
    """The user guide's ``my_rules.py`` example, saved and run as the guide says."""
    guide = (ROOT / "docs" / "guide.md").read_text()
    section = guide.split("## Writing a horizon selector", 1)[1].split("\n## ", 1)[0]
    module, usage = re.findall(r"```python\n(.*?)```", section, flags=re.S)[:2]
    assert module.startswith("# my_rules.py")
    (tmp_path / "my_rules.py").write_text(module)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "my_rules", raising=False)
    try:
        exec(compile(usage, "docs/guide.md", "exec"), {})
    finally:
        sys.modules.pop("my_rules", None)
    assert capsys.readouterr().out.split() == ["10", "confident[ratio=1.5]", "confident[ratio=1.5]"]
