"""The episode records a report reads (:func:`load_episodes`), and the
:class:`~geoaac_gym.selectors.MethodSpec` of each method in them (:func:`method_specs`).

A record carries its method's typed fields
(:data:`~geoaac_gym.selectors.methods.RECORD_FIELDS`) or, if it has none, gets them from its
label (:func:`~geoaac_gym.selectors.describe_label`, once per label).

>>> specs = method_specs([{"method": "shuffled[of=ms]"}, {"method": "fixed-8"}])
>>> specs["shuffled[of=ms]"].control_of, specs["fixed-8"].fixed_horizon
('ms', 8)
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from geoaac_gym.harness.rundir import RUN_FILE, episodes_path, read_episodes
from geoaac_gym.selectors import MethodSpec, describe_label
from geoaac_gym.selectors.methods import RECORD_FIELDS

__all__ = [
    "REQUIRED",
    "label_spec",
    "label_specs",
    "load_episodes",
    "method_specs",
    "normalise_record",
    "record_spec",
    "run_transfers",
]

#: The keys every episode record of a report must have.
REQUIRED = ("task", "method", "episode", "success")


def load_episodes(run_dir_or_file: str | Path) -> list[dict[str, Any]]:
    """The episode records of a run: ``RUN_DIR``'s episodes file or a ``.jsonl`` (or
    ``.jsonl.gz``) file itself, each :func:`normalise_record`-ed.

    Read by :func:`~geoaac_gym.harness.rundir.read_episodes` with ``duplicates="last"`` (a key
    written twice keeps its last record, in the place of the first) and ``bad_lines="skip"``
    (a line that is not valid JSON is skipped with a warning). Unknown keys are kept.

    Raises:
        FileNotFoundError: no such directory or file.
        ValueError: a record lacks a required key or names its method by a label that does
            not parse, or the file holds no episode.
    """
    path = episodes_path(run_dir_or_file)
    if not path.is_file():
        raise FileNotFoundError(f"no episodes file: {path}")
    records = read_episodes(path, duplicates="last", bad_lines="skip", required=REQUIRED)
    if not records:
        raise ValueError(f"{path}: no episode records found")
    return [normalise_record(record) for record in records]


def normalise_record(record: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of an episode record with the types the report needs, and the method's fields
    (:data:`~geoaac_gym.selectors.methods.RECORD_FIELDS`) it lacks filled from its label.

    >>> r = normalise_record({"task": "t", "method": "ms", "episode": 0.0, "success": 1})
    >>> r["episode"], r["success"], r["method_kind"], r["samples_per_decision"]
    (0, True, 'adaptive', 20)
    """
    out = dict(record)
    out["task"] = str(record["task"])
    out["method"] = str(record["method"])
    out["episode"] = int(record["episode"])
    out["success"] = bool(record["success"])
    out["horizons"] = [int(h) for h in record.get("horizons") or []]
    out["inferences"] = int(record.get("inferences", len(out["horizons"])))
    if "length" in record:
        out["length"] = int(record["length"])
    missing = [key for key in RECORD_FIELDS if key not in record]
    if missing:
        fields = label_spec(out["method"]).record_fields()
        out.update((key, fields[key]) for key in missing)
    return out


@functools.cache
def label_spec(label: str) -> MethodSpec:
    """The spec of a method known by its label alone (records without the method's fields,
    a label a caller names): :func:`~geoaac_gym.selectors.describe_label`, once per label.

    Raises:
        ValueError: the label does not parse (``"geoaac[k_min=4"``).
    """
    return describe_label(label)


def record_spec(record: Mapping[str, Any]) -> MethodSpec:
    """The spec of a record's method: the fields it carries
    (:meth:`~geoaac_gym.selectors.MethodSpec.from_record`), else its label's
    (:func:`label_spec`)."""
    if all(key in record for key in RECORD_FIELDS):
        return MethodSpec.from_record(record)
    return label_spec(str(record["method"]))


def method_specs(episodes: Iterable[Mapping[str, Any]]) -> dict[str, MethodSpec]:
    """``{label: spec}`` of every method of ``episodes``, in order of first appearance: the
    spec of the method's first record (:func:`record_spec`)."""
    specs: dict[str, MethodSpec] = {}
    for record in episodes:
        label = str(record["method"])
        if label not in specs:
            specs[label] = record_spec(record)
    return specs


def label_specs(
    methods: Iterable[str], specs: Mapping[str, MethodSpec] | None = None
) -> dict[str, MethodSpec]:
    """The spec of each of ``methods``: the one ``specs`` (a run's :func:`method_specs`)
    holds, else its label's (:func:`label_spec`: for callers that hold labels only).

    >>> [s.kind.value for s in label_specs(["fixed-4", "learned[path=mt10]"]).values()]
    ['fixed', 'learned']
    """
    known = specs or {}
    return {m: known[m] if m in known else label_spec(m) for m in methods}


def run_transfers(run_dir: Path) -> dict[str, str]:
    """``{label: the policy it was trained on}`` of the learned rules the run in ``run_dir``
    ran on another policy (:func:`~geoaac_gym.harness.sweep_spec.learned_transfers` of the
    spec in its ``run.json``); ``{}`` without a readable spec."""
    from geoaac_gym.harness.sweep_spec import learned_transfers

    try:
        spec = json.loads((run_dir / RUN_FILE).read_text(encoding="utf-8"))["spec"]
        policy, selectors = str(spec["policy"]), [str(s) for s in spec["selectors"]]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    return learned_transfers(policy, selectors)
