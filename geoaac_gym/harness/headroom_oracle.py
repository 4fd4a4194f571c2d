"""The oracle reference of a headroom run: a privileged, greedy horizon rule that branches at
every decision (``docs/headroom.md``).

At each decision of an episode the oracle does what :mod:`geoaac_gym.harness.headroom` does at
a sampled one: it saves the exact state (:func:`geoaac_gym.snapshot`), runs every candidate
horizon on the decision's prediction and the base rule after it, ``K`` times with common random
numbers (:func:`~geoaac_gym.harness.headroom_branching.continuation_rng` of the episode seed,
the decision and k), and estimates ``Q(s, h)``. It then restores the state, runs the horizon
of highest estimated Q (:func:`~geoaac_gym.harness.headroom_analysis.oracle_choice`: a tie
keeps the base rule's own step if the base is among the best, else takes the smallest horizon
among them) and goes on the same way to the episode's end, with the episode's own noise. Its
success is the ceiling a per-decision horizon rule could reach with this policy, up to the
noise of the K-continuation estimates. It reads the simulator's future: it is a privileged
reference, not a strategy.

Layout in the output directory (beside the branching's files)::

    OUT/
      oracle.json            the settings (task, policy, base, candidates, episodes, K, seed,
                             limit), the policy's fingerprint, versions, commit, commands, times
      oracle.jsonl           one JSON object per episode, appended, flushed and fsync-ed: a
                             function of the settings alone
      oracle_timings.jsonl   the wall seconds of each episode

An episode is keyed by ``(task, "oracle", episode)``. Rerunning resumes (the episodes done are
skipped, more ``episodes`` extend the run, any other changed setting is refused,
``overwrite=True`` starts over); an interrupted episode is run again whole.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from geoaac_gym.harness.headroom import (
    ORACLE_FILES,
    ORACLE_KEY_FIELDS,
    REPORT_FILE,
    HeadroomConfig,
    finish_run,
    load_policy,
    open_run,
    read_oracle,
    report_text,
)
from geoaac_gym.harness.headroom_analysis import oracle_choice
from geoaac_gym.harness.headroom_branching import EpisodeRun, TaskBrancher
from geoaac_gym.harness.headroom_features import json_value
from geoaac_gym.harness.rundir import EpisodeLog, episode_key, locked
from geoaac_gym.policies.base import ChunkPolicy
from geoaac_gym.seeding import episode_seed, policy_rng
from geoaac_gym.types import Decision
from geoaac_gym.utils.io_utils import atomic_write_text
from geoaac_gym.utils.progress import Progress
from geoaac_gym.utils.resume import say_resuming

__all__ = [
    "ORACLE_METHOD",
    "ORACLE_SETTINGS",
    "OracleBrancher",
    "OracleEpisode",
    "oracle_record",
    "oracle_settings",
    "run_oracle",
]

#: The ``method`` of an oracle record.
ORACLE_METHOD = "oracle"
#: The settings of :class:`~geoaac_gym.harness.headroom.HeadroomConfig` an oracle run depends on.
ORACLE_SETTINGS = (
    "task",
    "policy",
    "base",
    "candidates",
    "episodes",
    "continuations",
    "seed",
    "max_episode_steps",
)


def oracle_settings(config: HeadroomConfig) -> dict[str, Any]:
    """What an oracle run's records depend on: :data:`ORACLE_SETTINGS` of ``config``."""
    settings = config.settings()
    return {name: settings[name] for name in ORACLE_SETTINGS}


@dataclasses.dataclass(frozen=True)
class OracleEpisode:
    """An episode run by the oracle.

    ``chosen[i]``: the horizon decision i ran; ``base_horizons[i]``: the base rule's own there
    (as run); ``q_values[i]``: Q of each candidate there (estimated from K continuations),
    ``q_base[i]``: the base's; ``runs``, ``run_env_steps``: the continuations run and their
    control steps.
    """

    success: bool
    env_steps: int
    horizons: tuple[int, ...]
    chosen: tuple[int, ...]
    base_horizons: tuple[int, ...]
    q_values: tuple[tuple[float, ...], ...]
    q_base: tuple[float, ...]
    runs: int
    run_env_steps: int


class OracleBrancher(TaskBrancher):
    """A :class:`~geoaac_gym.harness.headroom_branching.TaskBrancher` that runs whole episodes
    with the oracle (see the module)."""

    def oracle_episode(
        self, reset_seed: int, candidates: Sequence[int], continuations: int
    ) -> OracleEpisode:
        """Run the episode reset with ``reset_seed`` with the oracle over ``candidates``,
        ``continuations`` (K) per candidate at every decision."""
        env, rng = self.env, policy_rng(reset_seed)
        obs = self.reset(reset_seed)
        chosen: list[int] = []
        base_horizons: list[int] = []
        q_values: list[tuple[float, ...]] = []
        q_base: list[float] = []
        runs = run_steps = steps = 0
        horizons: tuple[int, ...] = ()
        while True:
            pred = self.predict(obs, rng)
            found = self._branch(reset_seed, len(chosen), pred, rng, candidates, continuations, {})
            horizons = found.horizons
            runs, run_steps = runs + found.runs, run_steps + found.env_steps
            successes = [sum(row) for row in found.outcomes]
            pick = oracle_choice(successes, found.horizons, sum(found.base_outcomes))
            step = env.step(pred) if pick is None else env.step_with_decision(pred, Decision(pick))
            obs, _, terminated, truncated, info = step
            steps += int(info["env_steps"])
            chosen.append(int(info["horizon"]))
            base_horizons.append(found.base_horizon)
            q_values.append(tuple(s / continuations for s in successes))
            q_base.append(sum(found.base_outcomes) / continuations)
            if info.get("success") or terminated or truncated:
                break
        return OracleEpisode(
            success=bool(info.get("success")),
            env_steps=steps,
            horizons=horizons,
            chosen=tuple(chosen),
            base_horizons=tuple(base_horizons),
            q_values=tuple(q_values),
            q_base=tuple(q_base),
            runs=runs,
            run_env_steps=run_steps,
        )


def oracle_record(
    config: HeadroomConfig, task: str, episode: int, base_run: EpisodeRun, found: OracleEpisode
) -> dict[str, Any]:
    """The JSON record of one oracle episode (see ``docs/headroom.md`` for its fields)."""
    return {
        "task": task,
        "method": ORACLE_METHOD,
        "episode": episode,
        "seed": episode_seed(config.seed, episode),
        "base": config.base,
        "candidates": list(config.candidates),
        "horizons": list(found.horizons),
        "continuations": config.continuations,
        "success": found.success,
        "decisions": len(found.chosen),
        "env_steps": found.env_steps,
        "base_success": base_run.success,
        "base_decisions": base_run.decisions,
        "base_env_steps": base_run.env_steps,
        "chosen": list(found.chosen),
        "base_horizons": list(found.base_horizons),
        "q_values": json_value(found.q_values),
        "q_base": json_value(found.q_base),
        "runs": found.runs,
        "run_env_steps": found.run_env_steps,
    }


def run_oracle(
    config: HeadroomConfig,
    *,
    policy: ChunkPolicy | None = None,
    overwrite: bool = False,
    quiet: bool = False,
    command: Sequence[str] | None = None,
    on_record: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run (or resume, or extend) the oracle on ``config.episodes`` episodes of each task into
    ``config.out`` (``decisions`` and ``num_samples`` play no part); returns every oracle
    record of the directory and rewrites its report.

    Args:
        config: what to run.
        policy: the policy itself (default: loaded from ``config.policy``, whose fingerprint
            a resumed run must match).
        overwrite: delete the oracle records and timings of an earlier run first.
        quiet: no progress bar (the resume line is still printed).
        command: the command recorded in the settings file (default ``sys.argv``).
        on_record: called with each new record, after it is written.

    Raises:
        ValueError: the directory holds an oracle run of other settings (unless ``overwrite``).
    """
    policy, sha = load_policy(config, policy)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    records_path = out / ORACLE_FILES.records
    with locked(out):
        wanted = oracle_settings(config)
        settings = open_run(out, ORACLE_FILES, config, sha, overwrite, command, wanted)
        done = {episode_key(r) for r in read_oracle(records_path, repair=True)}
        total = len(config.tasks) * config.episodes
        try:
            with Progress(total, "oracle", unit="episode", enabled=not quiet) as bar:
                bar.resume(sum(1 for key in done if key[2] < config.episodes))
                say_resuming(bar)
                with (
                    EpisodeLog(records_path) as log,
                    EpisodeLog(out / ORACLE_FILES.timings) as timings,
                ):
                    for record, seconds in _oracle_records(config, policy, done):
                        log.write([record])
                        key = {name: record[name] for name in ORACLE_KEY_FIELDS}
                        timings.write([{**key, "seconds": seconds}])
                        done.add(episode_key(record))
                        bar.update()
                        if on_record is not None:
                            on_record(record)
        finally:
            finish_run(out, ORACLE_FILES, settings, len(done))
    atomic_write_text(out / REPORT_FILE, report_text(out))
    return read_oracle(records_path)


def _oracle_records(
    config: HeadroomConfig, policy: ChunkPolicy, done: set[tuple[str, str, int]]
) -> Iterator[tuple[dict[str, Any], float]]:
    """The new oracle records of ``config``'s tasks (with the wall seconds of each), one by one
    as each episode ends."""
    for task in config.tasks:
        todo = [i for i in range(config.episodes) if (task, ORACLE_METHOD, i) not in done]
        if not todo:
            continue
        brancher = OracleBrancher(policy, task, config.base, 0, config.max_episode_steps)
        try:
            for episode in todo:
                started, seed = time.perf_counter(), episode_seed(config.seed, episode)
                base_run = brancher.count(seed)
                found = brancher.oracle_episode(seed, config.candidates, config.continuations)
                record = oracle_record(config, task, episode, base_run, found)
                yield record, round(time.perf_counter() - started, 3)
        finally:
            brancher.close()
