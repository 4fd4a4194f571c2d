"""The study: every horizon selector in every execution regime, ``geoaac-gym study``.

A *regime* is one sweep (:mod:`geoaac_gym.harness.sweep`): a policy, a suite with its perturbation
(``@shift-0.3``, ``@delay-4``, ...), the selectors and a seed range. The evaluation regimes
(``kind="evaluation"``) run 50 paired episodes per task from run seed 1000: the first
round's eleven methods (:data:`STUDY_METHODS`), then the second round's
(:func:`evaluation_methods`): the null controls ``shuffled[of=geoaac|ms|sa]``, our
variants ``geoaac-scaled`` (at each policy's motion scale, :data:`MOTION_SCALES`) and, under
async latency, ``geoaac-latency``. Tuning regimes run on seeds kept apart (run seed 5000):
``tuning-hold-4`` (the first round: 8 configurations each of GeoAAC, MS and SA) and
``tuning-async-4`` (the second, off the ceiling: 6 each of GeoAAC with alpha on M's scale,
MS, SA and the privileged ``phase-reference``; :func:`tuned_configurations`). The
``scale-*`` regimes measure the chunk motion M of the other policies on tuning seeds
(:func:`motion_scale`). ``--rerun METHOD`` runs a method's episodes again after a fix to
its rule (:func:`run_regime`).

``geoaac-gym study hold-4`` runs (or resumes, or extends) one regime into
``results/study/hold-4/`` and writes its report; a regime that is complete already is left
byte for byte as it is (nothing runs, ``run.json`` keeps the commit that produced the
episodes; :func:`complete_episodes`); ``geoaac-gym study --all`` runs them all;
``geoaac-gym study --summary`` only rebuilds ``results/study/summary.md`` from what is there.
Each regime directory holds::

    run.json             the sweep's spec, every command that wrote to it, versions, commit
    episodes.jsonl.gz    one JSON line per episode, in canonical order (task, method, episode),
                         gzip without a timestamp: the same episodes give the same bytes
    report/              report.md (Table III-style table, paired McNemar tests of geoaac
                         against every other method, cost, trade-off position, horizon per
                         motion primitive) and its plots

While a regime runs, its episodes go to ``episodes.jsonl`` (appended and fsync-ed per
episode, see :mod:`geoaac_gym.harness.sweep`); the file is packed into ``episodes.jsonl.gz`` when
the run ends or is interrupted, and unpacked again to resume
(:func:`~geoaac_gym.harness.rundir.pack_episodes`, re-exported here). ``timings.jsonl`` in the
results directory logs every invocation (regime, episodes run, wall seconds, machine).

>>> sorted(REGIMES)[:3]
['async-4', 'clean', 'fetch']
>>> REGIMES["hold-4"].suite, REGIMES["hold-4"].seed
('metaworld-mt10@delay-4', 1000)
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.rundir import (
    EPISODES_FILE,
    PACKED_FILE,
    REPORT_DIR,
    check_resume,
    drop_methods,
    episode_key,
    finish_rerun,
    pack_episodes,
    read_episodes,
    read_run,
    unpack_episodes,
)
from geoaac_gym.utils.io_utils import atomic_write_text

__all__ = [
    "REGIMES",
    "STUDY_METHODS",
    "TUNING_METHODS",
    "Regime",
    "complete_episodes",
    "pack_episodes",
    "run_regime",
    "unpack_episodes",
    "write_summary",
]

#: The methods of every evaluation regime, in report order.
STUDY_METHODS = (
    "fixed-1", "fixed-2", "fixed-4", "fixed-8", "fixed-12", "fixed-16",
    "ms", "sa", "geoaac", "geoaac-uncorrected", "geoaac-nomotion",
)  # fmt: skip

#: The tuning budget: 8 configurations per adaptive method, each grid holding the default
#: (GeoAAC k_min=4, alpha=3; MS move_threshold=3; SA attention step 3). SA's attention step
#: has T = 8 possible values: all of them. fixed-8 runs on the same seeds as a yardstick.
TUNING_METHODS = (
    "fixed-8",
    *(f"geoaac[k_min={k},alpha={a}]" for k in (2, 4, 6, 8) for a in (1.5, 3.0)),
    *(f"ms[move_threshold={m}]" for m in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0)),
    *(f"sa[attention_step={s}]" for s in range(1, 9)),
)

#: The second round's tuning budget (issue 16), on seeds apart from the evaluation (5000) in a
#: regime off the ceiling: 6 configurations each for GeoAAC (its motion scale alpha now on
#: the scale of the chunk motion M, median ~15 action units), MS, SA and the privileged
#: phase reference, each grid holding the method's default; fixed-4/8/12 as yardsticks.
SECOND_TUNING_METHODS = (
    "fixed-4", "fixed-8", "fixed-12",
    *(f"geoaac[k_min={k},alpha={a}]" for k in (4, 8) for a in (3.0, 8.0, 16.0)),
    *(f"ms[move_threshold={m}]" for m in (1.0, 2.0, 3.0, 4.0, 6.0, 8.0)),
    *(f"sa[attention_step={s}]" for s in (1, 2, 3, 4, 6, 8)),
    *(
        f"phase-reference[near={n},far={f}]"
        for n, f in ((4, 8), (4, 12), (8, 4), (8, 12), (12, 4), (12, 8))
    ),
)  # fmt: skip

#: The null control of each adaptive method: its horizons at random times.
CONTROLS = tuple(f"shuffled[of={m}]" for m in ("geoaac", "ms", "sa"))
#: The families the second round tunes on ``tuning-async-4``.
TUNED_FAMILIES = ("geoaac", "ms", "sa", "phase-reference")


RESULTS_DIR = Path("results/study")
TIMINGS_FILE = "timings.jsonl"
SUMMARY_FILE = "summary.md"
SUMMARY_JSON = "summary.json"


@dataclasses.dataclass(frozen=True)
class Regime:
    """One sweep of the study."""

    name: str
    policy: str
    #: Suites (with their ``@`` perturbation) and tasks, joined by ``,``.
    suite: str
    description: str
    selectors: tuple[str, ...] = STUDY_METHODS
    episodes: int = 50
    seed: int = 1000
    num_envs: int = 25
    #: The method the report's paired tests compare against every other.
    reference: str = "geoaac"
    #: ``"evaluation"`` (the summary's cross-regime tables, seed 1000), ``"tuning"`` (seeds
    #: apart, a section of its own) or ``"scale"`` (GeoAAC's chunk motion on tuning seeds).
    kind: str = "evaluation"

    def spec(self) -> Any:
        """The :class:`~geoaac_gym.harness.sweep.SweepSpec` of this regime."""
        from geoaac_gym.envs.collect import resolve_tasks
        from geoaac_gym.harness.sweep import SweepSpec

        return SweepSpec(
            policy=self.policy,
            tasks=resolve_tasks(*self._suites_and_tasks()),
            selectors=list(self.selectors),
            episodes=self.episodes,
            seed=self.seed,
            num_envs=self.num_envs,
        )

    def _suites_and_tasks(self) -> tuple[list[str], list[str]]:
        names = self.suite.split(",")  # task ids hold a "/", suite names do not
        return [n for n in names if "/" not in n], [n for n in names if "/" in n]

    def sweep_command(self, out: str | Path) -> list[str]:
        """The ``geoaac-gym sweep`` command that runs the same spec into ``out``."""
        suites, tasks = self._suites_and_tasks()
        command = ["geoaac-gym", "sweep", "--policy", self.policy]
        command += [a for suite in suites for a in ("--suite", suite)]
        command += [a for task in tasks for a in ("--task", task)]
        for selector in self.selectors:
            command += ["--selector", selector]
        command += ["--episodes", str(self.episodes), "--seed", str(self.seed)]
        return [*command, "--num-envs", str(self.num_envs), "--block-size", str(self.num_envs), "--out", str(out)]  # fmt: skip


def _regimes(*regimes: Regime) -> dict[str, Regime]:
    return {r.name: r for r in regimes}


MT10, MULTIMODAL = "metaworld-mt10", "metaworld-mt10-multimodal"
FETCH_TASKS = ",".join(f"robotics/{t}-v4" for t in ("FetchReach", "FetchPush", "FetchPickAndPlace"))

#: ``geoaac-scaled``'s alpha per policy: :func:`motion_scale` on tuning seeds (MT10: the
#: default GeoAAC of ``tuning-hold-4``; the others: ``scale-<name>``), held to the committed
#: episodes by ``tests/test_study.py``.
MOTION_SCALES = {MT10: 15.1, MULTIMODAL: 11.3, "fetch": 6.4}
#: The second round's tuned configurations: :func:`tuned_configurations` of the committed
#: ``tuning-async-4`` episodes, written here after it ran (a test holds them to the episodes).
TUNED = {
    "geoaac": "geoaac[alpha=16.0,k_min=4]",
    "ms": "ms[move_threshold=3.0]",
    "sa": "sa[attention_step=1]",
    "phase-reference": "phase-reference[far=4,near=12]",
}
#: The learned horizon rules (issue 18): the rule bundled for the MT10 policy and its
#: ablation without the geometry features, trained with ``geoaac-gym train-horizon`` on
#: tuning seeds (``geoaac_gym/selectors/learned_rules/``). Every evaluation regime runs both
#: and the rule's shuffled control; under the multimodal and Fetch policies the MT10 rule
#: is a transfer (the same chunk size and action layout, another policy).
LEARNED = ("learned[path=mt10]", "learned[path=mt10-nogeometry]")
#: Where each policy's motion scale is measured: (regime, method).
MOTION_SCALE_SOURCES = {
    MT10: ("tuning-hold-4", "geoaac[alpha=3.0,k_min=4]"),
    MULTIMODAL: ("scale-multimodal", "geoaac"),
    "fetch": ("scale-fetch", "geoaac"),
}


def evaluation_methods(policy: str, suite: str) -> tuple[str, ...]:
    """The methods of an evaluation regime: the first round's (:data:`STUDY_METHODS`), then
    the second round's: the null controls, our variants (``geoaac-latency`` only under
    async latency: elsewhere it is ``geoaac`` bit for bit), the tuned privileged reference and
    the tuned configurations of GeoAAC, MS and SA that are not their defaults (a default
    would run the same rule again under another label); then the learned rules
    (:data:`LEARNED`) with the first one's shuffled control."""
    from geoaac_gym.selectors import make_selector
    from geoaac_gym.tasks import split_latency, split_name

    ours = [f"geoaac-scaled[alpha={MOTION_SCALES[policy]}]"]
    latency = split_latency(split_name(suite)[1])[1]
    if latency.get("delay_mode") in ("async", "rtc"):
        ours.append("geoaac-latency")
    tuned = [
        name for family, name in TUNED.items()
        if family != "phase-reference" and make_selector(name).label_options
    ]  # fmt: skip
    learned = (LEARNED[0], f"shuffled[of={LEARNED[0]}]", *LEARNED[1:])
    return (*STUDY_METHODS, *CONTROLS, *ours, TUNED["phase-reference"], *tuned, *learned)


def _evaluation(name: str, policy: str, suite: str, description: str) -> Regime:
    return Regime(name, policy, suite, description, evaluation_methods(policy, suite))


REGIMES: dict[str, Regime] = _regimes(
    _evaluation("clean", MT10, "metaworld-mt10", "MT10, no perturbation"),
    *(
        _evaluation(
            f"shift-{s}",
            MT10,
            f"metaworld-mt10@shift-{s}",
            f"MT10, objects and goals start outside the training range, in a band {s} of its width (LIBERO-Pro Shift-{s})",
        )  # fmt: skip
        for s in ("0.2", "0.3", "0.4")
    ),
    _evaluation(
        "hold-4",
        MT10,
        "metaworld-mt10@delay-4",
        "MT10, 50 ms inference latency (4 control steps), the robot holding still meanwhile",
    ),  # fmt: skip
    _evaluation(
        "async-4",
        MT10,
        "metaworld-mt10@async-4",
        "MT10, 50 ms inference latency, the previous chunk running on meanwhile",
    ),  # fmt: skip
    _evaluation("multimodal", MULTIMODAL, "metaworld-mt10", "multimodal demonstrations, MT10"),
    _evaluation(
        "multimodal-hold-4",
        MULTIMODAL,
        "metaworld-mt10@delay-4",
        "multimodal demonstrations, MT10, 50 ms latency (hold)",
    ),  # fmt: skip
    _evaluation(
        "fetch",
        "fetch",
        FETCH_TASKS,
        "Fetch Reach, Push and PickAndPlace (the tasks with a scripted expert)",
    ),  # fmt: skip
    Regime(
        "tuning-hold-4",
        MT10,
        "metaworld-mt10@delay-4",
        "sensitivity of each adaptive method's parameters, on seeds apart from the evaluation",
        selectors=TUNING_METHODS,
        episodes=10,
        seed=5000,
        reference="geoaac[alpha=3.0,k_min=4]",
        kind="tuning",
    ),  # fmt: skip
    Regime(
        "tuning-async-4",
        MT10,
        "metaworld-mt10@async-4",
        "second round's tuning, off the ceiling (fixed horizons 76-92 % in async-4): equal "
        "budgets, seeds apart from the evaluation",
        selectors=SECOND_TUNING_METHODS,
        episodes=10,
        seed=5000,
        num_envs=10,
        reference="geoaac[alpha=3.0,k_min=4]",
        kind="tuning",
    ),  # fmt: skip
    *(
        Regime(
            f"scale-{name}",
            policy,
            suite,
            f"GeoAAC's chunk motion M with the {name} policy on tuning seeds (the motion "
            "scale of geoaac-scaled)",
            selectors=("geoaac",),
            episodes=episodes,
            seed=5000,
            kind="scale",
        )
        for name, policy, suite, episodes in (  # Fetch's episodes hold ~2 decisions: more
            ("multimodal", MULTIMODAL, "metaworld-mt10", 5),
            ("fetch", "fetch", FETCH_TASKS, 20),
        )
    ),  # fmt: skip
)


# --- the second round --------------------------------------------------------------------------


def tuned_configurations(run_dir: str | Path) -> dict[str, str]:
    """Per tuned family (:data:`TUNED_FAMILIES`), its best configuration in the tuning run
    ``run_dir``: the highest success pooled over tasks, a tie going to the fewer inferences
    per episode, then to the configuration the report lists first (``method_order``)."""
    from geoaac_gym.harness.report import load_episodes, method_summaries, success_table

    episodes = load_episodes(run_dir)
    overall = success_table(episodes)["overall"]
    cost = {m: s["mean_inferences"] for m, s in method_summaries(episodes).items()}
    chosen = {}
    for family in TUNED_FAMILIES:
        grid = [m for m in overall if m.startswith(family + "[")]
        if not grid:
            raise ValueError(f"{run_dir} holds no configuration of {family}")
        chosen[family] = max(grid, key=lambda m: (overall[m]["rate"], -cost[m], -grid.index(m)))
    return chosen


def motion_scale(run_dir: str | Path, method: str) -> float:
    """The median chunk motion M (GeoAAC's ``motion`` diagnostic, Eq. 11) over every decision
    of ``method`` in ``run_dir``, rounded to 0.1: the ``alpha`` of ``geoaac-scaled``."""
    import numpy as np

    from geoaac_gym.harness.report import load_episodes

    motion = [
        m for e in load_episodes(run_dir) if e["method"] == method
        for m in e["diagnostics"].get("motion", [])
    ]  # fmt: skip
    if not motion:
        raise ValueError(f"{run_dir} holds no decision of {method!r} with its motion M")
    return round(float(np.median(motion)), 1)


# --- running ---------------------------------------------------------------------------------


def run_regime(
    regime: Regime | str,
    results: str | Path = RESULTS_DIR,
    *,
    quiet: bool = True,
    backend: str = "inprocess",
    workers: int = 1,
    command: Sequence[str] | None = None,
    rerun: Sequence[str] = (),
) -> dict[str, Any]:
    """Run (resume, extend) ``regime`` into ``results/<name>/``, pack it and write its report.

    ``rerun`` names methods to run again (after a fix to their rule): a label, or a base name
    for every configuration of it (``"ms"``: ``ms`` and ``ms[move_threshold=2.0]``). Their
    episodes are dropped once (:func:`~geoaac_gym.harness.rundir.drop_methods`); rerunning the
    same command after an interruption resumes the rerun, and ``reruns.jsonl`` logs it when
    the regime is complete.

    Returns ``{"regime", "episodes", "ran", "seconds", "report", "complete"}``. An
    interrupted run keeps every finished episode (packed on the way out); rerunning continues
    it. A regime that was complete already (:func:`complete_episodes`) is left as it is:
    no file of its directory is rewritten (``run.json`` keeps the commit that produced the
    episodes), and ``complete`` is ``True``; only a missing ``report/report.md`` is written.
    """
    from geoaac_gym.harness.report import write_report
    from geoaac_gym.harness.sweep import run_sweep_with_bar

    regime = _regime(regime)
    run_dir = Path(results) / regime.name
    spec = regime.spec()
    report = run_dir / REPORT_DIR / "report.md"
    if rerun:
        drop_methods(run_dir, rerun_labels(spec.methods, rerun, regime.name))
    complete = complete_episodes(run_dir, spec)
    if complete is not None:
        finish_rerun(run_dir)
        if not report.exists():
            write_report(run_dir, run_dir / REPORT_DIR, reference=regime.reference)
        return {
            "regime": regime.name,
            "episodes": complete,
            "ran": 0,
            "seconds": 0.0,
            "report": report,
            "complete": True,
        }
    run_dir.mkdir(parents=True, exist_ok=True)
    unpack_episodes(run_dir)
    before = _count_lines(run_dir / EPISODES_FILE)
    started = time.time()
    episodes: list[dict[str, Any]] = []
    try:
        episodes = run_sweep_with_bar(
            spec, run_dir, quiet=quiet, backend=backend, workers=workers,
            block_size=regime.num_envs, command=command,
        )  # fmt: skip
    finally:
        seconds = time.time() - started
        ran = _count_lines(run_dir / EPISODES_FILE) - before
        pack_episodes(run_dir)
        if ran:  # a rerun that only rewrites the report is no timing
            _log_timing(Path(results), regime.name, ran, seconds, backend, workers)
    if complete_episodes(run_dir, spec) is not None:
        finish_rerun(run_dir)
    present = {e["method"] for e in episodes}
    reference = regime.reference if regime.reference in present else None  # not run yet
    paths = write_report(run_dir, run_dir / REPORT_DIR, reference=reference)
    return {
        "regime": regime.name,
        "episodes": len(episodes),
        "ran": ran,
        "seconds": seconds,
        "report": paths["report"],
        "complete": False,
    }


def rerun_labels(methods: Sequence[str], names: Sequence[str], regime: str) -> list[str]:
    """The labels of ``methods`` that ``names`` ask to rerun: a label itself, or a base name
    for all its configurations.

    >>> rerun_labels(["fixed-8", "ms", "ms[move_threshold=2.0]", "sa"], ["ms"], "r")
    ['ms', 'ms[move_threshold=2.0]']
    """
    chosen: list[str] = []
    for name in names:
        matched = [m for m in methods if m == name or m.startswith(name + "[")]
        if not matched:
            raise ValueError(
                f"--rerun {name}: regime {regime} has no method {name!r}; its methods are "
                f"{', '.join(methods)}"
            )
        chosen += [m for m in matched if m not in chosen]
    return chosen


def complete_episodes(run_dir: str | Path, spec: Any) -> int | None:
    """The number of episodes of ``run_dir`` if it holds the whole sweep ``spec``, packed;
    ``None`` if anything is left to do (an episode to run, a working copy to pack, a
    ``run.json`` of another spec or checkpoint: :func:`run_regime` then runs the sweep, which
    resumes or says what is wrong).

    Complete means: no ``episodes.jsonl``; ``run.json``'s spec is ``spec``, its checkpoint
    fingerprint the checkpoint's; ``episodes.jsonl.gz`` holds exactly the keys
    ``(task, method, episode)`` of ``spec``.
    """
    from geoaac_gym.policies.pretrained import fingerprint

    run_dir = Path(run_dir)
    if (run_dir / EPISODES_FILE).exists() or not (run_dir / PACKED_FILE).is_file():
        return None
    wanted = spec.to_dict()
    try:
        run = read_run(run_dir)
        if run is None or run.get("spec") != wanted:
            return None
        check_resume(run_dir, run, wanted, fingerprint(spec.policy))
        episodes = read_episodes(run_dir / PACKED_FILE, duplicates="first")
    except (OSError, ValueError, EOFError):  # the sweep reports these properly
        return None
    expected = {
        (task, method, i)
        for task in spec.tasks
        for method in spec.methods
        for i in range(spec.episodes)
    }
    if {episode_key(e) for e in episodes} != expected or len(episodes) != len(expected):
        return None
    return len(episodes)


def _write_if_changed(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` unless it holds it already (a committed file stays as is)."""
    try:
        if path.read_text(encoding="utf-8") == text:
            return
    except (OSError, UnicodeDecodeError):
        pass
    atomic_write_text(path, text)


def _regime(regime: Regime | str) -> Regime:
    if isinstance(regime, Regime):
        return regime
    if regime not in REGIMES:
        raise ValueError(f"unknown regime {regime!r}; expected one of {', '.join(REGIMES)}")
    return REGIMES[regime]


def _count_lines(path: Path) -> int:
    if not path.exists():
        return 0
    with open(path, "rb") as f:
        return sum(1 for line in f if line.strip())


def _log_timing(
    results: Path, name: str, ran: int, seconds: float, backend: str, workers: int
) -> None:
    entry = {
        "regime": name,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "episodes_run": ran,
        "wall_seconds": round(seconds, 1),
        "backend": backend,
        "workers": workers,
        "machine": f"{platform.machine()} {os.cpu_count()} cores, {platform.processor() or platform.system()}",
    }
    with open(results / TIMINGS_FILE, "a", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")


# --- summary ---------------------------------------------------------------------------------


def regime_summary(run_dir: Path, regime: Regime) -> dict[str, Any] | None:
    """Per method: mean success over tasks, pooled paired test against the reference, cost
    (inferences, policy samples and measured policy seconds per episode), kind; per regime:
    its best fixed horizon and the Holm-adjusted tests of every adaptive method against it,
    fixed-8 and its own shuffled control (:func:`~geoaac_gym.harness.report.baseline_comparisons`).
    """
    from geoaac_gym.harness.report import (
        POOLED,
        baseline_comparisons,
        load_episodes,
        method_kind,
        method_summaries,
        paired_comparisons,
        pareto_positions,
        primitive_horizons,
        success_table,
    )

    try:
        episodes = load_episodes(run_dir)
    except (FileNotFoundError, ValueError):
        return None
    table = success_table(episodes)
    summaries = method_summaries(episodes)
    positions = pareto_positions(summaries)
    tests = {}
    if regime.reference in summaries:
        for row in paired_comparisons(episodes, regime.reference):
            if row["task"] == POOLED:
                tests[row["method"]] = row
    expected = len(table["tasks"]) * regime.episodes
    methods = {}
    for method, s in summaries.items():
        overall = table["overall"][method]
        methods[method] = {
            "kind": method_kind(method),
            "mean_success": overall["rate"],
            "episodes": s["episodes"],
            "complete": s["episodes"] >= expected,
            "inferences_per_episode": s["mean_inferences"],
            "samples_per_decision": s["samples_per_decision"],
            "samples_per_episode": s["mean_samples"],
            "policy_seconds_per_episode": s["mean_policy_seconds"],
            "policy_seconds_episodes": s["policy_seconds_episodes"],
            "mean_horizon": s["mean_horizon"],
            "position": positions.get(method, {}).get("position"),
            "rival": positions.get(method, {}).get("rival"),
            "wins": tests.get(method, {}).get("wins"),
            "losses": tests.get(method, {}).get("losses"),
            "p_value": tests.get(method, {}).get("p_value"),
        }
    by_primitive = {
        method: {phase: v["mean_horizon"] for phase, v in stats.items()}
        for method, stats in primitive_horizons(episodes).items()
    }
    baselines = baseline_comparisons(episodes, summaries)
    return {
        "regime": regime.name,
        "description": regime.description,
        "methods": methods,
        "best_fixed": baselines["best_fixed"],
        "baseline_tests": [_json_safe(r) for r in baselines["rows"]],
        "horizon_by_primitive": by_primitive,
    }


def _json_safe(row: dict[str, Any]) -> dict[str, Any]:
    """A row with NaN (a test without pairs) as ``None``: ``summary.json`` stays strict JSON."""
    return {k: None if isinstance(v, float) and v != v else v for k, v in row.items()}


def _is_evaluation(regime: Regime) -> bool:
    """Whether ``regime`` is one of the study's evaluation regimes (the cross-regime tables of
    the summary) rather than a tuning or motion-scale run (a section of its own)."""
    return regime.kind == "evaluation"


def write_summary(results: str | Path = RESULTS_DIR) -> Path:
    """``results/summary.md`` and ``summary.json``: mean success per regime and method."""
    results = Path(results)
    rows = []
    for name, regime in REGIMES.items():
        run_dir = results / name
        if run_dir.is_dir():
            summary = regime_summary(run_dir, regime)
            if summary is not None:
                rows.append(summary)
    _write_if_changed(results / SUMMARY_JSON, json.dumps(rows, indent=1) + "\n")
    lines = ["# Study summary", "", _summary_intro(), ""]
    evaluation = [r for r in rows if _is_evaluation(REGIMES[r["regime"]])]
    if evaluation:
        from geoaac_gym.harness.report import is_fixed, method_order

        methods = method_order(m for r in evaluation for m in r["methods"])
        per_task = sorted({REGIMES[r["regime"]].episodes for r in evaluation})
        lines += [
            "## Mean success over tasks (%), "
            f"{' or '.join(map(str, per_task))} paired episodes per task and method",
            "",
        ]
        lines += _table(evaluation, methods, _success_cell)
        lines += [
            "",
            "## Against the best fixed horizon, fixed-8 and the method's own shuffled control",
            "",
        ]
        lines += _baseline_lines(evaluation)
        lines += _learned_lines(evaluation)
        lines += ["", "## GeoAAC against each method: wins / losses (pooled), exact McNemar p", ""]
        others = [m for m in methods if m != "geoaac"]
        lines += _table(evaluation, others, _test_cell)
        lines += ["", "## Policy inferences per episode", ""]
        lines += _table(evaluation, methods, _cost_cell)
        lines += [
            "",
            "## Policy samples per episode (inferences × chunks drawn per decision: MS's N)",
            "",
        ]
        lines += _table(evaluation, methods, _samples_cell)
        lines += [
            "",
            "## Measured policy seconds per episode (—: not recorded; †: in some episodes only)",
            "",
        ]
        lines += _table(evaluation, methods, _seconds_cell)
        adaptive = [m for m in methods if not is_fixed(m)]
        lines += [
            "",
            "## Against the fixed-horizon front (rival: best fixed-h at most as costly)",
            "",
        ]
        lines += _table(evaluation, adaptive, _position_cell)
        lines += [
            "",
            "## GeoAAC's mean horizon per motion primitive (`geoaac_gym.harness.phases`)",
            "",
        ]
        from geoaac_gym.harness.phases import PRIMITIVES

        lines += [
            "| regime | " + " | ".join(PRIMITIVES) + " |",
            "|---" * (len(PRIMITIVES) + 1) + "|",
        ]
        for row in evaluation:
            mine = row.get("horizon_by_primitive", {}).get("geoaac", {})
            cells = [f"{mine[p]:.2f}" if p in mine else "—" for p in PRIMITIVES]
            lines.append(f"| `{row['regime']}` | " + " | ".join(cells) + " |")
    for row in rows:
        if not _is_evaluation(REGIMES[row["regime"]]):
            lines += ["", f"## `{row['regime']}`: {row['description']}", ""]
            lines += _regime_lines(row)
    lines += ["", f"Timings: `{TIMINGS_FILE}`. Per-regime detail: `<regime>/report/report.md`."]
    path = results / SUMMARY_FILE
    _write_if_changed(path, "\n".join(lines) + "\n")
    return path


def _summary_intro() -> str:
    return (
        "Written by `geoaac-gym study --summary` from the regimes' `episodes.jsonl.gz`. "
        "Cells marked * hold fewer episodes than the regime asks for (a run still in progress). "
        "Every adaptive method is tested, paired per episode and pooled over tasks (exact "
        "McNemar), against the regime's **best fixed horizon** (the highest pooled success "
        "among its fixed horizons, a tie going to fewer inferences; chosen on the same "
        "episodes, which favours it), against fixed-8 and against its own shuffled control "
        "`shuffled[of=<method>]` (its own horizon distribution at random: a win says its "
        "timing carries information); the privileged phase reference against the best fixed "
        "horizon. **Holm**: p-values Holm–Bonferroni adjusted over all such tests of the "
        "regime (one family per regime; the learned rules' tests, added later, are a family "
        "of their own, so they leave the others' adjusted p-values as they were). Cost is "
        "given in policy inferences, in policy samples (MS draws N chunks per inference) and "
        "in measured policy seconds per episode. (ours): this project's variants, not the paper's rules; (control): a null "
        "control; (privileged): reads the simulator's true task phase."
    )


def _baseline_lines(rows: list[dict[str, Any]]) -> list[str]:
    """One line per adaptive method (and privileged reference) and regime: wins / losses
    against the best fixed horizon, fixed-8 and its own control, p and Holm-adjusted p."""
    from geoaac_gym.harness.report import display_name

    lines = [
        "| regime | method | success % | vs best fixed | vs fixed-8 | vs own control |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        tests: dict[str, dict[str, dict[str, Any]]] = {}
        for t in row.get("baseline_tests", []):
            for role in t["roles"]:
                tests.setdefault(t["method"], {})[role] = t
        for method, mine in tests.items():
            best = mine.get("best fixed")
            eight = mine.get("fixed-8")
            cells = [
                _vs_cell(best, named=True),
                "= best fixed" if eight is not None and eight is best else _vs_cell(eight),
                _vs_cell(mine.get("own control")),
            ]
            success = _success_cell(row["methods"][method])
            lines.append(
                f"| `{row['regime']}` | {display_name(method)} | {success} | "
                + " | ".join(cells)
                + " |"
            )
    return lines + [
        "",
        "Cells: wins / losses of the method against the other (pooled over tasks), exact "
        "McNemar p, Holm-adjusted p; best fixed: which horizon it was. — : not run.",
    ]


def _learned_lines(rows: list[dict[str, Any]]) -> list[str]:
    """The learned rules' tests (their own Holm family per regime): against the best fixed
    horizon, GeoAAC, MS, SA, the rule's own control, and one learned rule against the other
    (the rule against its ablation)."""
    from geoaac_gym.harness.report import LEARNED_FAMILY, holm_family

    tested = [t for row in rows for t in row.get("baseline_tests", [])]
    if not any(t.get("family") == LEARNED_FAMILY for t in tested):
        return []
    lines = [
        "",
        "## The learned rules (issue 18): their own Holm family per regime",
        "",
        "| regime | method | success % | inferences / episode | vs best fixed | vs fixed-8 "
        "| vs geoaac | vs ms | vs sa | vs own control | vs the other learned rule |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        tests: dict[str, dict[str, dict[str, Any]]] = {}
        for t in row.get("baseline_tests", []):
            if t.get("family") == LEARNED_FAMILY:
                for role in t["roles"]:
                    tests.setdefault(t["method"], {})[role] = t
        for method, mine in tests.items():
            rule = next((r for r in mine if holm_family(r) == LEARNED_FAMILY), None)
            best, eight = mine.get("best fixed"), mine.get("fixed-8")
            cells = [
                _vs_cell(best, named=True),
                "= best fixed" if eight is not None and eight is best else _vs_cell(eight),
                *(_vs_cell(mine.get(m)) for m in ("geoaac", "ms", "sa")),
                _vs_cell(mine.get("own control")),
                _vs_cell(mine.get(rule)) if rule else "—",
            ]
            m = row["methods"][method]
            lines.append(
                f"| `{row['regime']}` | {method} | {_success_cell(m)} | {_cost_cell(m)} | "
                + " | ".join(cells)
                + " |"
            )
    return lines


def _vs_cell(test: dict[str, Any] | None, named: bool = False) -> str:
    if test is None:
        return "—"
    name = f"{test['baseline']}: " if named else ""
    if test["p_value"] is None:
        return f"{name}no pairs"
    return (
        f"{name}{test['wins']}/{test['losses']} "
        f"(p={test['p_value']:.2g}, Holm {test['p_holm']:.2g})"
    )


def _regime_lines(row: dict[str, Any]) -> list[str]:
    """The per-method table of a regime outside the evaluation (tuning, calibration)."""
    from geoaac_gym.harness.report import display_name

    tests = {t["method"]: t for t in row.get("baseline_tests", []) if "best fixed" in t["roles"]}
    lines = [
        "| method | success % | inferences / episode | samples / episode | policy s / episode "
        f"| mean horizon | vs best fixed ({row.get('best_fixed') or '—'}) |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, m in row["methods"].items():
        lines.append(
            f"| `{display_name(method)}` | {_success_cell(m)} | {_cost_cell(m)} "
            f"| {_samples_cell(m)} | {_seconds_cell(m)} | {m['mean_horizon']:.2f} "
            f"| {_vs_cell(tests.get(method))} |"
        )
    return lines


def _table(rows: list[dict[str, Any]], methods: Sequence[str], cell: Any) -> list[str]:
    from geoaac_gym.harness.report import display_name

    header = " | ".join(map(display_name, methods))
    lines = [f"| regime | {header} |", "|---" * (len(methods) + 1) + "|"]
    for row in rows:
        cells = [cell(row["methods"][m]) if m in row["methods"] else "—" for m in methods]
        lines.append(f"| `{row['regime']}` | " + " | ".join(cells) + " |")
    return lines


def _success_cell(m: dict[str, Any]) -> str:
    return f"{100 * m['mean_success']:.1f}" + ("" if m["complete"] else "*")


def _test_cell(m: dict[str, Any]) -> str:
    if m["wins"] is None:
        return "—"
    return f"{m['wins']}/{m['losses']} (p={m['p_value']:.2g})"


def _position_cell(m: dict[str, Any]) -> str:
    if m["position"] is None:
        return "—"
    return m["position"] + (f" ({m['rival']})" if m["rival"] else "")


def _cost_cell(m: dict[str, Any]) -> str:
    return f"{m['inferences_per_episode']:.1f}"


def _samples_cell(m: dict[str, Any]) -> str:
    return f"{m['samples_per_episode']:.1f}"


def _seconds_cell(m: dict[str, Any]) -> str:
    """Measured policy seconds per episode; — unrecorded, † recorded in only some episodes."""
    seconds = m.get("policy_seconds_per_episode")
    if seconds is None:
        return "—"
    return f"{seconds:.3f}" + ("†" if m["policy_seconds_episodes"] < m["episodes"] else "")


# --- CLI -------------------------------------------------------------------------------------
