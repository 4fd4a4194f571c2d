"""Model checkpoints of the torch flow-matching policies: safetensors weights plus a JSON config.

A model checkpoint is a directory::

    DIR/
      config.json        format marker, policy type, model config, free metadata, and the
                         name, sha256 and tensor list (dtype, shape) of the weights file
      model.safetensors  the state dict

written by :func:`save_checkpoint` and read by :func:`load_checkpoint`. Nothing is ever
unpickled; an interrupted save never leaves a mix that loads (the sha256 in ``config.json``
pins its weights); every problem with a file raises a :class:`CheckpointError` (a
``ValueError``) naming the file and what is wrong. The state that resumes training is
:mod:`geoaac_gym.policies.training_state`, whose two functions are re-exported here.

Example:

>>> import tempfile, torch
>>> d = tempfile.mkdtemp()
>>> _ = save_checkpoint(d, {"w": torch.ones(2, 3)}, policy_type="flow", config={"width": 3})
>>> state, config, metadata = load_checkpoint(d, policy_type="flow")
>>> state["w"].shape, config, metadata
(torch.Size([2, 3]), {'width': 3}, {})
>>> try:
...     load_checkpoint("/nonexistent/ckpt")
... except CheckpointError as err:
...     print(err)
checkpoint directory /nonexistent/ckpt does not exist
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.policies.serialization import (
    CheckpointError,
    dtype_name,
    listing,
    prepare_tensors,
    read_json,
    read_pinned_tensors,
    serialize_tensors,
    to_json,
    write_pinned_pair,
)
from geoaac_gym.policies.training_state import (
    TRAINING_STATE_FORMAT,
    TRAINING_STATE_FORMAT_VERSION,
    load_training_state,
    save_training_state,
)

if TYPE_CHECKING:  # torch is imported lazily so that importing this module stays cheap
    import torch

__all__ = [
    "CONFIG_FILE",
    "FORMAT",
    "FORMAT_VERSION",
    "SUPPORTED_FORMAT_VERSIONS",
    "TRAINING_STATE_FORMAT",
    "TRAINING_STATE_FORMAT_VERSION",
    "WEIGHTS_FILE",
    "CheckpointError",
    "check_state_dict",
    "load_checkpoint",
    "load_training_state",
    "read_checkpoint_config",
    "save_checkpoint",
    "save_training_state",
]

#: The ``format`` marker of ``config.json``.
FORMAT = "geoaac-gym-policy"
#: The ``format_version`` that :func:`save_checkpoint` writes.
FORMAT_VERSION = 1
#: The versions that :func:`load_checkpoint` reads.
SUPPORTED_FORMAT_VERSIONS = (1,)
#: The file names inside a checkpoint directory.
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"

_SHA256_RE = re.compile(r"[0-9a-f]{64}")


def save_checkpoint(
    directory: str | os.PathLike[str],
    state_dict: Mapping[str, torch.Tensor],
    *,
    policy_type: str,
    config: Mapping[str, Any],
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write a model checkpoint (``config.json`` + ``model.safetensors``) to ``directory``.

    ``state_dict`` is typically ``model.state_dict()``: tensors are detached, moved to the
    CPU and made contiguous; tensors that share storage (tied weights) are saved as separate
    copies. ``config`` (what rebuilds the model) and ``metadata`` (free: training command,
    seed, data, results) must be plain JSON: dicts with str keys, lists, str, finite floats,
    ints, bools and None; anything else, NumPy values included, raises a
    :class:`CheckpointError` naming its key path. Tuples are stored as (and load as) lists.

    The directory is created if needed; an existing checkpoint in it is overwritten (a crash
    midway leaves a directory reported as incomplete, never a config of other weights).
    Nothing on disk changes if serialisation fails. Returns the directory.

    >>> import tempfile, torch
    >>> d = save_checkpoint(tempfile.mkdtemp(), torch.nn.Linear(2, 1).state_dict(),
    ...                     policy_type="linear", config={"in": 2, "out": 1},
    ...                     metadata={"seed": 0})
    >>> sorted(p.name for p in d.iterdir())
    ['config.json', 'model.safetensors']
    """
    directory = Path(directory)
    if not isinstance(policy_type, str) or not policy_type:
        raise CheckpointError(
            f"{directory}: policy_type must be a non-empty str, got {policy_type!r}"
        )
    if not isinstance(config, Mapping):
        raise CheckpointError(f"{directory}: config must be a mapping, got {type(config).__name__}")
    metadata = {} if metadata is None else metadata
    if not isinstance(metadata, Mapping):
        raise CheckpointError(
            f"{directory}: metadata must be a mapping or None, got {type(metadata).__name__}"
        )
    config = to_json(config, "config")
    metadata = to_json(metadata, "metadata")
    if not isinstance(state_dict, Mapping):
        raise CheckpointError(
            f"{directory}: state_dict must be a mapping, got {type(state_dict).__name__}"
        )

    # Serialise everything in memory first: a failure here leaves the old checkpoint intact.
    tensors = prepare_tensors(state_dict, str(directory / WEIGHTS_FILE))
    blob = serialize_tensors(tensors, {"format": "pt"}, str(directory / WEIGHTS_FILE))
    document = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "policy_type": policy_type,
        "config": config,
        "metadata": metadata,
        "weights": {
            "file": WEIGHTS_FILE,
            "sha256": hashlib.sha256(blob).hexdigest(),
            "tensors": {
                name: {"dtype": dtype_name(t.dtype), "shape": list(t.shape)}
                for name, t in tensors.items()
            },
        },
    }
    text = json.dumps(document, indent=2, allow_nan=False, ensure_ascii=False) + "\n"

    write_pinned_pair(directory, blob, WEIGHTS_FILE, text, CONFIG_FILE)
    return directory


def read_checkpoint_config(
    directory: str | os.PathLike[str], *, policy_type: str | None = None
) -> dict[str, Any]:
    """Read and validate the ``config.json`` of a checkpoint, without touching the weights.

    Returns the whole document (``format``, ``format_version``, ``policy_type``, ``config``,
    ``metadata``, ``weights``), e.g. to pick or build the model class before loading. Checks
    that both files exist, that the JSON is valid and of a supported format version, and
    that ``policy_type`` matches if given; raises :class:`CheckpointError` otherwise.

    >>> import tempfile, torch
    >>> d = save_checkpoint(tempfile.mkdtemp(), {}, policy_type="flow", config={"k": 1})
    >>> read_checkpoint_config(d)["policy_type"]
    'flow'
    """
    directory = Path(directory)
    if not directory.exists():
        raise CheckpointError(f"checkpoint directory {directory} does not exist")
    if not directory.is_dir():
        raise CheckpointError(f"checkpoint path {directory} is not a directory")
    missing = [name for name in (CONFIG_FILE, WEIGHTS_FILE) if not (directory / name).is_file()]
    if missing:
        raise CheckpointError(
            f"checkpoint directory {directory} is incomplete: missing {' and '.join(missing)}"
            " (an interrupted save, or not a checkpoint directory?)"
        )
    config_path = directory / CONFIG_FILE
    document = read_json(config_path)
    if not isinstance(document, dict):
        raise CheckpointError(
            f"{config_path}: expected a JSON object, found {type(document).__name__}"
        )
    found_format = document.get("format")
    if found_format != FORMAT:
        raise CheckpointError(
            f"{config_path} is not a geoaac-gym policy checkpoint: format is {found_format!r}, "
            f"expected {FORMAT!r}"
        )
    version = document.get("format_version")
    if isinstance(version, bool) or version not in SUPPORTED_FORMAT_VERSIONS:
        supported = ", ".join(map(str, SUPPORTED_FORMAT_VERSIONS))
        raise CheckpointError(
            f"{config_path}: format_version {version!r} is not supported (supported: "
            f"{supported}); it may have been written by a newer geoaac-gym"
        )
    found_type = document.get("policy_type")
    if not isinstance(found_type, str):
        raise CheckpointError(f"{config_path}: policy_type must be a str, found {found_type!r}")
    if policy_type is not None and found_type != policy_type:
        raise CheckpointError(
            f"{config_path}: the checkpoint holds a {found_type!r} policy, expected {policy_type!r}"
        )
    for key in ("config", "metadata", "weights"):
        if not isinstance(document.get(key), dict):
            raise CheckpointError(
                f"{config_path}: {key!r} must be a JSON object, found {document.get(key)!r:.80}"
            )
    _check_weights_entry(document["weights"], config_path)
    return document


def _check_weights_entry(weights: dict[str, Any], config_path: Path) -> None:
    """Check the ``weights`` object of ``config_path``: the file name, the sha256 and the
    ``{"dtype": str, "shape": [int, ...]}`` of every listed tensor."""
    if weights.get("file") != WEIGHTS_FILE:
        raise CheckpointError(
            f"{config_path}: weights.file is {weights.get('file')!r}, expected {WEIGHTS_FILE!r}"
        )
    sha = weights.get("sha256")
    if not isinstance(sha, str) or not _SHA256_RE.fullmatch(sha):
        raise CheckpointError(
            f"{config_path}: weights.sha256 must be 64 lowercase hex digits, found {sha!r:.80}"
        )
    listed = weights.get("tensors")
    if not isinstance(listed, dict):
        raise CheckpointError(f"{config_path}: weights.tensors must be a JSON object")
    for name, spec in listed.items():
        shape = spec.get("shape") if isinstance(spec, dict) else None
        if (
            not isinstance(spec, dict)
            or not isinstance(spec.get("dtype"), str)
            or not isinstance(shape, list)
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)
        ):
            raise CheckpointError(
                f"{config_path}: weights.tensors[{name!r}] must be "
                f'{{"dtype": str, "shape": [int, ...]}}, found {spec!r:.80}'
            )


def load_checkpoint(
    directory: str | os.PathLike[str],
    *,
    policy_type: str | None = None,
    device: str | torch.device = "cpu",
) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`: ``(state_dict, config, metadata)``.

    Raises :class:`CheckpointError` naming the file when anything is off: a missing file,
    invalid JSON, another ``format``, an unsupported ``format_version``, another
    ``policy_type`` (if given), a sha256 of ``model.safetensors`` other than the recorded one,
    an invalid safetensors file, or tensor names, dtypes or shapes other than those listed in
    ``config.json``. Never unpickles. Tensors are in the saved order, on ``device``; check
    them against a model with :func:`check_state_dict`.

    >>> import tempfile, torch
    >>> model = torch.nn.Linear(2, 1)
    >>> d = save_checkpoint(tempfile.mkdtemp(), model.state_dict(), policy_type="linear",
    ...                     config={"in": 2})
    >>> state, config, _ = load_checkpoint(d, policy_type="linear")
    >>> check_state_dict(model.state_dict(), state, source=str(d))
    >>> model.load_state_dict(state)
    <All keys matched successfully>
    """
    document = read_checkpoint_config(directory, policy_type=policy_type)
    directory = Path(directory)
    weights_path = directory / WEIGHTS_FILE
    # Read once: the same buffer is hashed and parsed.
    tensors = read_pinned_tensors(weights_path, document["weights"]["sha256"], CONFIG_FILE)

    listed: dict[str, dict[str, Any]] = document["weights"]["tensors"]
    problems = []
    absent = [name for name in listed if name not in tensors]
    extra = [name for name in tensors if name not in listed]
    if absent:
        problems.append(f"listed in {CONFIG_FILE} but absent from the file: {listing(absent)}")
    if extra:
        problems.append(f"in the file but not listed in {CONFIG_FILE}: {listing(sorted(extra))}")
    for name, spec in listed.items():
        t = tensors.get(name)
        if t is None:
            continue
        if (dtype_name(t.dtype), list(t.shape)) != (spec["dtype"], spec["shape"]):
            problems.append(
                f"{name}: {CONFIG_FILE} lists {spec['dtype']} {spec['shape']}, the file has "
                f"{dtype_name(t.dtype)} {list(t.shape)}"
            )
    if problems:
        raise CheckpointError(
            f"{weights_path} does not match the tensor list in {CONFIG_FILE}: "
            + "; ".join(problems)
        )
    # Moved after validation so that a device problem is not reported as a corrupt file.
    state = {name: tensors[name].to(device) for name in listed}
    return state, document["config"], document["metadata"]


def check_state_dict(
    expected: Mapping[str, torch.Tensor], loaded: Mapping[str, torch.Tensor], *, source: str
) -> None:
    """Raise :class:`CheckpointError` unless ``loaded`` has the keys and shapes of ``expected``.

    ``expected`` is the state dict of the model about to receive the weights (built from
    some config), ``loaded`` the one from the checkpoint ``source``. The message lists the
    missing keys, the unexpected keys and every shape mismatch (``name: expected (a, b) vs
    found (c, d)``): the usual symptom of loading a checkpoint into a model built from a
    different config. Dtypes are not compared (``load_state_dict`` casts).

    >>> import torch
    >>> try:
    ...     check_state_dict({"w": torch.zeros(2, 3)}, {"w": torch.zeros(3, 3)}, source="ckpt/")
    ... except CheckpointError as err:
    ...     print(err)
    ckpt/ does not fit the model: shape mismatches: w: expected (2, 3) vs found (3, 3)
    """
    missing = [name for name in expected if name not in loaded]
    unexpected = [name for name in loaded if name not in expected]
    mismatched = []
    for name, t in expected.items():
        if name in loaded and tuple(t.shape) != tuple(loaded[name].shape):
            mismatched.append(
                f"{name}: expected {tuple(t.shape)} vs found {tuple(loaded[name].shape)}"
            )
    problems = []
    if missing:
        problems.append(f"missing keys: {listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {listing(unexpected)}")
    if mismatched:
        problems.append(f"shape mismatches: {listing(mismatched)}")
    if problems:
        raise CheckpointError(f"{source} does not fit the model: " + "; ".join(problems))
