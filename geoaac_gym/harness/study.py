"""A study: named regimes, each one sweep, run into one results directory, with a summary.

A study is configuration kept outside the package: a Python file that defines ``STUDY``, a
:class:`Study` of :class:`Regime` values (:func:`load_study`), run by ``geoaac-gym study
--config FILE REGIME``. :func:`run_regime` runs (resumes, extends) one regime into
``<results>/<regime>/`` (``run.json``, ``episodes.jsonl.gz``, ``report/``:
:mod:`geoaac_gym.harness.rundir`) and leaves a complete one byte for byte as it is;
:func:`write_summary` rebuilds the summary from what is there. ``timings.jsonl`` logs every
invocation that ran episodes.

>>> regime = Regime("tiny", "metaworld-mt10", "metaworld-mt10@delay-4,robotics/FetchReach-v4",
...                 "a test regime", selectors=("fixed-8", "geoaac"), episodes=5, seed=1000)
>>> " ".join(regime.sweep_command("out")[2:10])
'--policy metaworld-mt10 --suite metaworld-mt10@delay-4 --task robotics/FetchReach-v4 --selector fixed-8'
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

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

if TYPE_CHECKING:
    from geoaac_gym.harness.sweep import SweepSpec

__all__ = [
    "SUMMARY_FILE",
    "SUMMARY_JSON",
    "TIMINGS_FILE",
    "Regime",
    "Study",
    "complete_episodes",
    "import_config",
    "load_study",
    "pack_episodes",
    "regime_summary",
    "rerun_labels",
    "run_regime",
    "unpack_episodes",
    "write_summary",
]

#: The files of the results directory besides the regimes' folders: the log of every
#: invocation that ran episodes, the summary (the template's markdown) and its rows as JSON.
TIMINGS_FILE, SUMMARY_FILE, SUMMARY_JSON = "timings.jsonl", "summary.md", "summary.json"


@dataclasses.dataclass(frozen=True)
class Regime:
    """One sweep of a study.

    Args:
        name: its folder in the results directory.
        policy: a bundled policy name or a checkpoint directory.
        suite: suites (with their ``@`` perturbation) and tasks, joined by ``,``.
        description: one line for ``--list`` and the summary.
        selectors: the selector names, in report order.
        episodes: paired episodes per task and method.
        seed: the run seed.
        num_envs: envs stepped side by side (and the sweep's block size).
        reference: the method the report's paired tests compare against every other
            (``None``: none).
        kind: a tag the study's summary template groups regimes by (``""``: none).
    """

    name: str
    policy: str
    suite: str
    description: str
    selectors: tuple[str, ...]
    episodes: int
    seed: int
    num_envs: int = 1
    reference: str | None = None
    kind: str = ""

    def spec(self) -> SweepSpec:
        """The :class:`~geoaac_gym.harness.sweep.SweepSpec` of this regime."""
        from geoaac_gym.envs.collect import resolve_tasks
        from geoaac_gym.harness.sweep import SweepSpec

        return SweepSpec(
            policy=self.policy,
            tasks=resolve_tasks(*self._suites_and_tasks()),
            selectors=self.selectors,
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
        return [
            *command,
            "--num-envs",
            str(self.num_envs),
            "--block-size",
            str(self.num_envs),
            "--out",
            str(out),
        ]


#: A study's summary template: ``(study, rows) -> markdown``, ``rows`` the
#: :func:`regime_summary` of each regime with episodes, in the study's order.
SummaryTemplate = Callable[["Study", list[dict[str, Any]]], str]


@dataclasses.dataclass(frozen=True)
class Study:
    """A study's configuration: what ``geoaac-gym study --config FILE`` runs.

    Args:
        regimes: the regimes by name, in the order ``--all`` runs them and the summary
            lists them.
        results: the results directory: a folder per regime, the summary, the timings log.
        render_summary: the summary template (:data:`SummaryTemplate`).
        preview_until: the console shows the summary up to this text (``None``: all of it).
    """

    regimes: Mapping[str, Regime]
    results: Path
    render_summary: SummaryTemplate
    preview_until: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "results", Path(self.results))
        for key, regime in self.regimes.items():
            if key != regime.name:
                raise ValueError(f"regimes: the key {key!r} holds the regime {regime.name!r}")


def load_study(path: str | Path) -> Study:
    """The :class:`Study` that the configuration file ``path`` defines as ``STUDY``
    (imported by :func:`import_config`).

    Raises:
        ValueError: as :func:`import_config`, or no ``STUDY`` :class:`Study` in the file.
    """
    module = import_config(path)
    study = getattr(module, "STUDY", None)
    if not isinstance(study, Study):
        found = f"; its STUDY is of type {type(study).__name__}" if hasattr(module, "STUDY") else ""
        raise ValueError(f"{path} defines no STUDY (a geoaac_gym.harness.study.Study){found}")
    return study


def import_config(path: str | Path) -> ModuleType:
    """The module of the configuration file ``path``, imported under its dotted name when its
    folder is a package (the folder above the outermost package put on ``sys.path``), else
    under its file name (its folder on ``sys.path``): it may import its package's modules.

    Raises:
        ValueError: no such file, not a ``.py`` file, or a module of its name imported
            already from another file.
    """
    file = Path(path).resolve()
    if not file.is_file():
        raise ValueError(f"{path}: no such file (a Python file that defines STUDY)")
    if file.suffix != ".py":
        raise ValueError(f"{path}: not a Python file (.py) that defines STUDY")
    parts, folder = [file.stem], file.parent
    while (folder / "__init__.py").is_file():
        parts.insert(0, folder.name)
        folder = folder.parent
    if not any(Path(entry or ".").resolve() == folder for entry in sys.path):
        sys.path.insert(0, str(folder))
    name = ".".join(parts)
    module = importlib.import_module(name)
    found = Path(module.__file__ or "").resolve()
    if found != file:
        raise ValueError(f"{path} imports as the module {name!r}, which is {found}: rename one")
    return module


# --- running ---------------------------------------------------------------------------------


def run_regime(
    regime: Regime,
    results: str | Path,
    *,
    quiet: bool = True,
    backend: str = "inprocess",
    workers: int = 1,
    ray_address: str | None = None,
    command: Sequence[str] | None = None,
    rerun: Sequence[str] = (),
) -> dict[str, Any]:
    """Run (resume, extend) ``regime`` into ``results/<name>/``, pack it and write its report.

    Args:
        regime: the regime.
        results: the results directory.
        quiet: no progress bar.
        backend: the sweep's backend (:data:`~geoaac_gym.harness.backends.BACKENDS`).
        workers: worker processes of the pool backends.
        ray_address: the Ray cluster of ``backend="ray"``
            (:func:`~geoaac_gym.harness.backends.ray_address`).
        command: the command recorded in ``run.json``.
        rerun: methods to run again (after a fix to their rule): a label, or a base name for
            every configuration of it (:func:`rerun_labels`). Their episodes are dropped
            once (:func:`~geoaac_gym.harness.rundir.drop_methods`); an interrupted rerun
            resumes.

    Returns:
        ``{"regime", "episodes", "ran", "seconds", "report", "complete"}``. ``complete`` is
        ``True`` for a regime that was complete already (:func:`complete_episodes`): no file
        of it is rewritten, only a missing ``report/report.md`` is written.
    """
    from geoaac_gym.harness.report import write_report

    run_dir = Path(results) / regime.name
    spec = regime.spec()
    if rerun:
        drop_methods(run_dir, rerun_labels(spec.methods, rerun, regime.name))
    complete = complete_episodes(run_dir, spec)
    if complete is not None:
        finish_rerun(run_dir)
        report = run_dir / REPORT_DIR / "report.md"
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
    episodes, ran, seconds = _run_sweep(
        regime, spec, Path(results), quiet, backend, workers, command, ray_address=ray_address
    )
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


def _run_sweep(
    regime: Regime,
    spec: SweepSpec,
    results: Path,
    quiet: bool,
    backend: str,
    workers: int,
    command: Sequence[str] | None,
    *,
    ray_address: str | None = None,
) -> tuple[list[dict[str, Any]], int, float]:
    """Run ``regime``'s sweep into its unpacked folder; pack it and log its timing, also
    when interrupted. Returns (its episodes, episodes run now, wall seconds)."""
    from geoaac_gym.harness.sweep import run_sweep_with_bar

    run_dir = results / regime.name
    run_dir.mkdir(parents=True, exist_ok=True)
    unpack_episodes(run_dir)
    before = _count_lines(run_dir / EPISODES_FILE)
    started = time.time()
    episodes: list[dict[str, Any]] = []
    try:
        episodes = run_sweep_with_bar(
            spec,
            run_dir,
            quiet=quiet,
            backend=backend,
            workers=workers,
            ray_address=ray_address,
            block_size=regime.num_envs,
            command=command,
        )
    finally:
        seconds = time.time() - started
        ran = _count_lines(run_dir / EPISODES_FILE) - before
        pack_episodes(run_dir)
        if ran:  # a rerun that only rewrites the report is no timing
            _log_timing(results, regime.name, ran, seconds, backend, workers)
    return episodes, ran, seconds


def rerun_labels(methods: Sequence[str], names: Sequence[str], regime: str) -> list[str]:
    """The labels of ``methods`` that ``names`` ask to rerun: a label itself, or the name a
    selector is written with for all its configurations (``"geoaac"``: ``geoaac`` and
    ``geoaac[k_min=2]``, not ``geoaac-uncorrected``).

    >>> rerun_labels(["fixed-8", "ms", "ms[move_threshold=2.0]", "sa"], ["ms"], "r")
    ['ms', 'ms[move_threshold=2.0]']
    """
    from geoaac_gym.selectors import parse_selector_name

    chosen: list[str] = []
    for name in names:
        matched = [m for m in methods if m == name or parse_selector_name(m)[0] == name]
        if not matched:
            raise ValueError(
                f"--rerun {name}: regime {regime} has no method {name!r}; its methods are "
                f"{', '.join(methods)}"
            )
        chosen += [m for m in matched if m not in chosen]
    return chosen


def complete_episodes(run_dir: str | Path, spec: SweepSpec) -> int | None:
    """The number of episodes of ``run_dir`` if it holds the whole sweep ``spec``, packed;
    ``None`` if anything is left to do (the sweep then resumes, or says what is wrong).

    Complete: no ``episodes.jsonl``, ``run.json`` of ``spec`` and its checkpoint, and
    ``episodes.jsonl.gz`` with exactly the keys ``(task, method, episode)`` of ``spec``.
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


def write_summary(study: Study, results: str | Path | None = None) -> Path:
    """Write ``summary.json`` (the :func:`regime_summary` of every regime with episodes in
    ``results``, default ``study.results``) and ``summary.md`` (the study's template of those
    rows); a file that holds its text already is not rewritten. Returns ``summary.md``'s path.
    """
    results = Path(study.results if results is None else results)
    rows = []
    for name, regime in study.regimes.items():
        run_dir = results / name
        if run_dir.is_dir():
            summary = regime_summary(run_dir, regime)
            if summary is not None:
                rows.append(summary)
    _write_if_changed(results / SUMMARY_JSON, json.dumps(rows, indent=1) + "\n")
    path = results / SUMMARY_FILE
    _write_if_changed(path, study.render_summary(study, rows))
    return path


def regime_summary(run_dir: Path, regime: Regime) -> dict[str, Any] | None:
    """One regime's summary row; ``None`` when ``run_dir`` holds no episodes.

    Per method: mean success over tasks, the pooled paired test against the reference, cost
    (inferences, policy samples, policy seconds per episode) and kind; per regime: its best
    fixed horizon and the :func:`~geoaac_gym.harness.report.baseline_comparisons` tests.
    """
    from geoaac_gym.harness.report import (
        POOLED,
        baseline_comparisons,
        load_episodes,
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
    methods = {
        method: _method_row(
            method,
            s,
            table["overall"][method],
            expected,
            positions.get(method, {}),
            tests.get(method, {}),
        )
        for method, s in summaries.items()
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


def _method_row(
    method: str,
    summary: dict[str, Any],
    overall: dict[str, Any],
    expected: int,
    position: dict[str, Any],
    test: dict[str, Any],
) -> dict[str, Any]:
    """One method's entry of :func:`regime_summary`."""
    from geoaac_gym.harness.report import method_kind

    return {
        "kind": method_kind(method),
        "mean_success": overall["rate"],
        "episodes": summary["episodes"],
        "complete": summary["episodes"] >= expected,
        "inferences_per_episode": summary["mean_inferences"],
        "samples_per_decision": summary["samples_per_decision"],
        "samples_per_episode": summary["mean_samples"],
        "policy_seconds_per_episode": summary["mean_policy_seconds"],
        "policy_seconds_episodes": summary["policy_seconds_episodes"],
        "mean_horizon": summary["mean_horizon"],
        "position": position.get("position"),
        "rival": position.get("rival"),
        "wins": test.get("wins"),
        "losses": test.get("losses"),
        "p_value": test.get("p_value"),
    }


def _json_safe(row: dict[str, Any]) -> dict[str, Any]:
    """A row with NaN (a test without pairs) as ``None``: ``summary.json`` stays strict JSON."""
    return {k: None if isinstance(v, float) and v != v else v for k, v in row.items()}


def _write_if_changed(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` unless it holds it already (a committed file stays as is)."""
    try:
        if path.read_text(encoding="utf-8") == text:
            return
    except (OSError, UnicodeDecodeError):
        pass
    atomic_write_text(path, text)
