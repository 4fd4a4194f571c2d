"""The state that resumes a training run, laid out as LeRobot does it.

A training state is a directory::

    DIR/
      training_state.json         format marker and version, step, the optimizer's param
                                  groups and non-tensor entries, RNG states as lists, free
                                  extras, and the sha256 of the tensors file
      training_state.safetensors  every tensor, flat: the optimizer's per-parameter state as
                                  ``optimizer.state.<param id>.<key>``, tensor RNG states
                                  (``torch.get_rng_state()``) as ``rng.<name>``

written by :func:`save_training_state` and read by :func:`load_training_state`, with the
primitives of :mod:`geoaac_gym.policies.serialization` (no pickle; tensors first, JSON last,
both atomic; a malformed file raises a :class:`~geoaac_gym.policies.serialization.CheckpointError`
naming it). What ``optimizer.load_state_dict`` needs comes back exactly: int parameter ids,
tuples such as ``betas``, a tensor or float ``step``, tensors bit for bit.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.policies.serialization import (
    CheckpointError,
    listing,
    prepare_tensors,
    read_json,
    read_pinned_tensors,
    serialize_tensors,
    to_json,
    write_pinned_pair,
)
from geoaac_gym.utils.validation import check_int

if TYPE_CHECKING:
    import torch

__all__ = [
    "TRAINING_STATE_FILE",
    "TRAINING_STATE_FORMAT",
    "TRAINING_STATE_FORMAT_VERSION",
    "TRAINING_TENSORS_FILE",
    "load_training_state",
    "save_training_state",
]

#: The marker and version of a training state, and its two files.
TRAINING_STATE_FORMAT = "geoaac-gym-training-state"
TRAINING_STATE_FORMAT_VERSION = 2
TRAINING_STATE_FILE = "training_state.json"
TRAINING_TENSORS_FILE = "training_state.safetensors"

_OPT_PREFIX = "optimizer.state."
_RNG_PREFIX = "rng."


def save_training_state(
    directory: str | os.PathLike[str],
    *,
    step: int,
    optimizer_state: Mapping[str, Any],
    rng_state: Mapping[str, Any] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write what resuming training needs to ``directory`` (created if needed).

    ``optimizer_state`` is ``optimizer.state_dict()`` (or ``{}``): its per-parameter tensors
    go to ``training_state.safetensors``, its param groups (tuples such as ``betas``
    remembered) and non-tensor entries (a float ``step``) to ``training_state.json``.
    ``rng_state`` maps names to RNG states: a tensor (``torch.get_rng_state()``) is stored as
    one, anything else (``np_rng.bit_generator.state``, ``random.getstate()``) as JSON, with
    arrays and tuples as lists. ``extra`` is free JSON (str keys; nan and inf allowed). The
    tensors are written first and the JSON, which pins their sha256, last; both atomically.

    >>> import os, tempfile, torch
    >>> opt = torch.optim.AdamW(torch.nn.Linear(2, 1).parameters())
    >>> d = save_training_state(os.path.join(tempfile.mkdtemp(), "state"), step=3,
    ...                         optimizer_state=opt.state_dict(),
    ...                         rng_state={"torch": torch.get_rng_state()})
    >>> state = load_training_state(d)
    >>> state["step"], sorted(state)
    (3, ['extra', 'optimizer_state', 'rng_state', 'step'])
    >>> opt.load_state_dict(state["optimizer_state"])
    """
    import torch

    directory = Path(directory)
    try:
        check_int(step, "step")
    except ValueError as err:
        raise CheckpointError(f"{directory}: {err}") from None
    if not isinstance(optimizer_state, Mapping) or set(optimizer_state) - {"state", "param_groups"}:
        raise CheckpointError(f"{directory}: optimizer_state must be an optimizer.state_dict()")
    tensors: dict[str, Any] = {}
    per_param = {}
    for pid, entries in optimizer_state.get("state", {}).items():
        if isinstance(pid, bool) or not isinstance(pid, int) or not isinstance(entries, Mapping):
            raise CheckpointError(f"{directory}: optimizer state {pid!r} is not int -> dict")
        where = f"optimizer_state['state'][{pid}]"
        tensors.update(
            {f"{_OPT_PREFIX}{pid}.{k}": v for k, v in entries.items() if torch.is_tensor(v)}
        )
        values = {k: v for k, v in entries.items() if not torch.is_tensor(v)}
        per_param[str(pid)] = {
            "keys": to_json(list(entries), where, lenient=True),
            "values": to_json(values, where, lenient=True),
        }
    groups = optimizer_state.get("param_groups", [])
    rng_state = dict(rng_state or {})
    tensors.update({_RNG_PREFIX + k: v for k, v in rng_state.items() if torch.is_tensor(v)})
    document = {
        "format": TRAINING_STATE_FORMAT,
        "format_version": TRAINING_STATE_FORMAT_VERSION,
        "step": int(step),
        "optimizer": {
            "state": per_param,
            "param_groups": to_json(groups, "optimizer_state['param_groups']", lenient=True),
            "tuple_keys": [[k for k, v in g.items() if isinstance(v, tuple)] for g in groups],
        },
        "rng": to_json(
            {k: v for k, v in rng_state.items() if not torch.is_tensor(v)},
            "rng_state",
            lenient=True,
        ),
        "extra": to_json(dict(extra or {}), "extra", lenient=True),
    }
    what = str(directory / TRAINING_TENSORS_FILE)
    blob = serialize_tensors(prepare_tensors(tensors, what), {"format": "pt"}, what)
    document["tensors"] = {
        "file": TRAINING_TENSORS_FILE,
        "sha256": hashlib.sha256(blob).hexdigest(),
    }
    text = json.dumps(document, indent=1) + "\n"
    write_pinned_pair(directory, blob, TRAINING_TENSORS_FILE, text, TRAINING_STATE_FILE)
    return directory


def _read_document(directory: Path) -> dict[str, Any]:
    """The ``training_state.json`` of ``directory``, checked for its format and version."""
    path = directory / TRAINING_STATE_FILE
    if directory.is_file():
        raise CheckpointError(
            f"{directory} is a file, not a training-state directory (format_version 1, from an "
            f"older geoaac-gym?); format_version {TRAINING_STATE_FORMAT_VERSION} is read: start over"
        )
    if not path.is_file():
        raise CheckpointError(f"training state file {path} does not exist")
    doc = read_json(path, allow_nan=True)
    found = doc.get("format") if isinstance(doc, dict) else doc
    if found != TRAINING_STATE_FORMAT:
        raise CheckpointError(
            f"{path} is not a geoaac-gym training state: format is {found!r:.80}, expected "
            f"{TRAINING_STATE_FORMAT!r}"
        )
    if doc.get("format_version") != TRAINING_STATE_FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: training-state format_version {doc.get('format_version')!r:.20} is not "
            f"supported (supported: {TRAINING_STATE_FORMAT_VERSION})"
        )
    return doc


def load_training_state(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a training state written by :func:`save_training_state`.

    Returns ``{"step", "optimizer_state", "rng_state", "extra"}``: the optimizer state as
    ``optimizer.load_state_dict`` takes it (int parameter ids, tuples as saved, tensors bit for
    bit on the CPU), the RNG states (tensors as tensors, the rest as JSON, which
    ``bit_generator.state = ...`` takes as is) and the extras. Raises :class:`CheckpointError`
    naming the file if it is missing, malformed, of another format version, or its tensors do
    not match the recorded sha256 and names.

    >>> import os, tempfile, numpy as np
    >>> rng = np.random.default_rng(0)
    >>> d = save_training_state(os.path.join(tempfile.mkdtemp(), "s"), step=0,
    ...                         optimizer_state={}, rng_state={"np": rng.bit_generator.state})
    >>> load_training_state(d)["rng_state"]["np"] == rng.bit_generator.state
    True
    """
    directory = Path(directory)
    path = directory / TRAINING_STATE_FILE
    doc = _read_document(directory)
    try:
        if not (isinstance(doc["step"], int) and doc["step"] >= 0):
            raise TypeError(f"step is {doc['step']!r}")
        tensors_path = directory / doc["tensors"]["file"]
        if doc["tensors"]["file"] != TRAINING_TENSORS_FILE:
            raise ValueError(f"tensors.file is {doc['tensors']['file']!r}")
        sha = doc["tensors"]["sha256"]
        optimizer, rng, extra = doc["optimizer"], dict(doc["rng"]), dict(doc["extra"])
        pairs = zip(optimizer["param_groups"], optimizer["tuple_keys"], strict=True)
        groups = [{k: tuple(v) if k in keys else v for k, v in g.items()} for g, keys in pairs]
        layout = {int(pid): (e["keys"], dict(e["values"])) for pid, e in optimizer["state"].items()}
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise CheckpointError(
            f"{path}: malformed training state: {type(err).__name__} {err}"
        ) from None
    if not tensors_path.is_file():
        raise CheckpointError(
            f"training state {directory} is incomplete: missing {tensors_path.name}"
        )
    tensors = read_pinned_tensors(tensors_path, sha, TRAINING_STATE_FILE)

    def take(name: str) -> torch.Tensor:
        if name not in tensors:
            raise CheckpointError(
                f"{directory}: malformed training state: tensor {name!r} is referenced but not "
                f"in {TRAINING_TENSORS_FILE}"
            )
        return tensors.pop(name)

    state = {
        pid: {k: values[k] if k in values else take(f"{_OPT_PREFIX}{pid}.{k}") for k in keys}
        for pid, (keys, values) in layout.items()
    }
    rng.update({n[len(_RNG_PREFIX) :]: take(n) for n in list(tensors) if n.startswith(_RNG_PREFIX)})
    if tensors:
        raise CheckpointError(
            f"{directory}: malformed training state: tensors not referenced: "
            f"{listing(sorted(tensors))}"
        )
    optimizer_state = {"state": state, "param_groups": groups} if groups or state else {}
    return {
        "step": doc["step"],
        "optimizer_state": optimizer_state,
        "rng_state": rng,
        "extra": extra,
    }
