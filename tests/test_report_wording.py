"""The report's words fit any sweep: the Holm families are named for what they hold (no study
jargon), and the section of baseline tests names only the baselines that ran."""

from __future__ import annotations

import json
from pathlib import Path

from geoaac_gym.harness.report import write_report

TASKS = ("metaworld/push-v3", "metaworld/reach-v3")


def _episodes(methods: dict[str, list[int]]) -> list[dict]:
    """Ten paired episodes per task and method: ``methods`` maps a method to its horizons,
    and episode i succeeds for the k-th method where i + k is not a multiple of 3."""
    return [
        {"task": task, "method": m, "episode": i, "seed": 1000 + i, "success": (i + k) % 3 != 0,
         "horizons": h, "inferences": len(h), "length": sum(h)}
        for task in TASKS for k, (m, h) in enumerate(methods.items()) for i in range(10)
    ]  # fmt: skip  # one record's fields together


def _report(tmp_path: Path, methods: dict[str, list[int]]) -> str:
    run = tmp_path / "run"
    run.mkdir(parents=True)
    lines = "".join(json.dumps(e) + "\n" for e in _episodes(methods))
    (run / "episodes.jsonl").write_text(lines, encoding="utf-8")
    return write_report(run, reference="geoaac")["report"].read_text(encoding="utf-8")


def test_the_holm_families_are_named_for_what_they_hold(tmp_path) -> None:
    text = _report(
        tmp_path,
        {"fixed-4": [4, 4], "fixed-8": [8], "geoaac": [4, 8], "ms": [2, 6],
         "learned[path=mt10]": [6, 10], "learned[path=mt10-nogeometry]": [12, 16]},
    )  # fmt: skip  # the methods and their horizons
    assert "second round" not in text and "learned 5 tests" not in text
    assert (
        "**p (Holm)**: Holm–Bonferroni adjusted within each family of tests: the 2 tests of "
        "every other method, and the 7 tests of the learned rules, the learned rules a family "
        "of their own so that adding one leaves every other adjusted p-value as it is"
    ) in text


def test_the_baseline_section_names_only_the_baselines_that_ran(tmp_path) -> None:
    text = _report(tmp_path, {"fixed-4": [4, 4], "fixed-16": [16], "geoaac": [4, 8]})
    assert "\n## Adaptive methods against the best fixed horizon\n" in text
    assert "fixed-8" not in text and "own control" not in text
    assert "(ours)" not in text and "(control)" not in text and "(privileged)" not in text
    assert "Holm–Bonferroni adjusted over the 1 test(s) of this table (one family)" in text
    full = _report(
        tmp_path / "full",
        {"fixed-8": [8], "fixed-16": [16], "geoaac": [4, 8], "shuffled[of=geoaac]": [8, 4],
         "geoaac-scaled[alpha=15.0]": [6, 8]},
    )  # fmt: skip  # the methods and their horizons
    assert (
        "\n## Adaptive methods against the best fixed horizon, fixed-8 and their own control\n"
        in full
    )
    assert "**own control**: `shuffled[of=<method>]`" in full
    assert (
        "(ours): this project's variants, not the paper's rules; (control): a null control." in full
    )
