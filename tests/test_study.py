"""``geoaac_gym.harness.study`` and the study of ``experiments/study/``: regimes, packing,
resume/extend, the summary, the CLI and the runner.

The study's configuration is not installed: it is imported by path, as ``geoaac-gym study
--config`` imports it (:func:`~geoaac_gym.harness.study.import_config`)."""

from __future__ import annotations

import contextlib
import dataclasses
import gzip
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from tiny_policies import saved_random_policy

from geoaac_gym.cli import main
from geoaac_gym.harness import rundir, study
from geoaac_gym.harness.evaluation import TIMING_FIELDS
from geoaac_gym.harness.rundir import spec_extends
from geoaac_gym.harness.study import (
    Regime,
    import_config,
    pack_episodes,
    run_regime,
    unpack_episodes,
)
from geoaac_gym.harness.study_tuning import median_chunk_motion, tuned_configurations
from geoaac_gym.selectors import method_spec

TASK = "metaworld/reach-v3"
ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "experiments" / "study" / "config.py"
config = import_config(CONFIG)
REGIMES, STUDY_METHODS = config.REGIMES, config.STUDY_METHODS
RESULTS = ROOT / "results" / "study"
assert config.RESULTS == RESULTS  # resolved from the configuration's place, not the cwd


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return saved_random_policy(tmp_path_factory.mktemp("policy") / "ckpt", TASK)


def tiny(checkpoint: Path, selectors=("fixed-4", "geoaac"), name="tiny") -> Regime:
    return Regime(
        name,
        str(checkpoint),
        TASK,
        "a test regime",
        selectors=tuple(selectors),
        episodes=3,
        seed=21,
        num_envs=2,
        reference="geoaac",
        kind="evaluation",
    )


def tiny_config(tmp_path: Path, regime: Regime) -> Path:
    """A configuration file of the one regime ``regime``, with the study's summary template
    and its results in ``tmp_path / "results"``; its module name is the test's own."""
    path = tmp_path / f"study_{tmp_path.name}.py"
    path.write_text(
        "from experiments.study.summary import PREVIEW_UNTIL, render_summary\n"
        "from geoaac_gym.harness.study import Regime, Study\n\n"
        f"REGIME = Regime(**{dataclasses.asdict(regime)!r})\n"
        f"STUDY = Study({{REGIME.name: REGIME}}, {str(tmp_path / 'results')!r}, "
        "render_summary, PREVIEW_UNTIL)\n"
    )
    return path


def configurations(selectors, family: str) -> list[str]:
    """The selectors that configure ``family``'s selector with options."""
    specs = [method_spec(s) for s in selectors]
    return [s.label for s in specs if s.base == family and s.options]


def test_every_committed_regime_matches_its_definition():
    """A committed run.json must be the regime's spec (or a subset of it, to be extended)."""
    found = 0
    for name, regime in REGIMES.items():
        path = RESULTS / name / "run.json"
        if path.exists():
            saved = json.loads(path.read_text())["spec"]
            wanted = regime.spec().to_dict()
            assert saved == wanted or spec_extends(saved, wanted), name
            found += 1
    assert found >= 4  # hold-4, async-4, multimodal, multimodal-hold-4 at least


def test_regimes_share_methods_seeds_and_tuning_budget():
    evaluation = [r for r in REGIMES.values() if r.kind == "evaluation"]
    assert len(evaluation) == 9
    assert all(r.seed == 1000 and r.episodes == 50 for r in evaluation)
    assert all(r.selectors[: len(STUDY_METHODS)] == STUDY_METHODS for r in evaluation)
    for r in REGIMES.values():
        if r.kind != "evaluation":  # apart from the demonstrations and the evaluation
            assert r.seed >= 5000, r.name
    tuning = REGIMES["tuning-hold-4"]
    budget = {m: len(configurations(tuning.selectors, m)) for m in ("geoaac", "ms", "sa")}
    assert budget == {"geoaac": 8, "ms": 8, "sa": 8}
    second = REGIMES["tuning-async-4"]
    budget = {m: len(configurations(second.selectors, m)) for m in config.TUNED_FAMILIES}
    assert budget == {"geoaac": 6, "ms": 6, "sa": 6, "phase-reference": 6}
    for regime in (tuning, second):
        labels = regime.spec().methods
        assert regime.reference in labels and len(set(labels)) == len(labels)
    # every grid holds its method's default configuration
    from geoaac_gym.selectors import make_selector

    for family in ("geoaac", "ms", "sa"):
        grid = [make_selector(s) for s in configurations(second.selectors, family)]
        assert any(not s.label_options for s in grid), family
    assert REGIMES["fetch"].spec().tasks[0] == "robotics/FetchReach-v4"


def test_pack_is_canonical_and_byte_stable_and_unpack_keeps_a_newer_file(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text(
        json.dumps({"spec": {"tasks": ["b", "a"], "selectors": ["geoaac", "fixed-4"]}})
    )
    records = [
        {"task": t, "method": m, "episode": i, "success": True}
        for t in ("a", "b")
        for m in ("fixed-4", "geoaac")
        for i in (1, 0)
    ]
    plain = run_dir / rundir.EPISODES_FILE
    plain.write_text("".join(json.dumps(r) + "\n" for r in records) + '{"torn')
    packed = pack_episodes(run_dir)
    assert not plain.exists()
    lines = [json.loads(x) for x in gzip.decompress(packed.read_bytes()).splitlines()]
    assert [(e["task"], e["method"], e["episode"]) for e in lines][:4] == [
        ("b", "geoaac", 0),
        ("b", "geoaac", 1),
        ("b", "fixed-4", 0),
        ("b", "fixed-4", 1),
    ]
    first = packed.read_bytes()
    unpack_episodes(run_dir)
    assert plain.exists()
    pack_episodes(run_dir)
    assert packed.read_bytes() == first  # no timestamp, same order: same bytes
    assert first[4:8] == b"\0\0\0\0"  # the gzip header's MTIME
    unpack_episodes(run_dir)
    plain.write_text(plain.read_text() + json.dumps({**records[0], "episode": 7}) + "\n")
    unpack_episodes(run_dir)  # the plain file is the newer: kept
    assert len(plain.read_text().splitlines()) == len(records) + 1
    assert pack_episodes(tmp_path / "nothing-here") is None


@contextlib.contextmanager
def interrupted_after_one_unit(monkeypatch):
    """A ``KeyboardInterrupt`` when the sweep starts its second work unit, as a kill would."""
    from geoaac_gym.harness import backends

    real, calls = backends.run_unit, []

    def interrupted(policy, spec, unit, **kwargs):
        calls.append(unit)
        if len(calls) > 1:
            raise KeyboardInterrupt
        return real(policy, spec, unit, **kwargs)

    monkeypatch.setattr(backends, "run_unit", interrupted)
    try:
        yield
    finally:
        monkeypatch.setattr(backends, "run_unit", real)


def test_run_regime_resumes_extends_and_reports(tmp_path, checkpoint, monkeypatch):
    results = tmp_path / "results"
    one = run_regime(tiny(checkpoint, selectors=("fixed-4",)), results, command=["one"])
    assert (one["episodes"], one["ran"]) == (3, 3)
    run_dir = results / "tiny"
    assert (run_dir / "episodes.jsonl.gz").exists() and not (run_dir / "episodes.jsonl").exists()
    # An interruption after the first new episode: it is kept, packed, and the rerun finishes.
    with pytest.raises(KeyboardInterrupt), interrupted_after_one_unit(monkeypatch):
        run_regime(tiny(checkpoint), results, command=["two"])
    packed = gzip.decompress((run_dir / "episodes.jsonl.gz").read_bytes()).splitlines()
    assert 3 < len(packed) < 6  # the fixed-4 episodes and the first geoaac unit
    done = run_regime(tiny(checkpoint), results, command=["three"])
    assert done["episodes"] == 6 and done["ran"] == 6 - len(packed)
    assert done["report"].read_text().count("geoaac") > 2
    run = json.loads((run_dir / "run.json").read_text())
    assert run["commands"] == [["one"], ["two"], ["three"]]
    timings = [json.loads(x) for x in (results / "timings.jsonl").read_text().splitlines()]
    assert [t["episodes_run"] for t in timings] == [3, len(packed) - 3, 6 - len(packed)]
    again = run_regime(tiny(checkpoint), results)
    assert again["ran"] == 0
    assert len((results / "timings.jsonl").read_text().splitlines()) == 3  # nothing ran: no line


def packed_by_key(run_dir: Path) -> dict:
    """The packed episodes of ``run_dir`` by key (a key twice is an error)."""
    episodes = rundir.read_episodes(run_dir / rundir.PACKED_FILE, duplicates="error")
    return {rundir.episode_key(e): e for e in episodes}


def test_rerun_drops_a_method_once_resumes_and_logs(tmp_path, checkpoint, monkeypatch):
    results = tmp_path / "results"
    regime = tiny(checkpoint, selectors=("fixed-4", "geoaac", "geoaac[k_min=2]"))
    first = run_regime(regime, results)
    run_dir = results / "tiny"
    before = packed_by_key(run_dir)
    with pytest.raises(ValueError, match="--rerun ms: regime tiny has no method 'ms'"):
        run_regime(regime, results, rerun=["ms"])
    # interrupted after the first rerun unit: kept; the same command resumes, never drops twice
    with pytest.raises(KeyboardInterrupt), interrupted_after_one_unit(monkeypatch):
        run_regime(regime, results, rerun=["geoaac"])  # both configurations of geoaac
    marker = json.loads((run_dir / rundir.RERUN_FILE).read_text())
    assert marker["methods"] == ["geoaac", "geoaac[k_min=2]"] and marker["dropped"] == 6
    kept = rundir.read_episodes(run_dir / rundir.PACKED_FILE, duplicates="error")
    assert len(kept) == 3 + 2  # fixed-4 and the first unit (num_envs = 2) of the rerun
    done = run_regime(regime, results, rerun=["geoaac"])
    assert done["ran"] == 4 and done["episodes"] == first["episodes"] == 9
    assert not (run_dir / rundir.RERUN_FILE).exists()
    log = [json.loads(x) for x in (run_dir / rundir.RERUNS_FILE).read_text().splitlines()]
    assert [(x["methods"], x["dropped"]) for x in log] == [(["geoaac", "geoaac[k_min=2]"], 6)]
    after = packed_by_key(run_dir)
    strip = lambda e: {k: v for k, v in e.items() if k not in TIMING_FIELDS}  # noqa: E731
    assert {k: strip(e) for k, e in after.items()} == {k: strip(e) for k, e in before.items()}


def _snapshot(root: Path) -> dict[str, tuple[bytes, int]]:
    """Every file under ``root``: its bytes and modification time (ns)."""
    return {
        p.relative_to(root).as_posix(): (p.read_bytes(), p.stat().st_mtime_ns)
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_a_complete_regime_is_left_byte_identical(tmp_path, checkpoint, capsys):
    """Rerunning a complete regime runs nothing and rewrites nothing (``run.json`` keeps the
    commit and commands that produced the episodes)."""
    results = tmp_path / "results"
    regime = tiny(checkpoint, selectors=STUDY_METHODS[:1] + ("geoaac",), name="clean")
    args = ["study", "--config", str(tiny_config(tmp_path, regime)), "clean", "--quiet"]
    assert main(args) == 0
    assert "clean: 6 episodes (6 run now" in capsys.readouterr().out
    before = _snapshot(results)
    assert {"clean/run.json", "clean/episodes.jsonl.gz", "clean/report/report.md"} <= set(before)
    assert {"summary.md", "summary.json", "timings.jsonl"} <= set(before)

    assert main(args) == 0
    out = capsys.readouterr().out
    assert "clean: complete: 6 episodes, nothing to run" in out and "summary ->" in out
    assert _snapshot(results) == before  # same files, same bytes, not rewritten
    again = run_regime(regime, results, command=["another", "command"])
    assert (again["episodes"], again["ran"], again["complete"]) == (6, 0, True)
    assert _snapshot(results) == before

    # A missing report is written (and only it); a missing episode is run as before.
    (results / "clean" / "report" / "report.md").unlink()
    assert run_regime(regime, results)["complete"]
    now = _snapshot(results)
    assert now["clean/run.json"] == before["clean/run.json"]
    assert now["clean/episodes.jsonl.gz"] == before["clean/episodes.jsonl.gz"]
    assert (results / "clean" / "report" / "report.md").exists()
    bigger = dataclasses.replace(regime, episodes=4)
    assert study.complete_episodes(results / "clean", bigger.spec()) is None
    with pytest.raises(ValueError, match="other settings"):  # the sweep says what is wrong
        run_regime(bigger, results)


def test_the_committed_regime_is_left_byte_identical(tmp_path):
    """``geoaac-gym study scale-fetch`` on the committed results (copied): nothing runs, no
    byte or modification time changes."""
    name = "scale-fetch"
    if not (RESULTS / name / rundir.PACKED_FILE).exists():
        pytest.skip(f"the {name} regime is not committed")
    shutil.copytree(RESULTS / name, tmp_path / name)
    before = _snapshot(tmp_path)
    result = run_regime(REGIMES[name], tmp_path, command=["geoaac-gym", "study", name])
    after = _snapshot(tmp_path)
    assert sorted(after) == sorted(before)
    assert [path for path in before if after[path] != before[path]] == []
    assert result["ran"] == 0 and result["complete"]
    assert result["episodes"] == REGIMES[name].spec().total_episodes


def test_summary_and_cli(tmp_path, checkpoint, capsys):
    results = tmp_path / "elsewhere"
    regime = tiny(checkpoint, selectors=STUDY_METHODS[:2] + ("geoaac",), name="clean")
    path = tiny_config(tmp_path, regime)
    assert (
        main(["study", "--config", str(path), "clean", "--results", str(results), "--quiet"]) == 0
    )
    out = capsys.readouterr().out
    assert "clean: 9 episodes (9 run now" in out and "summary ->" in out
    assert "## Mean success" in out and "GeoAAC against" not in out  # the preview
    assert not (tmp_path / "results").exists()  # --results, not the configuration's
    summary = json.loads((results / "summary.json").read_text())
    assert [r["regime"] for r in summary] == ["clean"]
    assert set(summary[0]["methods"]) == {"fixed-1", "fixed-2", "geoaac"}
    # the pooled paired test of the reference against each method, as the report computes it
    from geoaac_gym.harness.report import POOLED, load_episodes, paired_comparisons

    pooled = {
        r["method"]: r
        for r in paired_comparisons(load_episodes(results / "clean"), "geoaac")
        if r["task"] == POOLED
    }
    assert set(pooled) == {"fixed-1", "fixed-2"}
    for method, row in pooled.items():
        mine = summary[0]["methods"][method]
        assert (mine["wins"], mine["losses"], mine["p_value"]) == (
            row["wins"],
            row["losses"],
            row["p_value"],
        )
    assert summary[0]["methods"]["geoaac"]["wins"] is None
    text = (results / "summary.md").read_text()
    assert "| `clean` |" in text and "GeoAAC against each method" in text
    assert main(["study", "--config", str(path), "--summary", "--results", str(results)]) == 0


def test_cli_errors_and_list(tmp_path, capsys):
    assert main(["study"]) == 2
    assert "the following arguments are required: --config" in capsys.readouterr().err
    assert main(["study", "--config", str(tmp_path / "nope.py"), "--list"]) == 2
    assert f"--config {tmp_path / 'nope.py'}: no such file" in capsys.readouterr().err
    (tmp_path / "empty_study.py").write_text("STUDY = 3\n")
    assert main(["study", "--config", str(tmp_path / "empty_study.py"), "--list"]) == 2
    err = capsys.readouterr().err
    assert (
        "empty_study.py defines no STUDY (a geoaac_gym.harness.study.Study); its STUDY is of type int"
        in err
    )
    assert main(["study", "--config", str(CONFIG)]) == 2
    assert "name a REGIME" in capsys.readouterr().err
    assert main(["study", "--config", str(CONFIG), "clean", "nope"]) == 2
    assert "REGIME nope: unknown regime" in capsys.readouterr().err
    assert main(["study", "--config", str(CONFIG), "--list"]) == 0
    out = capsys.readouterr().out
    assert "'geoaac[k_min=2,alpha=1.5]'" in out and "--suite metaworld-mt10@shift-0.3" in out
    assert f"--out {RESULTS / 'clean'}" in out


def test_a_config_is_imported_once_under_its_module_name(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for folder in ("a", "b"):
        (tmp_path / folder / f"clash_{tmp_path.name}.py").write_text("STUDY = None\n")
    assert import_config(tmp_path / "a" / f"clash_{tmp_path.name}.py").STUDY is None
    with pytest.raises(ValueError, match="imports as the module 'clash_.*', which is .*a/clash"):
        import_config(tmp_path / "b" / f"clash_{tmp_path.name}.py")
    with pytest.raises(ValueError, match="not a Python file"):
        import_config(ROOT / "README.md")
    assert import_config(CONFIG) is sys.modules["experiments.study.config"]


def test_the_runner_is_the_command_with_the_study_config_from_anywhere(tmp_path):
    """``python experiments/study/run.py --list`` from another directory: the study's regimes,
    their results at the repository's ``results/study``."""
    done = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "study" / "run.py"), "--list"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    )
    assert done.stdout.startswith("clean: MT10, no perturbation\n")
    assert f"--out {RESULTS / 'scale-fetch'}" in done.stdout


@pytest.mark.slow
@pytest.mark.parametrize("name", ["hold-4", "clean", "multimodal-hold-4", "tuning-hold-4"])
def test_committed_episodes_reproduce(name):
    """Rerun a few committed episodes of a regime: the records must come out the same."""
    from geoaac_gym.harness.evaluation import evaluate
    from geoaac_gym.harness.report import load_episodes
    from geoaac_gym.policies import load

    run_dir = RESULTS / name
    if not (run_dir / rundir.PACKED_FILE).exists():
        pytest.skip(f"{name} is not committed yet")
    regime = REGIMES[name]
    episodes = load_episodes(run_dir)
    policy = load(regime.policy)
    methods = regime.spec().methods
    chosen = {}
    for e in episodes:  # per adaptive method, its first episode in the file
        if not method_spec(e["method"]).kind.is_fixed and e["method"] in methods:
            chosen.setdefault(e["method"], e)
    for method, saved in list(chosen.items())[:4]:
        selector = regime.selectors[methods.index(method)]
        again = evaluate(
            policy, saved["task"], selector, episode_ids=[saved["episode"]], seed=regime.seed
        ).records[0]
        fresh = {k: v for k, v in again.to_dict().items() if k not in TIMING_FIELDS}
        # The committed runs were measured on an AMD EPYC; torch's CPU kernels differ in the
        # last bits between CPUs (on an Intel Xeon the returns differ by up to 2.5e-6
        # relative, with every horizon, length and success the same), so the return is
        # compared to 1e-5, the diagnostics (4 decimals, drifting late in long episodes) to
        # 1e-3, and everything discrete (horizons, lengths, success, phases) exactly.
        returned, diagnostics = fresh.pop("episode_return"), fresh.pop("diagnostics")
        assert fresh == {k: saved[k] for k in fresh}, (name, method)
        assert returned == pytest.approx(saved["episode_return"], rel=1e-5), (name, method)
        assert diagnostics.keys() == saved["diagnostics"].keys()
        for key, values in diagnostics.items():
            np.testing.assert_allclose(values, saved["diagnostics"][key], rtol=1e-3, atol=1e-3)


def _episode(method, episode, success, inferences=10, motion=()):
    return {
        "task": TASK,
        "method": method,
        "episode": episode,
        "seed": episode,
        "success": success,
        "episode_return": 0.0,
        "length": 100,
        "inferences": inferences,
        "horizons": [8],
        "seconds": 0.1,
        "diagnostics": {"motion": list(motion)} if motion else {},
    }


def test_tuned_configurations_take_the_best_then_the_cheaper_then_the_first(tmp_path):
    rows = []
    # geoaac: [k_min=8] and [k_min=2] both 2/2, [k_min=2] cheaper -> it; [k_min=4] 1/2
    for i in range(2):
        rows += [_episode("geoaac[k_min=4]", i, i == 0), _episode("geoaac[k_min=8]", i, True, 9)]
        rows += [_episode("geoaac[k_min=2]", i, True, 7)]
        # ms: a full tie -> the first in report order (by option value); sa: one configuration
        rows += [_episode(f"ms[move_threshold={m}]", i, True) for m in (2.0, 1.0)]
        rows += [_episode("sa[attention_step=1]", i, False)]
        rows += [_episode("phase-reference[far=8,near=4]", i, True)]
    path = tmp_path / "episodes.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert tuned_configurations(path, config.TUNED_FAMILIES) == {
        "geoaac": "geoaac[k_min=2]",
        "ms": "ms[move_threshold=1.0]",
        "sa": "sa[attention_step=1]",
        "phase-reference": "phase-reference[far=8,near=4]",
    }
    with pytest.raises(ValueError, match="holds no configuration of sa"):
        path.write_text(
            "".join(json.dumps(r) + "\n" for r in rows if method_spec(r["method"]).family != "sa")
        )
        tuned_configurations(path, config.TUNED_FAMILIES)


def test_median_chunk_motion_is_the_median_motion_of_the_methods_decisions(tmp_path):
    rows = [
        _episode("geoaac", 0, True, motion=(1.0, 20.0)),
        _episode("geoaac", 1, True, motion=(4.04,)),
    ]
    rows += [_episode("fixed-8", 0, True)]
    path = tmp_path / "episodes.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert median_chunk_motion(path, "geoaac") == 4.0  # median of 1, 4.04, 20, rounded
    with pytest.raises(ValueError, match="no decision of 'fixed-8' with its motion M"):
        median_chunk_motion(path, "fixed-8")


def test_the_motion_scales_are_the_committed_tuning_seeds_medians():
    for policy, (regime, method) in config.MOTION_SCALE_SOURCES.items():
        if not (RESULTS / regime / rundir.PACKED_FILE).exists():
            pytest.skip(f"{regime} is not committed")
        assert median_chunk_motion(RESULTS / regime, method) == config.MOTION_SCALES[policy]
        assert REGIMES[regime].seed >= 5000  # tuning seeds, never the evaluation's


def test_the_tuned_configurations_are_the_committed_tuning_runs_choice():
    if not (RESULTS / "tuning-async-4" / rundir.PACKED_FILE).exists():
        pytest.skip("tuning-async-4 is not committed")
    assert tuned_configurations(RESULTS / "tuning-async-4", config.TUNED_FAMILIES) == config.TUNED
    for regime in REGIMES.values():  # a tuned default is not run again under another label
        if regime.kind == "evaluation":
            assert "ms[move_threshold=3.0]" not in regime.selectors
            assert config.TUNED["phase-reference"] in regime.selectors


def test_every_evaluation_regime_runs_the_learned_rule_its_control_and_its_ablation():
    from geoaac_gym.selectors import make_selector

    rule, ablation = config.LEARNED
    for regime in REGIMES.values():
        if regime.kind == "evaluation":
            assert regime.selectors[-3:] == (rule, f"shuffled[of={rule}]", ablation)
    assert make_selector(rule).label == rule and make_selector(ablation).label == ablation
    assert make_selector(f"shuffled[of={rule},horizons=4:1]").label == f"shuffled[of={rule}]"


def test_the_summary_is_rebuilt_byte_for_byte_from_the_committed_episodes(tmp_path):
    """``--summary`` on the committed episodes (each regime linked, read only) writes the
    committed ``summary.md`` and ``summary.json`` byte for byte."""
    if not (RESULTS / "hold-4" / rundir.PACKED_FILE).exists():
        pytest.skip("the study's episodes are not committed")
    for name in REGIMES:
        if (RESULTS / name).is_dir():
            (tmp_path / name).symlink_to(RESULTS / name, target_is_directory=True)
    study.write_summary(config.STUDY, tmp_path)
    for name in ("summary.md", "summary.json"):
        assert (tmp_path / name).read_bytes() == (RESULTS / name).read_bytes(), name
