"""The run report: table numbers, paired McNemar tests, CSVs, plots and the CLI.

The synthetic run: 2 tasks × 3 methods × 10 paired episodes, successes chosen so every
number below is worked out by hand.

* ``metaworld/push-v3``: geoaac 0–7 succeed (8/10), ms 0–7 (8/10, a tie), fixed-8 0–4 (5/10).
* ``metaworld/reach-v3@shift-0.3``: geoaac 0–5 (6/10), ms 0 (1/10), fixed-8 2–9 (8/10).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from geoaac_gym.cli import report as report_cli
from geoaac_gym.harness import report
from geoaac_gym.harness.report import (
    POOLED,
    format_table,
    load_episodes,
    mcnemar_exact,
    method_order,
    method_summaries,
    paired_comparisons,
    pareto_positions,
    primitive_horizons,
    success_table,
    write_report,
)

PUSH = "metaworld/push-v3"
REACH = "metaworld/reach-v3@shift-0.3"
SUCCEEDED = {
    (PUSH, "geoaac"): set(range(8)),
    (PUSH, "ms"): set(range(8)),
    (PUSH, "fixed-8"): set(range(5)),
    (REACH, "geoaac"): set(range(6)),
    (REACH, "ms"): {0},
    (REACH, "fixed-8"): set(range(2, 10)),
}
HORIZONS = {"geoaac": [4, 8, 2], "ms": [2, 2, 6, 6], "fixed-8": [8, 8, 8, 8, 8]}


def _record(task: str, method: str, i: int, success: bool | None = None) -> dict:
    horizons = HORIZONS[method]
    return {
        "task": task,
        "method": method,
        "episode": i,
        "seed": 1000 + i,
        "success": i in SUCCEEDED[(task, method)] if success is None else success,
        "episode_return": 1.5 * i,
        "length": sum(horizons),
        "inferences": len(horizons),
        "horizons": horizons,
        "seconds": 0.25,
        "selector_config": {"unknown": "keys are kept"},
    }


def _episodes() -> list[dict]:
    # methods interleaved in an order that is not the report's, to test the ordering
    return [
        _record(task, method, i)
        for task in (PUSH, REACH)
        for method in ("geoaac", "fixed-8", "ms")
        for i in range(10)
    ]


def _write(path: Path, records: list[dict], tail: str = "") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(json.dumps(r) + "\n" for r in records) + tail, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("run")
    _write(root / "episodes.jsonl", _episodes())
    (root / "run.json").write_text(
        json.dumps({"command": ["geoaac-gym", "evaluate", "--seed", "1000"], "commit": "abc123"})
    )
    return root


@pytest.fixture(scope="module")
def written(run_dir: Path) -> dict[str, Path]:
    return write_report(run_dir)


# ----------------------------------------------------------------------------- McNemar


@pytest.mark.parametrize(
    ("b", "c", "p"),
    [
        (0, 5, 0.0625),  # 2 * (1/2)^5
        (5, 0, 0.0625),
        (1, 9, 0.021484375),  # 2 * (1 + 10) / 1024
        (3, 3, 1.0),  # 2 * 42/64 > 1
        (0, 0, 1.0),
        (2, 4, 0.6875),  # 2 * (1 + 6 + 15) / 64
        (3, 0, 0.25),
        (5, 4, 1.0),  # 2 * 256/512
        (0, 60, 2.0**-59),  # exact even where 1 - cdf would round
        (2, 10, 0.0385742187500),  # 2 * (1 + 12 + 66) / 4096
    ],
)
def test_mcnemar_exact_known_values(b: int, c: int, p: float) -> None:
    assert mcnemar_exact(b, c) == p


def test_mcnemar_matches_scipy_binomtest() -> None:
    from scipy.stats import binomtest

    for b, c in [(7, 19), (40, 52), (0, 13), (11, 11)]:
        expected = binomtest(min(b, c), b + c, 0.5).pvalue
        assert mcnemar_exact(b, c) == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(("b", "c"), [(-1, 3), (1.5, 2), (True, 2)])
def test_mcnemar_rejects_non_counts(b, c) -> None:
    with pytest.raises(ValueError, match="non-negative integer"):
        mcnemar_exact(b, c)


# ----------------------------------------------------------------------------- loading


def test_load_dedups_keeping_last_and_skips_truncated_last_line(tmp_path: Path) -> None:
    records = _episodes()
    stale = _record(PUSH, "ms", 9, success=True)  # ms fails episode 9; the rerun says so
    path = _write(
        tmp_path / "episodes.jsonl",
        [stale, *records[:5], records[0]],
        tail='{"task": "metaworld/push-v3", "meth',
    )
    with pytest.warns(UserWarning, match=r"skipped 1 unreadable line.*line\(s\) 8"):
        episodes = load_episodes(path)
    assert len(episodes) == 6
    # records after the stale one do not re-add it; the appended copy replaces it in place
    assert [(e["method"], e["episode"]) for e in episodes][:2] == [("ms", 9), ("geoaac", 0)]
    _write(tmp_path / "episodes.jsonl", [stale, *records], tail='{"task": "metaworld/pu')
    with pytest.warns(UserWarning):
        episodes = load_episodes(tmp_path)  # the directory works as well as the file
    assert len(episodes) == 60
    ms9 = [e for e in episodes if (e["task"], e["method"], e["episode"]) == (PUSH, "ms", 9)]
    assert len(ms9) == 1 and ms9[0]["success"] is False
    assert episodes[0]["selector_config"] == {"unknown": "keys are kept"}


def test_load_skips_an_interleaved_fragment_mid_file(tmp_path: Path) -> None:
    # a resumed run appends to a file whose last line the killed run left unfinished
    lines = [json.dumps(_record(PUSH, "ms", 0)), '{"task": "x", "met' + json.dumps({"a": 1})]
    lines.append(json.dumps(_record(PUSH, "ms", 1)))
    (tmp_path / "episodes.jsonl").write_text("\n".join(lines) + "\n\n")
    with pytest.warns(UserWarning, match="line\\(s\\) 2"):
        assert [e["episode"] for e in load_episodes(tmp_path)] == [0, 1]


def test_load_errors(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no episodes file"):
        load_episodes(tmp_path)
    (tmp_path / "episodes.jsonl").write_text("\n")
    with pytest.raises(ValueError, match="no episode records"):
        load_episodes(tmp_path)
    (tmp_path / "episodes.jsonl").write_text('{"task": "a", "method": "m", "episode": 0}\n')
    with pytest.raises(ValueError, match=r":1: episode record lacks success"):
        load_episodes(tmp_path)


# ----------------------------------------------------------------------------- tables


def test_method_order() -> None:
    assert method_order(["x", "geoaac", "sa", "fixed-16", "b", "ms", "fixed-2", "fixed-8"]) == [
        "fixed-2",
        "fixed-8",
        "fixed-16",
        "ms",
        "sa",
        "geoaac",
        "b",
        "x",
    ]


def test_success_table_numbers() -> None:
    table = success_table(_episodes())
    assert table["tasks"] == [PUSH, REACH]
    assert table["methods"] == ["fixed-8", "ms", "geoaac"]
    got = {
        (t, m): (c["successes"], c["n"], c["rate"])
        for t, row in table["cells"].items()
        for m, c in row.items()
    }
    assert got == {
        (PUSH, "fixed-8"): (5, 10, 0.5),
        (PUSH, "ms"): (8, 10, 0.8),
        (PUSH, "geoaac"): (8, 10, 0.8),
        (REACH, "fixed-8"): (8, 10, 0.8),
        (REACH, "ms"): (1, 10, 0.1),
        (REACH, "geoaac"): (6, 10, 0.6),
    }
    lo, hi = table["cells"][PUSH]["ms"]["ci95"]
    assert (lo, hi) == pytest.approx((0.4901625, 0.9433178), abs=1e-6)  # Wilson 8/10
    overall = table["overall"]
    assert {m: (c["successes"], c["n"]) for m, c in overall.items()} == {
        "fixed-8": (13, 20),
        "ms": (9, 20),
        "geoaac": (14, 20),
    }
    assert overall["fixed-8"]["mean_rate"] == pytest.approx(0.65)
    assert overall["ms"]["mean_rate"] == pytest.approx(0.45)
    assert overall["geoaac"]["mean_rate"] == pytest.approx(0.70)
    assert overall["geoaac"]["rate"] == pytest.approx(0.70)


def test_overall_mean_weighs_tasks_equally() -> None:
    # 1/1 on one task and 0/9 on another: mean of rates 0.5, pooled 1/10
    eps = [{"task": "a", "method": "m", "episode": 0, "success": True}] + [
        {"task": "b", "method": "m", "episode": i, "success": False} for i in range(9)
    ]
    overall = success_table(eps)["overall"]["m"]
    assert (overall["mean_rate"], overall["rate"], overall["tasks"]) == (0.5, 0.1, 2)


def test_format_table() -> None:
    lines = format_table(success_table(_episodes())).splitlines()
    assert lines[0].split() == ["task", "fixed-8", "ms", "geoaac"]
    assert lines[1].split() == [PUSH, "50.0", "(5/10)", "80.0", "(8/10)", "80.0", "(8/10)"]
    assert lines[3].split() == ["overall", "65.0", "(13/20)", "45.0", "(9/20)", "70.0", "(14/20)"]


def test_method_summaries() -> None:
    s = method_summaries(_episodes())
    assert list(s) == ["fixed-8", "ms", "geoaac"]
    assert s["geoaac"]["mean_inferences"] == 3.0
    assert s["geoaac"]["mean_horizon"] == pytest.approx(14 / 3)
    assert s["geoaac"]["median_horizon"] == 4.0
    assert s["geoaac"]["mean_length"] == 14.0
    assert s["geoaac"]["horizon_histogram"] == [0, 20, 0, 20, 0, 0, 0, 20]
    assert s["ms"]["horizon_histogram"] == [0, 40, 0, 0, 0, 40, 0, 0]
    assert s["ms"]["median_horizon"] == 4.0  # between 2 and 6
    assert s["fixed-8"]["horizon_histogram"] == [0] * 7 + [100]
    assert [s[m]["adaptive"] for m in s] == [False, True, True]
    assert (s["ms"]["successes"], s["ms"]["episodes"]) == (9, 20)
    # MS draws 20 chunks per decision: 4 inferences are 80 policy samples per episode
    assert [s[m]["samples_per_decision"] for m in s] == [1, 20, 1]
    assert [s[m]["mean_samples"] for m in s] == [5.0, 80.0, 3.0]
    assert [s[m]["mean_policy_seconds"] for m in s] == [None, None, None]
    assert [s[m]["policy_seconds_episodes"] for m in s] == [0, 0, 0]


def test_policy_seconds_per_episode_where_recorded() -> None:
    """The mean over the records that carry ``policy_seconds`` (older records lack it); the
    report marks a mean of only some episodes with † and an unrecorded one with —."""
    from geoaac_gym.harness.report.markdown import markdown_report

    eps = _episodes()
    for e in eps:
        if e["method"] == "geoaac" and e["task"] == PUSH:
            e["policy_seconds"] = 0.1 * (e["episode"] + 1)  # 0.1 .. 1.0, mean 0.55
        if e["method"] == "fixed-8":
            e["policy_seconds"] = 2.0 if e["task"] == PUSH else 1.0
    s = method_summaries(eps)
    assert s["geoaac"]["mean_policy_seconds"] == pytest.approx(0.55)
    assert s["geoaac"]["policy_seconds_episodes"] == 10
    assert (s["fixed-8"]["mean_policy_seconds"], s["fixed-8"]["policy_seconds_episodes"]) == (
        1.5,
        20,
    )
    assert s["ms"]["mean_policy_seconds"] is None
    md = markdown_report(
        Path("e.jsonl"), Path("run"), eps, success_table(eps), None, None, s, {}, Path(".")
    )
    assert "| fixed-8 | 65.0 [43.3, 81.9] | 5.00 | 1 | 5.00 | 1.500 | 40.0 | 8.00 | 8 |" in md
    assert "| geoaac | 70.0 [48.1, 85.5] | 3.00 | 1 | 3.00 | 0.550 † | 14.0 | 4.67 | 4 |" in md
    assert "| ms | 45.0 [25.8, 65.8] | 4.00 | 20 | 80.00 | — | 16.0 | 4.00 | 4 |" in md


def test_samples_per_decision_of_labels() -> None:
    from geoaac_gym.harness.report.tables import samples_per_decision

    assert samples_per_decision("ms") == 20
    assert samples_per_decision("ms[num_samples=8]") == 8
    assert samples_per_decision("fixed-4") == samples_per_decision("geoaac[k_min=6]") == 1
    # a label that does not build here counts one sample per decision
    assert samples_per_decision("no-such-rule[x=1]") == 1
    assert samples_per_decision("no_such_package.rules:Rule") == 1


# ----------------------------------------------------------------------------- kinds


@pytest.mark.parametrize(
    ("method", "kind", "shown"),
    [
        ("fixed-8", "fixed", "fixed-8"),
        ("ms", "adaptive", "ms"),
        ("geoaac[alpha=8.0,k_min=6]", "adaptive", "geoaac[alpha=8.0,k_min=6]"),
        ("geoaac-uncorrected", "adaptive", "geoaac-uncorrected"),
        ("geoaac-latency", "ours", "geoaac-latency (ours)"),
        ("geoaac-scaled[alpha=15.0]", "ours", "geoaac-scaled[alpha=15.0] (ours)"),
        ("shuffled[of=geoaac-latency]", "control", "shuffled[of=geoaac-latency] (control)"),
        ("phase-reference[far=12,near=4]", "privileged", "phase-reference[far=12,near=4] (privileged)"),
        ("mypkg.rules:Halfway[fraction=0.25]", "adaptive", "mypkg.rules:Halfway[fraction=0.25]"),
    ],
)  # fmt: skip
def test_method_kinds(method: str, kind: str, shown: str) -> None:
    from geoaac_gym.harness.report import display_name, is_adaptive, method_kind

    assert method_kind(method) == kind
    assert display_name(method) == shown
    assert is_adaptive(method) == (kind in ("adaptive", "ours"))


def test_control_of_reads_the_of_option_brackets_and_all() -> None:
    from geoaac_gym.harness.report import control_of

    assert control_of("shuffled[of=ms]") == "ms"
    assert control_of("shuffled[of=geoaac[alpha=8.0,k_min=6]]") == "geoaac[alpha=8.0,k_min=6]"
    # a name with the horizon counts: the counts are not part of the control's identity
    assert (
        control_of("shuffled[horizons=4:3/12:1,of=sa[attention_step=1]]") == "sa[attention_step=1]"
    )
    assert control_of("ms") is None
    assert control_of("geoaac[of=ms]") is None  # not a control: an option GeoAAC does not take


def test_records_without_method_fields_get_their_labels_and_records_with_them_keep_theirs(
    tmp_path: Path,
) -> None:
    """Old records get the fields from their label; a record's own fields are what the report
    reads (a user's rule not installed here, recorded as a learned rule of ours with its
    control, is marked, ordered, costed and tested as such)."""
    from geoaac_gym.harness.report import baseline_comparisons, display_name, method_specs
    from geoaac_gym.selectors import MethodKind, MethodSpec
    from geoaac_gym.selectors.methods import RECORD_FIELDS

    old = load_episodes(_write(tmp_path / "old.jsonl", _episodes()))
    assert all(key in e for e in old for key in RECORD_FIELDS)
    assert {e["method"]: e["samples_per_decision"] for e in old} == {
        "geoaac": 0, "ms": 20, "fixed-8": 0,
    }  # fmt: skip
    rule = MethodSpec(label="mypkg.rules:Mine[k=2]", base="mypkg.rules:Mine",
                      options=(("k", 2),), kind=MethodKind.LEARNED, samples_per_decision=3)  # fmt: skip
    control = MethodSpec(label="zz-null", base="zz-null", kind=MethodKind.CONTROL,
                         control_of=rule.label)  # fmt: skip
    eps = _baseline_episodes()
    eps += [dict(e, method=spec.label, **spec.record_fields())
            for spec in (rule, control) for e in eps if e["method"] == "geoaac"]  # fmt: skip
    eps = load_episodes(_write(tmp_path / "new.jsonl", eps))
    specs = method_specs(eps)
    assert specs[rule.label] == rule and specs["ms"].samples_per_decision == 20
    assert display_name(specs[rule.label]) == "mypkg.rules:Mine[k=2] (ours)"
    assert display_name("mypkg.rules:Mine[k=2]") == "mypkg.rules:Mine[k=2]"  # the label alone
    assert method_summaries(eps)[rule.label]["samples_per_decision"] == 3
    rows = [r for r in baseline_comparisons(eps)["rows"] if r["method"] == rule.label]
    assert {r["family"] for r in rows} == {"learned"}
    assert [r["roles"] for r in rows if r["baseline"] == "zz-null"] == [["own control"]]


# ----------------------------------------------------------------------------- paired tests


def _rows_by_key(rows: list[dict]) -> dict[tuple[str, str], tuple]:
    fields = ("pairs", "wins", "losses", "both_success", "both_fail", "p_value")
    return {(r["method"], r["task"]): tuple(r[f] for f in fields) for r in rows}


def test_paired_comparisons_hand_counts() -> None:
    rows = paired_comparisons(_episodes())
    assert [(r["method"], r["task"]) for r in rows] == [
        ("fixed-8", PUSH),
        ("fixed-8", REACH),
        ("fixed-8", POOLED),
        ("ms", PUSH),
        ("ms", REACH),
        ("ms", POOLED),
    ]
    assert all(r["reference"] == "geoaac" for r in rows)
    assert _rows_by_key(rows) == {
        # pairs, wins, losses, both success, both fail, p
        ("fixed-8", PUSH): (10, 3, 0, 5, 2, 0.25),
        ("fixed-8", REACH): (10, 2, 4, 4, 0, 0.6875),
        ("fixed-8", POOLED): (20, 5, 4, 9, 2, 1.0),
        ("ms", PUSH): (10, 0, 0, 8, 2, 1.0),
        ("ms", REACH): (10, 5, 0, 1, 4, 0.0625),
        ("ms", POOLED): (20, 5, 0, 9, 6, 0.0625),
    }
    pooled = rows[2]
    assert (pooled["reference_rate"], pooled["method_rate"]) == (0.7, 0.65)


def test_paired_comparisons_other_reference_and_unpaired_episodes() -> None:
    # only episodes both ran are paired: drop ms episodes 0-4 of reach
    eps = [
        e
        for e in _episodes()
        if not (e["method"] == "ms" and e["task"] == REACH and e["episode"] < 5)
    ]
    rows = _rows_by_key(paired_comparisons(eps, reference="ms"))
    # ms (nothing left succeeds on reach 5-9) vs geoaac (episode 5 succeeds): one loss
    assert rows[("geoaac", REACH)] == (5, 0, 1, 0, 4, 1.0)
    assert rows[("fixed-8", REACH)] == (5, 0, 5, 0, 0, 0.0625)
    assert rows[("fixed-8", POOLED)][:3] == (15, 3, 5)


def test_paired_comparisons_skip_pairs_with_different_seeds() -> None:
    eps = _episodes()
    for e in eps:
        if e["method"] == "fixed-8" and e["task"] == PUSH and e["episode"] == 7:
            e["seed"] = 5  # not the same initial state as geoaac's episode 7
    with pytest.warns(UserWarning, match="1 episode pair"):
        rows = _rows_by_key(paired_comparisons(eps))
    assert rows[("fixed-8", PUSH)] == (9, 2, 0, 5, 2, 0.5)


def test_missing_reference_names_the_methods() -> None:
    with pytest.raises(
        ValueError, match=r"'sa' is not in the run; methods present: fixed-8, ms, geoaac"
    ):
        paired_comparisons(_episodes(), reference="sa")
    eps = [e for e in _episodes() if e["method"] == "geoaac"]
    assert _rows_by_key(paired_comparisons(eps)) == {}


# ----------------------------------------------------------------------------- baselines

#: One task, 10 paired episodes: which episodes each method succeeds in and its inferences
#: per episode. fixed-4 and fixed-16 tie on success (8/10); fixed-16 is cheaper: the best
#: fixed horizon. geoaac has its shuffled control, ms has none.
BASELINE_RUN = {
    "fixed-4": (set(range(8)), 20),
    "fixed-8": (set(range(6)), 10),
    "fixed-16": (set(range(2, 10)), 5),
    "ms": (set(range(8)), 9),
    "geoaac": (set(range(10)), 9),
    "shuffled[of=geoaac]": ({0}, 9),
    "phase-reference[near=4]": (set(range(10)) - {5}, 9),
}


def _baseline_episodes(run: dict = BASELINE_RUN, task: str = PUSH) -> list[dict]:
    return [
        {"task": task, "method": m, "episode": i, "seed": 7 + i, "success": i in won,
         "inferences": n, "horizons": [4] * n}
        for m, (won, n) in run.items()
        for i in range(10)
    ]  # fmt: skip


def _summary_of(successes: int, episodes: int, inferences: float) -> dict:
    return {"successes": successes, "episodes": episodes, "mean_inferences": inferences}


def test_best_fixed_prefers_success_then_fewer_inferences_then_the_longer_horizon() -> None:
    from geoaac_gym.harness.report import best_fixed

    s = method_summaries(_baseline_episodes())
    assert best_fixed(s) == "fixed-16"  # 8/10 like fixed-4, at 5 inferences instead of 20
    assert (
        best_fixed({"fixed-4": _summary_of(9, 10, 20.0), "fixed-8": _summary_of(8, 10, 10.0)})
        == "fixed-4"
    )
    # the exact rate decides, not the count: 9/10 > 17/20 although 17 > 9
    assert (
        best_fixed({"fixed-4": _summary_of(9, 10, 20.0), "fixed-8": _summary_of(17, 20, 1.0)})
        == "fixed-4"
    )
    # a full tie (latency clamps fixed-1, -2, -4 alike): the longest of them
    tie = {f"fixed-{h}": _summary_of(46, 50, 23.47) for h in (1, 2, 4)}
    assert best_fixed(tie) == "fixed-4"
    assert best_fixed({"geoaac": _summary_of(10, 10, 3.0)}) is None
    assert best_fixed({"fixed-8": _summary_of(0, 0, 0.0)}) is None  # no episodes: no rate


def test_baseline_comparisons_by_hand() -> None:
    """Rows by hand. geoaac (all 10) vs fixed-16 (2-9): 2 wins, p = 2/4; vs fixed-8 (0-5):
    4 wins, p = 2/16; vs its control (only 0): 9 wins, p = 2/512. ms (0-7) vs fixed-16:
    2 wins, 2 losses, p = 1; vs fixed-8: 2 wins, p = 0.5. phase-reference (all but 5) vs
    fixed-16: 2 wins, 1 loss, p = 1. Holm over the six: 2/512 * 6 = 0.0234375,
    0.125 * 5 = 0.625, the rest 1."""
    from geoaac_gym.harness.report import baseline_comparisons

    out = baseline_comparisons(_baseline_episodes())
    assert out["best_fixed"] == "fixed-16"
    got = [
        (r["method"], r["kind"], r["baseline"], r["roles"], r["pairs"], r["wins"], r["losses"],
         r["p_value"], r["p_holm"])
        for r in out["rows"]
    ]  # fmt: skip
    assert got == [
        ("ms", "adaptive", "fixed-16", ["best fixed"], 10, 2, 2, 1.0, 1.0),
        ("ms", "adaptive", "fixed-8", ["fixed-8"], 10, 2, 0, 0.5, 1.0),
        ("geoaac", "adaptive", "fixed-16", ["best fixed"], 10, 2, 0, 0.5, 1.0),
        ("geoaac", "adaptive", "fixed-8", ["fixed-8"], 10, 4, 0, 0.125, 0.625),
        ("geoaac", "adaptive", "shuffled[of=geoaac]", ["own control"], 10, 9, 0, 2 / 512, 6 * 2 / 512),
        ("phase-reference[near=4]", "privileged", "fixed-16", ["best fixed"], 10, 2, 1, 1.0, 1.0),
    ]  # fmt: skip
    control = out["rows"][4]
    assert (control["method_rate"], control["baseline_rate"]) == (1.0, 0.1)


def test_baseline_comparisons_when_fixed_8_is_best_and_for_our_variants() -> None:
    """fixed-8 the best: one test, not two (the Holm family does not count it twice); our
    variant is tested with its own control; a control of a method not run pairs with none."""
    from geoaac_gym.harness.report import baseline_comparisons

    run = {
        "fixed-4": (set(range(5)), 20),
        "fixed-8": (set(range(6)), 10),
        "geoaac-latency": (set(range(9)), 9),
        "shuffled[of=geoaac-latency]": (set(range(3)), 9),
        "shuffled[of=sa]": (set(range(3)), 9),
    }
    out = baseline_comparisons(_baseline_episodes(run) + _baseline_episodes(run, REACH))
    assert out["best_fixed"] == "fixed-8"
    # pooled over both tasks: 2 x (3 wins) against fixed-8 (p = 2/64), 2 x 6 against the control
    got = [(r["method"], r["kind"], r["baseline"], r["roles"], r["pairs"], r["wins"], r["losses"],
            r["p_value"], r["p_holm"]) for r in out["rows"]]  # fmt: skip
    assert got == [
        ("geoaac-latency", "ours", "fixed-8", ["best fixed", "fixed-8"], 20, 6, 0, 2 / 64, 2 / 64),
        ("geoaac-latency", "ours", "shuffled[of=geoaac-latency]", ["own control"], 20, 12, 0,
         2 / 4096, 2 * 2 / 4096),
    ]  # fmt: skip


def test_learned_rules_are_a_holm_family_of_their_own_with_the_hand_made_rules_as_baselines():
    """Adding learned rules leaves the second round's adjusted p-values as they were; a
    learned rule is tested against the best fixed horizon, fixed-8, GeoAAC, MS, its own
    control, and the later rule (the ablation) against the earlier one."""
    from geoaac_gym.harness.report import baseline_comparisons

    before = baseline_comparisons(_baseline_episodes())["rows"]
    run = {
        "learned[path=a]": (set(range(10)), 3),  # all 10
        "shuffled[of=learned[path=a]]": (set(range(4)), 3),  # 0-3
        "learned[path=b]": (set(range(2)), 3),  # 0-1: the ablation
    }
    out = baseline_comparisons(_baseline_episodes() + _baseline_episodes(run))
    main = [r for r in out["rows"] if r["family"] == "second round"]
    assert [{k: r[k] for k in ("method", "baseline", "p_holm")} for r in main] == [
        {k: r[k] for k in ("method", "baseline", "p_holm")} for r in before
    ]
    learned = {(r["method"], r["baseline"]): r for r in out["rows"] if r["family"] == "learned"}
    # best fixed fixed-16 wins 2-9, fixed-8 0-5, geoaac all 10, ms 0-7 (_baseline_episodes)
    assert sorted(learned) == sorted(
        [(m, b) for m in ("learned[path=a]", "learned[path=b]")
         for b in ("fixed-16", "fixed-8", "geoaac", "ms")]
        + [("learned[path=a]", "shuffled[of=learned[path=a]]"),
           ("learned[path=b]", "learned[path=a]")]
    )  # fmt: skip
    rule_vs_control = learned[("learned[path=a]", "shuffled[of=learned[path=a]]")]
    assert (rule_vs_control["wins"], rule_vs_control["losses"]) == (6, 0)
    ablation = learned[("learned[path=b]", "learned[path=a]")]
    assert (ablation["wins"], ablation["losses"], ablation["roles"]) == (0, 8, ["learned[path=a]"])
    assert ablation["p_value"] == 2 / 256
    # Holm over the learned family's 10 tests alone: the smallest raw p (2/256, the ablation
    # against the rule, and fixed-16's 2/256 against the ablation) times 10
    assert ablation["p_holm"] == pytest.approx(10 * 2 / 256)


def test_baseline_comparisons_pair_only_common_episodes_and_skip_empty_tests() -> None:
    from geoaac_gym.harness.report import baseline_comparisons

    eps = [e for e in _baseline_episodes() if not (e["method"] == "geoaac" and e["episode"] < 4)]
    # a method that shares no episode with the others: its tests have no p and stay out
    eps += [dict(e, method="sa", episode=e["episode"] + 100) for e in eps if e["method"] == "ms"]
    rows = {(r["method"], r["baseline"]): r for r in baseline_comparisons(eps)["rows"]}
    # geoaac's episodes 4-9 only: against fixed-8 (0-5) 4 wins; against its control none
    assert (rows[("geoaac", "fixed-8")]["pairs"], rows[("geoaac", "fixed-8")]["wins"]) == (6, 4)
    assert rows[("geoaac", "shuffled[of=geoaac]")]["losses"] == 0
    empty = rows[("sa", "fixed-16")]
    assert empty["pairs"] == 0 and math.isnan(empty["p_value"]) and empty["p_holm"] is not None
    assert math.isnan(empty["p_holm"]) and math.isnan(empty["method_rate"])
    # the family: the 6 tests with pairs (sa's two are left out of m)
    assert rows[("geoaac", "fixed-8")]["p_holm"] == pytest.approx(
        5 * rows[("geoaac", "fixed-8")]["p_value"]
    )


def test_report_section_against_the_best_fixed_horizon() -> None:
    from geoaac_gym.harness.report.markdown import markdown_report

    eps = _baseline_episodes() + _baseline_episodes(
        {"geoaac-scaled[alpha=15.0]": (set(range(7)), 9)}
    )
    s = method_summaries(eps)
    md = markdown_report(
        Path("e.jsonl"), Path("run"), eps, success_table(eps), None, None, s, {}, Path(".")
    )
    lines = md.splitlines()
    assert (
        "Best fixed horizon of this run: **fixed-16** (80.0 % pooled success, 5.00 inferences per episode)"
        in md
    )
    header = "| method | against | pairs | success % (method) | success % (against) | wins / losses | p | p (Holm) |"
    assert header in lines
    assert "| geoaac | best fixed: fixed-16 | 10 | 100.0 | 80.0 | 2 / 0 | 0.5 | 1 |" in lines
    assert "| geoaac | fixed-8 | 10 | 100.0 | 60.0 | 4 / 0 | 0.125 | 0.875 |" in lines
    assert (
        "| geoaac | own control: shuffled[of=geoaac] (control) | 10 | 100.0 | 10.0 | 9 / 0 | 0.00391 | 0.0312 |"
        in lines
    )
    assert (
        "| phase-reference[near=4] (privileged) | best fixed: fixed-16 | 10 | 90.0 | 80.0 | 2 / 1 | 1 | 1 |"
        in lines
    )
    assert (
        "| geoaac-scaled[alpha=15.0] (ours) | best fixed: fixed-16 | 10 | 70.0 | 80.0 | 2 / 3 | 1 | 1 |"
        in lines
    )
    assert "over the 8 test(s) of this table" in md
    # kinds marked in the other tables too
    assert (
        "| task | fixed-4 | fixed-8 | fixed-16 | ms | geoaac | geoaac-scaled[alpha=15.0] (ours) |"
        in md
    )
    assert "| shuffled[of=geoaac] (control) | 10.0 [" in md


def test_study_summary_tests_against_baselines_and_shows_the_cost(tmp_path) -> None:
    """``write_summary``: per regime and adaptive method the lines against the best fixed
    horizon (named), fixed-8 and its own control with raw and Holm p (numbers of
    test_baseline_comparisons_by_hand), the methods the episodes hold (in report order, kinds
    marked), policy samples (MS: 9 inferences x 20) and measured policy seconds per episode."""
    import dataclasses

    from geoaac_gym.harness.study import import_config, write_summary

    config = import_config(
        Path(__file__).resolve().parents[1] / "experiments" / "study" / "config.py"
    )
    evaluation = [dict(e) for e in _baseline_episodes()]
    for e in evaluation:
        if e["method"] == "ms":
            e["policy_seconds"] = 0.25
        if e["method"] == "geoaac" and e["episode"] < 5:
            e["policy_seconds"] = 0.5  # only half of its records carry it
    _write(tmp_path / "clean" / "episodes.jsonl", evaluation)
    tuning = _baseline_episodes(
        {"fixed-8": (set(range(6)), 10), "geoaac[alpha=8.0,k_min=6]": (set(range(9)), 9)}
    )
    _write(tmp_path / "tuning-hold-4" / "episodes.jsonl", tuning)
    regimes = {
        "clean": dataclasses.replace(config.REGIMES["clean"], episodes=10),
        "tuning-hold-4": dataclasses.replace(config.REGIMES["tuning-hold-4"], episodes=10),
    }
    study = dataclasses.replace(config.STUDY, regimes=regimes)
    text = write_summary(study, tmp_path).read_text()
    lines = text.splitlines()
    assert (
        "| regime | fixed-4 | fixed-8 | fixed-16 | ms | geoaac | phase-reference[near=4] (privileged) | shuffled[of=geoaac] (control) |"
        in lines
    )
    assert "| `clean` | 80.0 | 60.0 | 80.0 | 80.0 | 100.0 | 90.0 | 10.0 |" in lines
    assert (
        "| `clean` | ms | 80.0 | fixed-16: 2/2 (p=1, Holm 1) | 2/0 (p=0.5, Holm 1) | — |" in lines
    )
    assert (
        "| `clean` | geoaac | 100.0 | fixed-16: 2/0 (p=0.5, Holm 1) | 4/0 (p=0.12, Holm 0.62) | 9/0 (p=0.0039, Holm 0.023) |"
        in lines
    )
    assert (
        "| `clean` | phase-reference[near=4] (privileged) | 90.0 | fixed-16: 2/1 (p=1, Holm 1) | — | — |"
        in lines
    )
    assert "| `clean` | 20.0 | 10.0 | 5.0 | 180.0 | 9.0 | 9.0 | 9.0 |" in lines  # samples
    assert "| `clean` | — | — | — | 0.250 | 0.500† | — | — |" in lines  # policy seconds
    # the tuning regime: its own table, tested against its best (only) fixed horizon
    assert (
        "| method | success % | inferences / episode | samples / episode | policy s / episode | mean horizon | vs best fixed (fixed-8) |"
        in lines
    )
    assert (
        "| `geoaac[alpha=8.0,k_min=6]` | 90.0 | 9.0 | 9.0 | — | 4.00 | 3/0 (p=0.25, Holm 0.25) |"
        in lines
    )
    rows = json.loads(
        (tmp_path / "summary.json").read_text(),
        parse_constant=lambda c: pytest.fail(f"{c} in JSON"),
    )
    clean = rows[0]
    assert clean["best_fixed"] == "fixed-16"
    assert clean["methods"]["ms"]["samples_per_episode"] == 180.0
    assert clean["methods"]["shuffled[of=geoaac]"]["kind"] == "control"
    assert [t["p_holm"] for t in clean["baseline_tests"]] == pytest.approx(
        [1, 1, 1, 0.625, 6 * 2 / 512, 1]
    )


# ----------------------------------------------------------------------------- files


def test_report_paths(written: dict[str, Path], run_dir: Path) -> None:
    out = run_dir / "report"
    assert written == {
        "table": out / "table.csv",
        "comparisons": out / "comparisons.csv",
        "success": out / "success.png",
        "cost_benefit": out / "cost_benefit.png",
        "horizon_over_time": out / "horizon_over_time.png",
        "horizon_distribution": out / "horizon_distribution.png",
        "report": out / "report.md",
    }
    for path in written.values():
        assert path.is_file()


@pytest.mark.parametrize(
    "name", ["success", "cost_benefit", "horizon_over_time", "horizon_distribution"]
)
def test_plots_are_real_pngs(written: dict[str, Path], name: str) -> None:
    data = written[name].read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 1024


def test_table_csv(written: dict[str, Path]) -> None:
    with written["table"].open(newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["task", "fixed-8", "ms", "geoaac"]
    assert [r[0] for r in rows[1:]] == [PUSH, REACH, "overall"]
    values = [[float(v) for v in r[1:]] for r in rows[1:]]
    assert values == [
        [0.5, 0.8, 0.8],
        [0.8, 0.1, 0.6],
        [pytest.approx(0.65), pytest.approx(0.45), pytest.approx(0.7)],
    ]


def test_comparisons_csv(written: dict[str, Path]) -> None:
    with written["comparisons"].open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6
    by_key = {(r["method"], r["task"]): r for r in rows}
    row = by_key[("ms", REACH)]
    assert (row["reference"], row["pairs"], row["wins"], row["losses"]) == (
        "geoaac",
        "10",
        "5",
        "0",
    )
    assert (row["both_success"], row["both_fail"], float(row["p_value"])) == ("1", "4", 0.0625)
    assert float(by_key[("fixed-8", REACH)]["p_value"]) == 0.6875
    assert float(by_key[("fixed-8", POOLED)]["p_value"]) == 1.0


def test_report_markdown(written: dict[str, Path]) -> None:
    text = written["report"].read_text()
    lines = text.splitlines()
    # the run.json header, a command line joined
    assert "- **command**: `geoaac-gym evaluate --seed 1000`" in lines
    assert "- **commit**: `abc123`" in lines
    # Table III: best per row in bold, ties all bold
    assert "| task | fixed-8 | ms | geoaac |" in lines
    assert f"| `{PUSH}` | 50.0 (5/10) | **80.0** (8/10) | **80.0** (8/10) |" in lines
    assert f"| `{REACH}` | **80.0** (8/10) | 10.0 (1/10) | 60.0 (6/10) |" in lines
    assert "| **overall** | 65.0 (13/20) | 45.0 (9/20) | **70.0** (14/20) |" in lines
    assert text.count("**80.0**") == 3 and text.count("**70.0**") == 1
    # paired comparisons: pooled rows first, then per task
    assert "| fixed-8 | **pooled** | 20 | 5 | 4 | 9 | 2 | 1 |" in lines
    assert "| ms | **pooled** | 20 | 5 | 0 | 9 | 6 | 0.0625 |" in lines
    assert f"| fixed-8 | `{REACH}` | 10 | 2 | 4 | 4 | 0 | 0.688 |" in lines
    assert f"| ms | `{PUSH}` | 10 | 0 | 0 | 8 | 2 | 1 |" in lines
    # cost table: inferences, samples per decision (MS's 20), samples and policy seconds per
    # episode (not recorded in these records), env steps, horizons
    assert "| geoaac | 70.0 [48.1, 85.5] | 3.00 | 1 | 3.00 | — | 14.0 | 4.67 | 4 |" in lines
    assert "| fixed-8 | 65.0 [43.3, 81.9] | 5.00 | 1 | 5.00 | — | 40.0 | 8.00 | 8 |" in lines
    assert "| ms | 45.0 [25.8, 65.8] | 4.00 | 20 | 80.00 | — | 16.0 | 4.00 | 4 |" in lines
    # against the best fixed horizon (the only one, fixed-8: one test per method, not two).
    # ms vs fixed-8 pooled: push 3 wins (5-7), 0 losses; reach 1 win (0), 8 losses (2-9):
    # p = 2 (1 + 12 + 66 + 220 + 495) / 2^12 = 0.3877; Holm over 2 tests: 0.775 and 1.
    assert "Best fixed horizon of this run: **fixed-8** (65.0 % pooled success" in text
    assert "| ms | best fixed = fixed-8 | 20 | 45.0 | 65.0 | 4 / 8 | 0.388 | 0.775 |" in lines
    assert "| geoaac | best fixed = fixed-8 | 20 | 70.0 | 65.0 | 5 / 4 | 1 | 1 |" in lines
    assert "over the 2 test(s) of this table" in text
    for name in ("success", "cost_benefit", "horizon_over_time", "horizon_distribution"):
        assert f"![{name}]({name}.png)" in lines
    assert "**Note:**" not in text  # every method ran every episode


def test_report_notes_unequal_episodes_and_custom_out(tmp_path: Path) -> None:
    eps = [e for e in _episodes() if not (e["method"] == "ms" and e["episode"] == 9)]
    eps += [dict(_record(REACH, "geoaac", i), method="sa") for i in range(10)]  # reach only
    _write(tmp_path / "run" / "episodes.jsonl", eps)
    paths = write_report(tmp_path / "run" / "episodes.jsonl", tmp_path / "out", reference=None)
    assert "comparisons" not in paths and paths["report"].parent == tmp_path / "out"
    text = paths["report"].read_text()
    assert "**Note:** not every method ran the same episodes" in text
    assert "Paired comparisons" not in text
    assert f"| `{PUSH}` | 50.0 (5/10) | **88.9** (8/9) | – | 80.0 (8/10) |" in text
    # ms: (8/9 + 1/9) / 2; sa: the mean of one task, marked and not ranked
    assert "| **overall** | 65.0 (13/20) | 50.0 (9/18) | 60.0 (6/10) † | **70.0** (14/20) |" in text
    assert "† sa: the mean of fewer tasks than the others (not ranked)." in text


def test_horizon_episode_is_a_common_episode_of_median_length() -> None:
    eps = [e for e in _episodes() if not (e["method"] == "ms" and e["episode"] < 3)]
    for e in eps:  # lengths 10 * episode: common episodes 3..9 of both tasks, median 60
        e["length"] = 10 * e["episode"]
    task, i, records = report.horizon_episode(eps, ["ms", "geoaac"])
    assert (task, i, sorted(records)) == (PUSH, 6, ["geoaac", "ms"])
    assert report.horizon_episode(eps, ["ms", "nope"]) is None


def test_import_is_cheap() -> None:
    code = "import sys, geoaac_gym.harness.report; print(sorted({'matplotlib', 'scipy', 'torch'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ----------------------------------------------------------------------------- CLI


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="geoaac-gym")
    report_cli.add_report_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_writes_report(run_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert _cli(["report", str(run_dir), "--out", str(tmp_path / "r"), "--reference", "ms"]) == 0
    out = capsys.readouterr().out
    assert "overall" in out and f"wrote {tmp_path / 'r' / 'report.md'}" in out
    with (tmp_path / "r" / "comparisons.csv").open(newline="") as fh:
        assert {r["reference"] for r in csv.DictReader(fh)} == {"ms"}


@pytest.mark.parametrize(
    ("setup", "extra", "message"),
    [
        ("missing", [], "no such directory or file"),
        ("empty-dir", [], "no episodes file"),
        ("blank-file", [], "no episode records found"),
        (
            "ok",
            ["--reference", "sa"],
            "--reference sa: not a method of the run; methods present: fixed-8, ms, geoaac",
        ),
    ],
)
def test_cli_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture, setup: str, extra: list[str], message: str
) -> None:
    target = tmp_path / "run"
    if setup != "missing":
        target.mkdir()
    if setup == "blank-file":
        (target / "episodes.jsonl").write_text("\n")
    if setup == "ok":
        _write(target / "episodes.jsonl", _episodes())
    with pytest.raises(SystemExit) as exc:
        _cli(["report", str(target), *extra])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (target / "report").exists()


def test_cli_main_integration(
    run_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture
) -> None:
    from geoaac_gym import cli

    monkeypatch.setitem(cli.COMMANDS, "report", ("geoaac_gym.cli.report", "report of a run"))
    assert cli.main(["report", str(run_dir), "--out", str(tmp_path / "r")]) == 0
    assert cli.main(["report", str(tmp_path / "nope")]) == 2
    assert "no such directory" in capsys.readouterr().err
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the CLI prints load warnings instead of raising them
        _write(tmp_path / "t" / "episodes.jsonl", _episodes(), tail='{"ta')
        assert cli.main(["report", str(tmp_path / "t")]) == 0
    assert "warning: " in capsys.readouterr().out


def test_the_success_plot_survives_rates_of_exactly_one(tmp_path):
    """Rates of exactly 1 (and 0): the interval's end must not fall inside the rate."""
    from geoaac_gym.harness.stats import wilson_interval

    assert wilson_interval(320, 320)[1] == 1.0 and wilson_interval(0, 3)[0] == 0.0
    lines = [
        json.dumps(
            {"task": "t", "method": m, "episode": i, "seed": i, "success": True,
             "episode_return": 0.0, "length": 10, "inferences": 2, "horizons": [5, 5],
             "seconds": 0.1}
        )
        for m in ("fixed-4", "geoaac")
        for i in range(320)
    ]  # fmt: skip
    (tmp_path / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    paths = write_report(tmp_path)
    assert paths["success"].stat().st_size > 1000


def test_gzipped_episodes_load_like_plain_ones(tmp_path):
    import gzip

    line = json.dumps(
        {"task": "t", "method": "fixed-4", "episode": 0, "seed": 1, "success": True,
         "episode_return": 0.0, "length": 8, "inferences": 2, "horizons": [4, 4], "seconds": 0.1}
    )  # fmt: skip
    with gzip.open(tmp_path / "episodes.jsonl.gz", "wt") as fh:
        fh.write(line + "\n")
    assert load_episodes(tmp_path) == load_episodes(tmp_path / "episodes.jsonl.gz")
    assert load_episodes(tmp_path)[0]["horizons"] == [4, 4]


# ----------------------------------------------------------------------------- trade-off, primitives


def _summary(inferences: float, rate: float, adaptive: bool) -> dict:
    return {"mean_inferences": inferences, "rate": rate, "adaptive": adaptive}


def test_pareto_positions_by_hand() -> None:
    fixed = {
        "fixed-2": _summary(40.0, 0.95, False),
        "fixed-8": _summary(10.0, 0.90, False),
        "fixed-16": _summary(5.0, 0.70, False),
    }
    adaptive = {
        "above": _summary(9.0, 0.80, True),  # rival fixed-16 (cheaper than fixed-8): 0.7 < 0.8
        "on": _summary(12.0, 0.90, True),  # rival fixed-8, same rate
        "below": _summary(45.0, 0.92, True),  # fixed-2 is cheaper and better
        "cheapest": _summary(3.0, 0.10, True),  # no fixed horizon is as cheap
        "constant": _summary(10.0, 0.5, False),  # neither fixed nor adaptive: left out
    }
    got = pareto_positions({**fixed, **adaptive})
    assert {m: (p["position"], p["rival"]) for m, p in got.items()} == {
        "above": ("above", "fixed-16"),
        "on": ("on", "fixed-8"),
        "below": ("below", "fixed-2"),
        "cheapest": ("above", None),
    }
    assert got["below"]["rival_rate"] == 0.95 and got["below"]["rival_inferences"] == 40.0


def test_primitive_horizons_and_their_plot(tmp_path: Path) -> None:
    records = [
        {**_record(PUSH, "geoaac", 0), "horizons": [4, 12, 8, 6], "phases": ["align", "reach", "reach", "place"]},
        {**_record(PUSH, "geoaac", 1), "horizons": [10], "phases": ["reach"]},
        {**_record(PUSH, "geoaac", 2), "horizons": [3, 3], "phases": ["reach"]},  # mismatched: skipped
        {**_record(PUSH, "fixed-8", 0), "horizons": [8, 8], "phases": ["reach", "align"]},
        {**_record(PUSH, "ms", 0), "horizons": [5, 7]},  # no phases recorded
    ]  # fmt: skip
    stats = primitive_horizons(records)
    assert list(stats) == ["geoaac"] and list(stats["geoaac"]) == ["reach", "align", "place"]
    reach = stats["geoaac"]["reach"]
    assert reach["decisions"] == 3 and reach["share"] == 0.6
    assert reach["mean_horizon"] == 10.0 and reach["sem"] == pytest.approx(2 / 3**0.5)
    assert math.isnan(stats["geoaac"]["align"]["sem"])
    written = write_report(_write(tmp_path / "episodes.jsonl", records))
    assert written["horizon_by_primitive"].read_bytes()[:4] == b"\x89PNG"
    text = written["report"].read_text()
    assert "## Mean horizon per motion primitive" in text and "| geoaac | 10.00 (60%) |" in text
    assert "## Against the fixed-horizon trade-off" in text


def test_a_fixed_horizon_of_exactly_equal_cost_is_a_rival() -> None:
    got = pareto_positions(
        {
            "fixed-4": _summary(20.0, 0.90, False),
            "fixed-8": _summary(10.0, 0.80, False),
            "tie": _summary(10.0, 0.80, True),  # as cheap and as good as fixed-8: on it
            "worse": _summary(20.0, 0.85, True),  # fixed-4 costs exactly as much, does better
        }
    )
    assert {m: (p["position"], p["rival"]) for m, p in got.items()} == {
        "tie": ("on", "fixed-8"),
        "worse": ("below", "fixed-4"),
    }


# ----------------------------------------------------------------------------- terminal table


def test_format_table_adds_the_cost_of_each_method() -> None:
    eps = _episodes()
    lines = format_table(success_table(eps), method_summaries(eps)).splitlines()
    assert lines[3].split() == ["overall", "65.0", "(13/20)", "45.0", "(9/20)", "70.0", "(14/20)"]
    # HORIZONS: fixed-8 decides 5 times per episode, ms 4, geoaac 3
    assert lines[4].split() == ["inferences", "/", "episode", "5.00", "4.00", "3.00"]
    assert lines[5].split() == ["mean", "horizon", "8.00", "4.00", "4.67"]


def test_format_summary_is_the_report_table_in_report_order() -> None:
    """sweep/eval/compare print the report's cells (``rate % (k/n)``) in its method order,
    whatever order the spec names the methods in; ``-`` for what has not run yet."""
    from geoaac_gym.harness.report import format_summary
    from geoaac_gym.harness.report.markdown import markdown_report

    eps = [e for e in _episodes() if e["method"] != "ms"]
    text = format_summary(eps, [PUSH, REACH, "metaworld/door-open-v3"], ["geoaac", "ms", "fixed-8"])
    lines = text.splitlines()
    assert lines[0].split() == ["task", "fixed-8", "ms", "geoaac"]
    assert lines[1].split() == [PUSH, "50.0", "(5/10)", "-", "80.0", "(8/10)"]
    assert lines[3].split() == ["metaworld/door-open-v3", "-", "-", "-"]
    assert lines[4].split() == ["overall", "65.0", "(13/20)", "-", "70.0", "(14/20)"]
    assert lines[5].split()[-3:] == ["5.00", "-", "3.00"]
    # the very cells of report.md's success table
    table = success_table(eps)
    md = markdown_report(Path("e.jsonl"), Path("run"), eps, table, None, None, {}, {}, Path("."))
    assert "| `metaworld/push-v3` | 50.0 (5/10) | **80.0** (8/10) |" in md


# ----------------------------------------------------------------------------- figures

#: Pooled (successes of 500, inferences per episode) of the committed study's hold-4 and
#: async-4 regimes (results/study/*/report): six methods within 10-12 inferences and
#: 97-99 %, and (async-4) fixed horizons at the very same point.
STUDY_POINTS = {
    "hold-4": {
        "fixed-1": (358, 77.83), "fixed-2": (411, 43.51), "fixed-4": (456, 21.88),
        "fixed-8": (490, 10.53), "fixed-12": (485, 7.74), "fixed-16": (484, 5.94),
        "ms": (491, 10.23), "sa": (484, 9.91), "geoaac": (495, 10.74),
        "geoaac-nomotion": (495, 11.77), "geoaac-uncorrected": (494, 10.88),
    },
    "async-4": {
        "fixed-1": (460, 23.47), "fixed-2": (460, 23.47), "fixed-4": (460, 23.47),
        "fixed-8": (432, 17.76), "fixed-12": (382, 16.35), "fixed-16": (382, 16.35),
        "ms": (419, 18.00), "sa": (453, 15.97), "geoaac": (405, 22.50),
        "geoaac-nomotion": (405, 23.14), "geoaac-uncorrected": (402, 22.78),
    },
    "synthetic": {"fixed-8": (13, 4.5), "ms": (9, 4.0), "geoaac": (14, 3.0)},
    # an evaluation regime with controls, our variants, the reference and tuned rules (made
    # up, as crowded as the second round's regimes): more points than names fit
    "crowded": {
        "fixed-1": (460, 23.47), "fixed-2": (460, 23.47), "fixed-4": (460, 23.47),
        "fixed-8": (432, 17.76), "fixed-12": (382, 16.35), "fixed-16": (382, 16.35),
        "ms": (419, 18.00), "sa": (453, 15.97), "geoaac": (405, 22.50),
        "geoaac-nomotion": (405, 23.14), "geoaac-uncorrected": (402, 22.78),
        "geoaac-latency": (430, 20.1), "geoaac-scaled[alpha=15.0]": (410, 19.6),
        "shuffled[of=ms]": (425, 18.3), "shuffled[of=sa]": (433, 15.4),
        "shuffled[of=geoaac]": (401, 22.1), "shuffled[of=geoaac-latency]": (428, 20.4),
        "phase-reference[far=12,near=4]": (458, 16.8), "geoaac[alpha=8.0,k_min=6]": (420, 17.2),
        "ms[move_threshold=8.0]": (427, 15.1), "sa[attention_step=1]": (449, 16.2),
    },
}  # fmt: skip


def _study_summaries(name: str) -> dict[str, dict]:
    from geoaac_gym.harness.stats import wilson_interval

    n = 20 if name == "synthetic" else 500
    return {
        m: {"rate": k / n, "ci95": wilson_interval(k, n), "mean_inferences": x,
            "adaptive": not m.startswith("fixed-")}
        for m, (k, x) in sorted(STUDY_POINTS[name].items(), key=lambda item: method_order(STUDY_POINTS[name]).index(item[0]))
    }  # fmt: skip


def _drawn(fig, tmp_path: Path):
    """Save the figure as the report does (the layout it gets there) and return a renderer."""
    from geoaac_gym.harness.plotting import save_figure

    save_figure(fig, tmp_path / "figure.png")
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def _inside(inner, outer, slack: float = 0.5) -> bool:
    return (
        inner.x0 >= outer.x0 - slack and inner.x1 <= outer.x1 + slack
        and inner.y0 >= outer.y0 - slack and inner.y1 <= outer.y1 + slack
    )  # fmt: skip


def _percent_ticks(ax) -> list[str]:
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert labels, "no y tick labels"
    return labels


def _key(fig) -> dict[str, list[str]]:
    """The numbered figure's key: number -> methods (labels without their kind's mark)."""
    keys = [ax for ax in fig.axes if not ax.axison]
    if not keys:
        return {}
    (key,) = keys
    out = {}
    for text in key.get_legend().get_texts():
        number, names = text.get_text().split("  ", 1)
        out[number] = [_undisplay(n) for n in names.split(", ")]
    return out


def _panel_labels(ax, key: dict[str, list[str]]) -> list[tuple]:
    """Each label of a data panel and the methods it stands for: a number of the key, or
    names (with their kind's mark) joined by ", "."""
    if key:
        return [(text, key[text.get_text()]) for text in ax.texts]
    return [(text, [_undisplay(n) for n in text.get_text().split(", ")]) for text in ax.texts]


def _undisplay(name: str) -> str:
    return re.sub(r" \((ours|control|privileged)\)$", "", name)


@pytest.mark.parametrize("name", list(STUDY_POINTS))
def test_cost_benefit_labels_every_method_readably(name: str, tmp_path: Path) -> None:
    """Every method's point and label inside the axes, no two labels overlapping (boxes
    from the renderer), the zoom holding the whole interval of every point it shows, and
    success ticks in %. Up to NAMED_POINTS points the labels are names; a crowded figure
    numbers its points, and a key names each number once."""
    from geoaac_gym.harness.report.plots import (
        NAMED_POINTS,
        cost_benefit_figure,
        label_box,
        zoom_region,
    )

    summaries = _study_summaries(name)
    fig = cost_benefit_figure(summaries)
    renderer = _drawn(fig, tmp_path)
    key = _key(fig)
    points = {(s["mean_inferences"], s["rate"], s["ci95"]) for s in summaries.values()}
    assert bool(key) == (len(points) > NAMED_POINTS), name
    if key:  # numbered 1..n, each method once, in the order of the summaries
        assert list(key) == [str(k + 1) for k in range(len(key))]
        assert [m for ms in key.values() for m in ms] == list(summaries)
        assert _inside(
            key_box := fig.axes[-1].get_legend().get_window_extent(renderer), fig.bbox
        ), key_box
    labelled: list[str] = []
    panels = [ax for ax in fig.axes if ax.axison]
    for ax in panels:
        frame = ax.get_window_extent(renderer)
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        boxes = []
        for text, methods in _panel_labels(ax, key):
            labelled += methods
            box = label_box(text, renderer)
            assert _inside(box, frame), (text.get_text(), box, frame)
            for m in methods:  # the labelled point itself is inside the axes too
                s = summaries[m]
                assert x0 <= s["mean_inferences"] <= x1 and y0 <= s["rate"] <= y1, m
            boxes.append((text.get_text(), box))
        for i, (a, box_a) in enumerate(boxes):
            for b, box_b in boxes[i + 1 :]:
                assert not box_a.overlaps(box_b), (a, b)
        # every point this panel's x-range shows: its point and whole interval in view
        for m, s in summaries.items():
            if x0 <= s["mean_inferences"] <= x1:
                assert y0 <= s["ci95"][0] and s["ci95"][1] <= y1, (m, s["ci95"], (y0, y1))
        assert all(label.endswith("%") for label in _percent_ticks(ax)), _percent_ticks(ax)
    assert sorted(labelled) == sorted(summaries)  # each method labelled once
    zoom = zoom_region(summaries)
    assert len(panels) == (2 if zoom else 1)
    if zoom:  # the overview shows every point: the zoom panel is a subset of it
        full = panels[0]
        assert full.get_xlim()[0] <= zoom[0][0] and zoom[0][1] <= full.get_xlim()[1]


def test_cost_benefit_sets_markers_on_one_point_side_by_side_and_names_them(tmp_path: Path) -> None:
    """Eight points on top of each other (x 10.000 to 10.007 on an axis 1 wide): their markers
    are set side by side, centred where they were, so that each shows and its name can sit
    by it; names that cannot be set so (a label crossing another's marker) get numbers."""
    from geoaac_gym.harness.report.cost_benefit import _cost_benefit, _groups, cost_benefit_figure
    from geoaac_gym.harness.report.records import label_specs
    from geoaac_gym.harness.stats import wilson_interval

    summaries = {
        f"rule-number-{k}": {"rate": 0.9, "ci95": wilson_interval(45, 50),
                             "mean_inferences": 10.0 + 0.001 * k, "adaptive": True}
        for k in range(8)
    }  # fmt: skip
    specs = label_specs(summaries)
    fig, clean = _cost_benefit(summaries, _groups(summaries, specs), numbered=False, specs=specs)
    _drawn(fig, tmp_path)
    (ax,) = fig.axes
    xs = sorted(
        line.get_transform().transform(line.get_xydata())[0][0]
        for line in ax.lines
        if line.get_gid()
    )
    gaps = [b - a for a, b in zip(xs[:-1], xs[1:], strict=True)]
    assert len(xs) == 8 and min(gaps) >= 8.0 * fig.dpi / 72 - 1e-6, gaps
    assert abs(sum(xs) / 8 - ax.transData.transform((10.0035, 0.9))[0]) < 1.0  # centred
    assert clean == (not _key(cost_benefit_figure(summaries)))


def test_cost_benefit_marks_kinds_and_colours_a_control_as_its_method() -> None:
    from geoaac_gym.harness.report.plots import MARKERS, method_colors, method_marker

    methods = ["fixed-8", "ms", "geoaac-latency", "shuffled[of=geoaac-latency]",
               "shuffled[of=sa]", "phase-reference[near=4]"]  # fmt: skip
    assert [method_marker(m) for m in methods] == ["s", "o", "D", "X", "X", "*"]
    assert set(MARKERS) == {"fixed", "adaptive", "ours", "control", "privileged"}
    colors = method_colors(methods)
    assert colors["shuffled[of=geoaac-latency]"] == colors["geoaac-latency"] != colors["ms"]
    # sa is not drawn: its control gets a colour of its own
    assert colors["shuffled[of=sa]"] not in (colors["ms"], colors["geoaac-latency"])


def test_the_zoom_keeps_a_fixed_horizon_just_above_the_adaptive_methods(tmp_path: Path) -> None:
    """A fixed-h point inside the zoom's x-range but above every adaptive method (the old
    zoom's y-limit dropped it) stays in view, interval included."""
    from geoaac_gym.harness.report.plots import cost_benefit_figure, zoom_region

    summaries = _study_summaries("hold-4")
    summaries["fixed-8"] = {**summaries["fixed-8"], "rate": 1.0, "ci95": (0.992, 1.0)}
    (x0, x1), (y0, y1) = zoom_region(summaries)
    assert x0 <= summaries["fixed-8"]["mean_inferences"] <= x1 and y1 >= 1.0
    zoom = cost_benefit_figure(summaries).axes[1]
    assert zoom.get_ylim()[1] >= 1.0 and zoom.get_ylim()[0] <= min(
        s["ci95"][0] for s in summaries.values() if x0 <= s["mean_inferences"] <= x1
    )


def test_success_and_share_axes_are_in_percent(tmp_path: Path) -> None:
    from geoaac_gym.harness.report.plots import horizon_distribution_figure, success_figure

    summaries = method_summaries(_episodes())
    for fig in (success_figure(summaries), horizon_distribution_figure(summaries)):
        _drawn(fig, tmp_path)
        for ax in fig.axes:
            if ax.axison:
                assert all(t.endswith("%") for t in _percent_ticks(ax)), _percent_ticks(ax)


def test_horizon_over_time_title_explains_the_episode_and_fits(tmp_path: Path) -> None:
    from geoaac_gym.harness.report.plots import horizon_over_time_figure

    long_task = "metaworld/peg-insert-side-v3@delay-4@shift-0.3"
    eps = [{**e, "task": long_task, "seed": 3583105013} for e in _episodes()]
    fig = horizon_over_time_figure(eps, method_summaries(eps))
    renderer = _drawn(fig, tmp_path)
    (ax,) = fig.axes
    title = ax.title.get_text()
    assert long_task in title and "median" in title and "averaged over these methods" in title
    assert _inside(ax.title.get_window_extent(renderer), fig.bbox)
    assert _inside(ax.get_legend().get_window_extent(renderer), fig.bbox)


def test_the_guide_run_directory_layout_lists_every_report_file() -> None:
    """The user guide's RUN_DIR/ block names each file write_report can write."""
    import inspect

    from geoaac_gym.harness.report import plots

    guide = (Path(__file__).resolve().parents[1] / "docs" / "guide.md").read_text()
    layout = guide.split("RUN_DIR/\n", 1)[1].split("```", 1)[0]
    names = ["report.md", "table.csv", "comparisons.csv"]
    names += re.findall(r'out / "(\w+\.png)"', inspect.getsource(plots.write_plots))
    assert "horizon_by_primitive.png" in names
    missing = [n for n in names if n not in layout]
    assert not missing, f"docs/guide.md's run-directory layout lacks {missing}"
