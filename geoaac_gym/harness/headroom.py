"""Counterfactual headroom of a base horizon rule: how much success a better choice of the
horizon at single decisions could add (``docs/headroom.md``).

On episodes run with the base rule, at decisions drawn uniformly from each episode
(:func:`~geoaac_gym.harness.headroom_branching.branch_points`), the state is saved and every
candidate horizon is run on the decision's prediction, then the base rule to the end of the
episode, ``K`` times with common random numbers: ``Q(s, h) = P(success | h now, base rule
after)`` for each candidate. The records, one JSON line per decision, hold the outcomes of the
continuations and the strategies' features at the decision; the analysis
(:mod:`geoaac_gym.harness.headroom_analysis`) reads them.

Layout of the output directory::

    OUT/
      headroom.json      (SETTINGS_FILE) the settings, the policy's fingerprint, versions,
                         git commit, the commands, started/updated times
      decisions.jsonl    (DECISIONS_FILE) one JSON object per branched decision, appended,
                         flushed and fsync-ed as it is done: a function of the settings alone
      timings.jsonl      (TIMINGS_FILE) the wall seconds of each decision's branching
      report.md          (REPORT_FILE) the headroom table of the decisions, and the oracle's
                         success next to the base rule's where OUT holds an oracle run
      oracle.json, oracle.jsonl, oracle_timings.jsonl
                         the oracle reference's run (ORACLE_FILES, :mod:`.headroom_oracle`)

A decision is keyed by ``(task, episode, decision)``. Rerunning resumes: the decisions done are
skipped (it says so in one line), more ``episodes`` or ``decisions`` extend the run; any other
changed setting is refused (``overwrite=True`` starts over). Episode ``i`` is reset with
``episode_seed(seed, i)`` and replayed with ``policy_rng`` of that seed, as
:func:`~geoaac_gym.harness.evaluation.evaluate` runs it: with the evaluation's run seed the
branched episodes are the study's episodes of the base rule.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.headroom_branching import (
    Branches,
    EpisodeRun,
    TaskBrancher,
    branch_points,
)
from geoaac_gym.harness.headroom_features import json_value
from geoaac_gym.harness.headroom_records import (
    DECISIONS_FILE,
    KEY_FIELDS,
    Key,
    decision_key,
    decisions_path,
    read_decisions,
)
from geoaac_gym.harness.rundir import EpisodeLog, locked, read_episodes
from geoaac_gym.harness.sweep import check_policy_tasks
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.seeding import episode_seed
from geoaac_gym.tasks import SUITES, TaskName, task_spec
from geoaac_gym.utils.io_utils import atomic_write_text, write_json
from geoaac_gym.utils.progress import Progress
from geoaac_gym.utils.provenance import git_commit, versions
from geoaac_gym.utils.resume import changed_settings, say_resuming
from geoaac_gym.utils.validation import check_int

__all__ = [
    "DECISIONS_FILE",
    "DEFAULT_CANDIDATES",
    "EXTENDABLE",
    "HEADROOM_FILES",
    "ORACLE_FILES",
    "REPORT_FILE",
    "SETTINGS_FILE",
    "TIMINGS_FILE",
    "KEY_FIELDS",
    "ORACLE_KEY_FIELDS",
    "HeadroomConfig",
    "RunFiles",
    "decision_key",
    "decision_record",
    "decisions_path",
    "finish_run",
    "load_policy",
    "open_run",
    "read_decisions",
    "read_oracle",
    "report_text",
    "run_headroom",
]

SETTINGS_FILE = "headroom.json"
TIMINGS_FILE = "timings.jsonl"
REPORT_FILE = "report.md"
#: The candidate horizons of the issue's design.
DEFAULT_CANDIDATES = (1, 2, 4, 8, 12, 16)
#: Settings a rerun may change: more episodes or decisions extend the run in place.
EXTENDABLE = ("episodes", "decisions")


@dataclasses.dataclass(frozen=True)
class RunFiles:
    """The files of one kind of run in an output directory (:func:`open_run`).

    Attributes:
        settings: the settings file (JSON).
        records: the records file (JSONL, appended).
        timings: the wall seconds of each record (JSONL, appended).
        extendable: the settings a rerun may change (a larger value extends the run).
        kind: the run's name in messages (``"headroom run"``).
        done: the settings file's count of the records done.
    """

    settings: str
    records: str
    timings: str
    extendable: tuple[str, ...]
    kind: str
    done: str


#: The branching's files.
HEADROOM_FILES = RunFiles(
    SETTINGS_FILE, DECISIONS_FILE, TIMINGS_FILE, EXTENDABLE, "headroom run", "decisions_done"
)
#: The oracle reference's files (:mod:`geoaac_gym.harness.headroom_oracle`).
ORACLE_FILES = RunFiles(
    "oracle.json",
    "oracle.jsonl",
    "oracle_timings.jsonl",
    ("episodes",),
    "headroom oracle run",
    "episodes_done",
)
#: The fields of an oracle record's key (one record per episode).
ORACLE_KEY_FIELDS = ("task", "method", "episode")


@dataclasses.dataclass(frozen=True)
class HeadroomConfig:
    """What :func:`run_headroom` measures.

    Attributes:
        task: a task or a suite, with its suffixes (``"metaworld-mt10@delay-4"``).
        out: the output directory.
        policy: a bundled policy name or a checkpoint directory.
        base: the base rule, a selector name (``"fixed-8"``).
        candidates: the horizons tried at each decision (clamped by async latency).
        episodes: episodes per task; episode ``i`` is reset with ``episode_seed(seed, i)``.
        decisions: decisions branched per episode (fewer in an episode with fewer).
        continuations: K, the continuations of each candidate (common random numbers).
        seed: the run seed (the evaluation's, 1000, pairs the episodes with the study's).
        num_samples: N samples of the MS features (0: no MS features; else at least 2).
        max_episode_steps: the episode limit; ``None``: the task's.

    >>> HeadroomConfig("metaworld/reach-v3", "out", continuations=0)
    Traceback (most recent call last):
    ...
    ValueError: continuations must be an integer >= 1, got 0
    """

    task: str
    out: str
    policy: str = "metaworld-mt10"
    base: str = "fixed-8"
    candidates: tuple[int, ...] = DEFAULT_CANDIDATES
    episodes: int = 10
    decisions: int = 5
    continuations: int = 4
    seed: int = 1000
    num_samples: int = 20
    max_episode_steps: int | None = None

    def __post_init__(self) -> None:
        for name in ("task", "out", "policy", "base"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ValueError(f"{name} must be a non-empty string, got {value!r}")
        from geoaac_gym.policies.pretrained import policy_name
        from geoaac_gym.selectors import make_selector

        object.__setattr__(self, "policy", policy_name(self.policy))
        _task_names(self.task)  # a bad task or suite name fails here

        make_selector(self.base)  # a bad name fails here, before anything runs
        candidates = tuple(check_int(h, "candidates", 1) for h in self.candidates)
        if not candidates or len(set(candidates)) != len(candidates):
            raise ValueError(f"candidates must be distinct horizons, got {list(self.candidates)}")
        object.__setattr__(self, "candidates", candidates)
        check_int(self.episodes, "episodes", 1)
        check_int(self.decisions, "decisions", 1)
        check_int(self.continuations, "continuations", 1)
        check_int(self.seed, "seed", 0)
        if check_int(self.num_samples, "num_samples", 0) == 1:
            raise ValueError("num_samples must be 0 (no MS features) or >= 2, got 1")
        if self.max_episode_steps is not None:
            check_int(self.max_episode_steps, "max_episode_steps", 1)

    @property
    def tasks(self) -> tuple[str, ...]:
        """The task names: the suite's tasks (its suffixes carried to each), or the task."""
        return _task_names(self.task)

    def settings(self) -> dict[str, Any]:
        """What the records depend on: every field but ``out`` (lists for the tuples)."""
        data = dataclasses.asdict(self)
        del data["out"]
        data["candidates"] = list(self.candidates)
        return data


def _task_names(name: str) -> tuple[str, ...]:
    """The tasks of a task or suite name, its perturbations checked."""
    from geoaac_gym.envs.perturbations import parse_perturbation
    from geoaac_gym.envs.registry import suite_tasks

    parsed = TaskName.parse(name)
    if parsed.base in SUITES:
        return suite_tasks(name)
    task_spec(name)
    for perturbation in parsed.perturbations:
        parse_perturbation(perturbation)
    return (name,)


def decision_record(
    config: HeadroomConfig, task: str, episode: int, base_run: EpisodeRun, branches: Branches
) -> dict[str, Any]:
    """The JSON record of one branched decision (see ``docs/headroom.md`` for its fields)."""
    k = config.continuations
    outcomes = [[int(ok) for ok in row] for row in branches.outcomes]
    base_outcomes = [int(ok) for ok in branches.base_outcomes]
    return {
        "task": task,
        "episode": episode,
        "decision": branches.decision,
        "seed": episode_seed(config.seed, episode),
        "env_step": branches.env_step,
        "episode_decisions": base_run.decisions,
        "episode_success": base_run.success,
        "base": config.base,
        "base_horizon": branches.base_horizon,
        "candidates": list(config.candidates),
        "horizons": list(branches.horizons),
        "continuations": k,
        "q_values": [json_value(sum(row) / k) for row in outcomes],
        "q_base": json_value(sum(base_outcomes) / k),
        "outcomes": outcomes,
        "base_outcomes": base_outcomes,
        "features": branches.features,
        "runs": branches.runs,
        "run_env_steps": branches.env_steps,
    }


def run_headroom(
    config: HeadroomConfig,
    *,
    policy: ChunkPolicy | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    command: Sequence[str] | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume, or extend) the branching of ``config`` into ``config.out``; returns
    every decision record of the directory.

    Args:
        config: what to measure.
        policy: the policy itself (default: loaded from ``config.policy``, whose fingerprint
            a resumed run must match).
        overwrite: delete the decisions and timings of an earlier run first.
        quiet: no progress bar (the resume line is still printed).
        command: the command recorded in the settings file (default ``sys.argv``).
        on_record: called with each new record, after it is written.

    Raises:
        ValueError: the directory holds a run of other settings (unless ``overwrite``).
    """
    policy, sha = load_policy(config, policy)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    with locked(out):
        settings = open_run(out, HEADROOM_FILES, config, sha, overwrite, command)
        done = {decision_key(r): r for r in read_decisions(out / DECISIONS_FILE, repair=True)}
        try:
            _branch_all(config, policy, done, quiet, on_record)
        finally:
            finish_run(out, HEADROOM_FILES, settings, len(done))
    records = read_decisions(out / DECISIONS_FILE)
    atomic_write_text(out / REPORT_FILE, report_text(out))
    return records


def load_policy(
    config: HeadroomConfig, policy: ChunkPolicy | None
) -> tuple[ChunkPolicy, str | None]:
    """The policy of ``config`` and its fingerprint (``policy`` itself and ``None`` when
    given), checked against the tasks and the candidates."""
    sha = None
    if policy is None:
        from geoaac_gym.policies.pretrained import fingerprint, load

        policy, sha = load(config.policy), fingerprint(config.policy)
    check_policy_tasks(policy, config.tasks, config.policy)
    if max(config.candidates) > policy.chunk_size:
        raise ValueError(
            f"candidates must be at most the policy's chunk size H={policy.chunk_size}, got "
            f"{list(config.candidates)}"
        )
    return policy, sha


def read_oracle(path: str | Path, *, repair: bool = False) -> list[dict[str, Any]]:
    """The records of an oracle file (one per episode, keyed by task, method and episode),
    in file order; ``[]`` without a file. A torn last line is dropped (and cut out of the file
    with ``repair=True``)."""
    return read_episodes(path, duplicates="first", repair=repair, required=ORACLE_KEY_FIELDS)


def report_text(directory: str | Path) -> str:
    """The report of an output directory: the headroom table of its decisions, then the
    oracle's success next to the base rule's where it holds oracle records. A
    ``ValueError`` when it holds neither."""
    from geoaac_gym.harness.headroom_analysis import (
        markdown_table,
        oracle_summary,
        oracle_table,
        summarize,
    )

    directory = Path(directory)
    parts = []
    decisions = read_decisions(decisions_path(directory))
    if decisions:
        parts.append(markdown_table(summarize(decisions)))
    oracle = read_oracle(directory / ORACLE_FILES.records)
    if oracle:
        parts.append(oracle_table(oracle_summary(oracle)))
    if not parts:
        raise ValueError(
            f"{directory}: no {DECISIONS_FILE} (or .gz) and no {ORACLE_FILES.records} there"
        )
    return "\n".join(parts)


def _branch_all(
    config: HeadroomConfig,
    policy: ChunkPolicy,
    done: dict[Key, dict[str, Any]],
    quiet: bool,
    on_record: Callable[[dict[str, Any]], None] | None,
) -> None:
    """Branch the decisions of ``config`` not in ``done`` (which gains them), each written
    (and its seconds to the timings) as it is done."""
    out = Path(config.out)
    total = len(config.tasks) * config.episodes * config.decisions
    with Progress(total, "headroom", unit="decision", enabled=not quiet) as bar:
        bar.resume(sum(1 for key in done if key[1] < config.episodes))
        say_resuming(bar)
        with EpisodeLog(out / DECISIONS_FILE) as log, EpisodeLog(out / TIMINGS_FILE) as timings:
            for task in config.tasks:
                for record, seconds in _task_records(config, policy, task, done):
                    key = decision_key(record)
                    log.write([record])
                    timings.write([{**dict(zip(KEY_FIELDS, key, strict=True)), "seconds": seconds}])
                    done[key] = record
                    bar.update()
                    if on_record is not None:
                        on_record(record)


def _task_records(
    config: HeadroomConfig, policy: ChunkPolicy, task: str, done: dict[Key, dict[str, Any]]
) -> Iterator[tuple[dict[str, Any], float]]:
    """The new records of ``task``'s episodes (with the wall seconds of each), one by one as
    each decision is branched."""
    counts = {key[1]: r["episode_decisions"] for key, r in done.items() if key[0] == task}
    brancher: TaskBrancher | None = None
    try:
        for episode in range(config.episodes):
            seed = episode_seed(config.seed, episode)
            if episode in counts:
                chosen = branch_points(task, seed, counts[episode], config.decisions)
                if all((task, episode, d) in done for d in chosen):
                    continue
            if brancher is None:
                brancher = TaskBrancher(
                    policy, task, config.base, config.num_samples, config.max_episode_steps
                )
            base_run = brancher.count(seed)
            chosen = branch_points(task, seed, base_run.decisions, config.decisions)
            todo = [d for d in chosen if (task, episode, d) not in done]
            branches = brancher.branch_episode(seed, todo, config.candidates, config.continuations)
            for found in branches:
                yield (
                    decision_record(config, task, episode, base_run, found),
                    round(found.seconds, 3),
                )
    finally:
        if brancher is not None:
            brancher.close()


def open_run(
    out: Path,
    files: RunFiles,
    config: HeadroomConfig,
    sha: str | None,
    overwrite: bool,
    command: Sequence[str] | None,
    wanted: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The settings file's contents for this run of ``files`` (written now): an earlier run's,
    checked against ``wanted`` (default ``config.settings()``), or a fresh one
    (``overwrite`` deletes an earlier run's records and timings)."""
    path, records = out / files.settings, out / files.records
    earlier: dict[str, Any] | None = None
    if overwrite:
        for stale in (records, out / files.timings):
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()
    elif path.is_file():
        try:
            earlier = json.loads(path.read_text())
        except ValueError as exc:
            raise ValueError(f"{path} is not valid JSON ({exc}); rerun with --overwrite") from None
    elif records.exists():
        raise ValueError(f"{out} has {files.records} but no {files.settings}; pass --overwrite")
    wanted = config.settings() if wanted is None else wanted
    hint = "rerun with the same options to resume, or pass --overwrite, or choose another --out"
    if earlier is not None:
        fixed = files.extendable
        saved = {k: v for k, v in earlier.get("settings", {}).items() if k not in fixed}
        changes = changed_settings(saved, {k: v for k, v in wanted.items() if k not in fixed})
        if changes:
            raise ValueError(f"{out} holds a {files.kind} with other settings: {changes}; {hint}")
        if earlier.get("policy_sha256") not in (None, sha):
            raise ValueError(
                f"the checkpoint {config.policy!r} changed since {out} was started; {hint}"
            )
    started = _now() if earlier is None else earlier.get("started", _now())
    commands = [] if earlier is None else list(earlier.get("commands", []))
    settings = {
        "settings": wanted,
        "policy_sha256": sha,
        "commands": [*commands, list(sys.argv if command is None else command)],
        "versions": versions("torch"),
        "git": git_commit(),
        "started": started,
        "updated": _now(),
        files.done: None,
    }
    write_json(path, settings)
    return settings


def finish_run(out: Path, files: RunFiles, settings: dict[str, Any], done: int) -> None:
    """Write the settings file of ``files`` with its update time and ``done`` records."""
    settings["updated"], settings[files.done] = _now(), done
    write_json(out / files.settings, settings)


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")
