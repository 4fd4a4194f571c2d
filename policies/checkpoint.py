"""Checkpoints of the torch flow-matching policies: safetensors weights plus a JSON config.

Nothing here ever unpickles: weights and training state are read with :mod:`safetensors`
(a JSON header plus raw tensor bytes) and everything else with :mod:`json`, so loading a file
from an untrusted source can fail but cannot execute code. Every problem with a file raises a
:class:`CheckpointError` (a :class:`ValueError`) that names the file and what is wrong.

A model checkpoint is a directory::

    DIR/
      config.json        format marker, policy type, model config, free metadata, and the
                         name, sha256 and tensor list (dtype, shape) of the weights file
      model.safetensors  the state dict

Written by :func:`save_checkpoint` and read by :func:`load_checkpoint`. Both files are
replaced atomically, weights first and ``config.json`` last, so an interrupted save leaves
either the old checkpoint or a directory that is reported as incomplete, never a mix that
loads silently (the sha256 in ``config.json`` pins the weights it belongs to).

The state needed to resume training (step, optimizer state, RNG states, extras) is one
safetensors file written by :func:`save_training_state`: its tensors hold the tensors of the
state and its string metadata header holds the nested structure as tagged JSON, so that
``torch.optim`` state dicts (int keys, tuples, tensor or float ``step``) and NumPy generator
states (128-bit ints, ``uint32`` arrays) come back exactly.

Example:

>>> import tempfile, torch
>>> d = tempfile.mkdtemp()
>>> _ = save_checkpoint(d, {"w": torch.ones(2, 3)}, policy_type="flow", config={"width": 3})
>>> state, config, metadata = load_checkpoint(d, policy_type="flow")
>>> state["w"].shape, config, metadata
(torch.Size([2, 3]), {'width': 3}, {})
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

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
    "atomic_write_bytes",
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
#: The marker and version of a training-state file (in its safetensors metadata header).
TRAINING_STATE_FORMAT = "geoaac-gym-training-state"
TRAINING_STATE_FORMAT_VERSION = 1

_SHA256_RE = re.compile(r"[0-9a-f]{64}")
# Metadata keys of the training-state header.
_TS_FORMAT_KEY = "geoaac_gym_format"
_TS_VERSION_KEY = "format_version"
_TS_STATE_KEY = "state"
_TS_SHA_KEY = "data_sha256"
# At most this many names are listed per kind of problem; the rest are counted.
_MAX_LISTED = 20


class CheckpointError(ValueError):
    """A checkpoint or training-state file is missing, malformed or does not match.

    The message names the file and what is wrong with it.

    >>> try:
    ...     load_checkpoint("/nonexistent/ckpt")
    ... except CheckpointError as err:
    ...     print(err)
    checkpoint directory /nonexistent/ckpt does not exist
    """


# --------------------------------------------------------------------------------------------
# Atomic writes


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically: readers see the old file or the new, never half.

    The bytes go to a temporary file in the same directory (``os.replace`` is atomic only
    within one file system), are flushed to disk, and the temporary file is renamed over
    ``path``. The parent directory must exist. Returns ``path`` as a :class:`~pathlib.Path`.

    >>> import tempfile, os
    >>> p = atomic_write_bytes(os.path.join(tempfile.mkdtemp(), "a.txt"), b"hello")
    >>> p.read_bytes()
    b'hello'
    """
    path = Path(path)
    parent = path.parent
    for _ in range(100):
        tmp = parent / f".{path.name}.{secrets.token_hex(8)}.tmp"
        try:
            # O_EXCL: never clobber someone else's file; mode 0o666 lets the umask decide,
            # as a plain open() would (tempfile.mkstemp would force 0o600).
            fd = os.open(
                tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666
            )
        except FileExistsError:
            continue
        break
    else:  # pragma: no cover - 100 collisions of 64 random bits
        raise FileExistsError(f"could not create a temporary file next to {path}")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_directory(parent)
    return path


def _fsync_directory(directory: Path) -> None:
    """Make a rename durable (POSIX); a no-op where directories cannot be opened (Windows)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# Validation helpers


def _check_json_value(value: Any, path: str, _open: frozenset[int] = frozenset()) -> None:
    """Raise a :class:`CheckpointError` naming ``path`` if ``value`` is not plain JSON.

    Stricter than :func:`json.dumps` on purpose: non-str keys (silently turned into strings),
    NaN/inf (not JSON) and NumPy/torch values would not come back as they went in.
    ``_open`` holds the ids of the containers being visited, to report cycles.
    """
    if value is None or isinstance(value, (bool, str)):
        return
    module = type(value).__module__.split(".")[0]
    if module in ("numpy", "torch"):
        # np.float64 subclasses float and would pass below; refuse every array library value
        # alike so that what is loaded is always what was saved.
        ndim = getattr(value, "ndim", None)
        how = "str(...)" if ndim is None else ".item()" if ndim == 0 else ".tolist()"
        raise CheckpointError(
            f"{path} is a {module}.{type(value).__name__}, which is not JSON; "
            f"convert it to a Python value first (e.g. with {how})"
        )
    if isinstance(value, (Mapping, list, tuple)):
        if id(value) in _open:
            raise CheckpointError(f"{path} contains itself (a reference cycle)")
        _open = _open | {id(value)}
    if isinstance(value, int):
        return
    if isinstance(value, float):
        if not math.isfinite(value):
            raise CheckpointError(
                f"{path} is {value!r}, which is not JSON; store None or a string instead"
            )
        return
    if isinstance(value, Mapping):
        for key, item in value.items():
            if not isinstance(key, str):
                raise CheckpointError(
                    f"{path} has the key {key!r} of type {type(key).__name__}; "
                    "JSON object keys must be str"
                )
            _check_json_value(item, f"{path}[{key!r}]", _open)
        return
    if isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            _check_json_value(item, f"{path}[{i}]", _open)
        return
    raise CheckpointError(
        f"{path} has type {type(value).__name__}, which is not JSON; use dict (str keys), "
        "list, str, int, float, bool or None"
    )


def _dtype_name(dtype: torch.dtype) -> str:
    """``torch.float32`` -> ``"float32"``."""
    return str(dtype).removeprefix("torch.")


def _listing(names: list[str]) -> str:
    """A bounded, readable list of names for an error message."""
    shown = ", ".join(names[:_MAX_LISTED])
    if len(names) > _MAX_LISTED:
        shown += f", ... ({len(names) - _MAX_LISTED} more)"
    return shown


def _prepare_tensors(tensors: Mapping[str, Any], what: str) -> dict[str, torch.Tensor]:
    """Detached, contiguous CPU tensors that safetensors accepts, in the given order.

    safetensors refuses tensors that share storage (tied weights, a tensor stored twice),
    so those are cloned; each name then gets its own copy on disk.
    """
    import torch

    out: dict[str, torch.Tensor] = {}
    for name, t in tensors.items():
        if not isinstance(name, str):
            raise CheckpointError(f"{what}: tensor name {name!r} is not a str")
        if name == "__metadata__":  # reserved by the safetensors header
            raise CheckpointError(f"{what}: the tensor name '__metadata__' is reserved")
        if not isinstance(t, torch.Tensor):
            raise CheckpointError(f"{what}: {name!r} is a {type(t).__name__}, not a torch.Tensor")
        if t.layout != torch.strided:
            raise CheckpointError(
                f"{what}: {name!r} has layout {t.layout}; only dense tensors can be saved"
            )
        out[name] = t.detach().to("cpu").contiguous()
    owners: dict[int, int] = {}
    for t in out.values():
        ptr = t.untyped_storage().data_ptr()
        owners[ptr] = owners.get(ptr, 0) + 1
    for name, t in out.items():
        if owners[t.untyped_storage().data_ptr()] > 1:
            out[name] = t.clone()
    return out


def _serialize_tensors(
    tensors: dict[str, torch.Tensor], metadata: dict[str, str], what: str
) -> bytes:
    from safetensors.torch import save

    try:
        return save(tensors, metadata=metadata)
    except Exception as err:  # e.g. a dtype safetensors cannot store
        raise CheckpointError(
            f"{what}: safetensors could not serialise the tensors: {err}"
        ) from err


def _deserialize_tensors(blob: bytes, source: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load

    try:
        return load(blob)
    except (SafetensorError, ValueError, TypeError, RuntimeError) as err:
        raise CheckpointError(
            f"{source} is not a valid safetensors file (truncated or not written by "
            f"safetensors?): {err}"
        ) from err


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"could not read {path}: {err}") from err


# --------------------------------------------------------------------------------------------
# Model checkpoints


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

    The directory is created if needed; an existing checkpoint in it is overwritten. Both
    files are replaced atomically, weights first and ``config.json`` last; an old
    ``config.json`` is removed before the new weights go in, so that a crash in between
    leaves a directory reported as incomplete rather than a config that describes other
    weights. Nothing on disk changes if serialisation fails. Returns the directory.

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
    _check_json_value(config, "config")
    _check_json_value(metadata, "metadata")
    if not isinstance(state_dict, Mapping):
        raise CheckpointError(
            f"{directory}: state_dict must be a mapping, got {type(state_dict).__name__}"
        )

    # Serialise everything in memory first: a failure here leaves the old checkpoint intact.
    tensors = _prepare_tensors(state_dict, str(directory / WEIGHTS_FILE))
    blob = _serialize_tensors(tensors, {"format": "pt"}, str(directory / WEIGHTS_FILE))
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
                name: {"dtype": _dtype_name(t.dtype), "shape": list(t.shape)}
                for name, t in tensors.items()
            },
        },
    }
    text = json.dumps(document, indent=2, allow_nan=False, ensure_ascii=False) + "\n"

    if directory.exists() and not directory.is_dir():
        raise CheckpointError(f"checkpoint path {directory} exists and is not a directory")
    directory.mkdir(parents=True, exist_ok=True)
    (directory / CONFIG_FILE).unlink(missing_ok=True)
    atomic_write_bytes(directory / WEIGHTS_FILE, blob)
    atomic_write_bytes(directory / CONFIG_FILE, text.encode("utf-8"))
    return directory


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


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
    try:
        document = json.loads(
            _read_bytes(config_path).decode("utf-8"), parse_constant=_reject_constant
        )
    except (UnicodeDecodeError, ValueError) as err:
        raise CheckpointError(f"{config_path} is not valid JSON: {err}") from err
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
    weights = document["weights"]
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
    return document


def load_checkpoint(
    directory: str | os.PathLike[str],
    *,
    policy_type: str | None = None,
    device: str | torch.device = "cpu",
) -> tuple[dict[str, torch.Tensor], dict[str, Any], dict[str, Any]]:
    """Load a checkpoint written by :func:`save_checkpoint`: ``(state_dict, config, metadata)``.

    Validates, and raises :class:`CheckpointError` naming the file otherwise: the directory
    and both files exist; ``config.json`` is valid JSON of the right ``format`` and a
    supported ``format_version``; ``policy_type`` matches if given; the sha256 of
    ``model.safetensors`` is the one recorded; the file parses as safetensors; its tensor
    names, dtypes and shapes are those listed in ``config.json``. The weights are read once
    and that same buffer is hashed and parsed. Never unpickles. Tensors are in the saved
    order, on ``device``. To check them against a model use :func:`check_state_dict`.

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
    blob = _read_bytes(weights_path)
    recorded = document["weights"]["sha256"]
    actual = hashlib.sha256(blob).hexdigest()
    if actual != recorded:
        raise CheckpointError(
            f"{weights_path}: sha256 {actual} does not match {recorded} recorded in "
            f"{CONFIG_FILE}; the file was modified or is corrupted"
        )
    tensors = _deserialize_tensors(blob, weights_path)

    listed: dict[str, dict[str, Any]] = document["weights"]["tensors"]
    problems = []
    absent = [name for name in listed if name not in tensors]
    extra = [name for name in tensors if name not in listed]
    if absent:
        problems.append(f"listed in {CONFIG_FILE} but absent from the file: {_listing(absent)}")
    if extra:
        problems.append(f"in the file but not listed in {CONFIG_FILE}: {_listing(sorted(extra))}")
    for name, spec in listed.items():
        t = tensors.get(name)
        if t is None:
            continue
        if (_dtype_name(t.dtype), list(t.shape)) != (spec["dtype"], spec["shape"]):
            problems.append(
                f"{name}: {CONFIG_FILE} lists {spec['dtype']} {spec['shape']}, the file has "
                f"{_dtype_name(t.dtype)} {list(t.shape)}"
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
        problems.append(f"missing keys: {_listing(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_listing(unexpected)}")
    if mismatched:
        problems.append(f"shape mismatches: {_listing(mismatched)}")
    if problems:
        raise CheckpointError(f"{source} does not fit the model: " + "; ".join(problems))


# --------------------------------------------------------------------------------------------
# Training state
#
# The nested structure is encoded as JSON in which every object is a one-key tag, so that
# nothing a user stores can be mistaken for a tag:
#   None, bool, str, int (any size), finite float  -> themselves
#   list                                           -> list
#   tuple        -> {"tuple": [...]}
#   dict         -> {"dict": [[key, value], ...]}     (keys of any encodable type, in order)
#   nan/inf      -> {"float": "nan" | "inf" | "-inf"}
#   torch.Tensor -> {"tensor": name}                  (the tensor lives in the safetensors body)
#   np.ndarray   -> {"ndarray": [name, dtype.str, shape]}   (raw bytes as a uint8 tensor)
#   NumPy scalar -> {"numpy": [dtype.str, value]}


def _encode(
    value: Any, path: str, tensors: dict[str, Any], _open: frozenset[int] = frozenset()
) -> Any:
    """The tagged-JSON form of ``value``; its tensors (and arrays as bytes) go to ``tensors``."""
    import numpy as np
    import torch

    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, torch.Tensor):
        name = str(len(tensors))
        tensors[name] = value
        return {"tensor": name}
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject or value.dtype.fields is not None:
            raise CheckpointError(
                f"{path} is a NumPy array of dtype {value.dtype}, which cannot be stored"
            )
        name = str(len(tensors))
        raw = np.ascontiguousarray(value).tobytes()
        tensors[name] = (
            torch.frombuffer(bytearray(raw), dtype=torch.uint8)
            if raw
            else torch.zeros(0, dtype=torch.uint8)
        )
        return {"ndarray": [name, value.dtype.str, list(value.shape)]}
    if isinstance(value, np.generic):  # before int/float: np.float64 subclasses float
        if value.dtype.hasobject:
            raise CheckpointError(f"{path} is a NumPy object scalar, which cannot be stored")
        return {"numpy": [value.dtype.str, _encode(value.item(), path, tensors)]}
    if isinstance(value, int):
        return int(value)  # a plain int: an IntEnum would not come back as one anyway
    if isinstance(value, float):
        if math.isfinite(value):
            return float(value)
        return {"float": repr(float(value))}
    if isinstance(value, (tuple, list, Mapping)):
        if id(value) in _open:
            raise CheckpointError(f"{path} contains itself (a reference cycle)")
        _open = _open | {id(value)}
    if isinstance(value, tuple):
        return {"tuple": [_encode(v, f"{path}[{i}]", tensors, _open) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [_encode(v, f"{path}[{i}]", tensors, _open) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        items = []
        for k, v in value.items():
            if not (k is None or isinstance(k, (bool, str, int, float, tuple, np.generic))):
                raise CheckpointError(
                    f"{path} has a key of type {type(k).__name__}, which cannot be stored"
                )
            items.append(
                [_encode(k, path, tensors, _open), _encode(v, f"{path}[{k!r}]", tensors, _open)]
            )
        return {"dict": items}
    raise CheckpointError(
        f"{path} has type {type(value).__name__}, which cannot be stored in a training state; "
        "use tensors, NumPy arrays/scalars, dicts, lists, tuples, str, int, float, bool or None"
    )


def _decode(value: Any, tensors: Mapping[str, Any], used: set[str], source: Path) -> Any:
    import numpy as np

    def bad(why: str) -> CheckpointError:
        return CheckpointError(f"{source}: malformed training state: {why}")

    if value is None or isinstance(value, (bool, str, int, float)):
        return value
    if isinstance(value, list):
        return [_decode(v, tensors, used, source) for v in value]
    if not isinstance(value, dict) or len(value) != 1:
        raise bad(f"unexpected JSON value {value!r:.80}")
    ((tag, body),) = value.items()
    if tag == "tuple" and isinstance(body, list):
        return tuple(_decode(v, tensors, used, source) for v in body)
    if tag == "dict" and isinstance(body, list):
        out = {}
        for item in body:
            if not isinstance(item, list) or len(item) != 2:
                raise bad(f"dict item {item!r:.80} is not a [key, value] pair")
            key = _decode(item[0], tensors, used, source)
            try:
                out[key] = _decode(item[1], tensors, used, source)
            except TypeError as err:  # an unhashable key
                raise bad(f"dict key {key!r:.80} is not hashable") from err
        return out
    if tag == "float" and body in ("nan", "inf", "-inf"):
        return float(body)
    if tag == "tensor" and isinstance(body, str):
        if body not in tensors:
            raise bad(f"tensor {body!r} is referenced but not in the file")
        used.add(body)
        return tensors[body]
    if tag == "ndarray" and isinstance(body, list) and len(body) == 3:
        name, dtype, shape = body
        if name not in tensors:
            raise bad(f"array {name!r} is referenced but not in the file")
        used.add(name)
        try:
            dt = np.dtype(dtype)
            if dt.hasobject:
                raise TypeError("object arrays are not stored")
            raw = tensors[name].numpy().tobytes()
            return np.frombuffer(raw, dtype=dt).reshape(shape).copy()
        except (TypeError, ValueError) as err:
            raise bad(f"array {name!r}: {err}") from err
    if tag == "numpy" and isinstance(body, list) and len(body) == 2:
        try:
            dt = np.dtype(body[0])
            if dt.hasobject:
                raise TypeError("object scalars are not stored")
            return dt.type(_decode(body[1], tensors, used, source))
        except (TypeError, ValueError, OverflowError) as err:
            raise bad(f"NumPy scalar {body!r:.80}: {err}") from err
    raise bad(f"unknown tag {tag!r} with value {body!r:.80}")


def _data_section(blob: bytes) -> bytes:
    """The tensor bytes of a serialised safetensors buffer (everything after the header)."""
    return blob[8 + int.from_bytes(blob[:8], "little") :]


def save_training_state(
    path: str | os.PathLike[str],
    *,
    step: int,
    optimizer_state: Mapping[Any, Any],
    rng_state: Mapping[Any, Any],
    extra: Mapping[Any, Any] | None = None,
) -> Path:
    """Atomically write what resuming training needs to one safetensors file at ``path``.

    ``optimizer_state`` is ``optimizer.state_dict()``; ``rng_state`` holds RNG states, e.g.
    ``torch.get_rng_state()`` (a uint8 tensor) and ``np_rng.bit_generator.state`` (a dict of
    big ints, or ``uint32`` arrays for MT19937); ``extra`` anything else (scheduler state,
    best loss). Values may nest dicts (any hashable keys), lists, tuples, tensors, NumPy
    arrays and scalars, str, int, float (nan/inf too), bool and None; all of them come back
    with their types from :func:`load_training_state`, tensors bit for bit (on the CPU).
    Tensors are stored as safetensors tensors, the structure as JSON in the safetensors
    metadata header, together with the sha256 of the tensor bytes. No pickle.

    >>> import os, tempfile, torch
    >>> opt = torch.optim.AdamW(torch.nn.Linear(2, 1).parameters())
    >>> p = save_training_state(os.path.join(tempfile.mkdtemp(), "train.safetensors"), step=3,
    ...                         optimizer_state=opt.state_dict(),
    ...                         rng_state={"torch": torch.get_rng_state()})
    >>> state = load_training_state(p)
    >>> state["step"], sorted(state)
    (3, ['extra', 'optimizer_state', 'rng_state', 'step'])
    >>> opt.load_state_dict(state["optimizer_state"])
    """
    path = Path(path)
    if not isinstance(step, int) or isinstance(step, bool):
        raise CheckpointError(f"{path}: step must be an int, got {step!r}")
    for name, value in (("optimizer_state", optimizer_state), ("rng_state", rng_state)):
        if not isinstance(value, Mapping):
            raise CheckpointError(f"{path}: {name} must be a mapping, got {type(value).__name__}")
    if extra is not None and not isinstance(extra, Mapping):
        raise CheckpointError(
            f"{path}: extra must be a mapping or None, got {type(extra).__name__}"
        )
    raw_tensors: dict[str, Any] = {}
    structure = {
        "step": step,
        "optimizer_state": _encode(optimizer_state, "optimizer_state", raw_tensors),
        "rng_state": _encode(rng_state, "rng_state", raw_tensors),
        "extra": _encode({} if extra is None else extra, "extra", raw_tensors),
    }
    tensors = _prepare_tensors(raw_tensors, str(path))
    header = {
        "format": "pt",
        _TS_FORMAT_KEY: TRAINING_STATE_FORMAT,
        _TS_VERSION_KEY: str(TRAINING_STATE_FORMAT_VERSION),
        _TS_STATE_KEY: json.dumps(structure, allow_nan=False, separators=(",", ":")),
    }
    # The data section does not depend on the header, so hash it once and serialise again
    # with the hash in: a flipped byte in a tensor is then caught at load time.
    data = _data_section(_serialize_tensors(tensors, header, str(path)))
    header[_TS_SHA_KEY] = hashlib.sha256(data).hexdigest()
    return atomic_write_bytes(path, _serialize_tensors(tensors, header, str(path)))


def load_training_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a file written by :func:`save_training_state`.

    Returns ``{"step", "optimizer_state", "rng_state", "extra"}`` (``extra`` is ``{}`` when
    none was saved) with every value of the type it was saved with; tensors are on the CPU
    (``optimizer.load_state_dict`` moves its state to the parameters' device). Raises
    :class:`CheckpointError` naming the file if it is missing, not safetensors, not a
    training state, of an unsupported version, or corrupted. Never unpickles.

    >>> import os, tempfile, numpy as np
    >>> rng = np.random.default_rng(0)
    >>> p = save_training_state(os.path.join(tempfile.mkdtemp(), "t.safetensors"), step=0,
    ...                         optimizer_state={}, rng_state={"np": rng.bit_generator.state})
    >>> load_training_state(p)["rng_state"]["np"] == rng.bit_generator.state
    True
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"training state file {path} does not exist")
    blob = _read_bytes(path)
    tensors = _deserialize_tensors(blob, path)  # validates the header before we parse it
    header = json.loads(blob[8 : 8 + int.from_bytes(blob[:8], "little")])
    meta = header.get("__metadata__") or {}
    if meta.get(_TS_FORMAT_KEY) != TRAINING_STATE_FORMAT:
        raise CheckpointError(
            f"{path} is not a geoaac-gym training state: format is "
            f"{meta.get(_TS_FORMAT_KEY)!r}, expected {TRAINING_STATE_FORMAT!r}"
        )
    version = meta.get(_TS_VERSION_KEY)
    if version != str(TRAINING_STATE_FORMAT_VERSION):
        raise CheckpointError(
            f"{path}: training-state format_version {version!r} is not supported (supported: "
            f"{TRAINING_STATE_FORMAT_VERSION})"
        )
    recorded = meta.get(_TS_SHA_KEY)
    actual = hashlib.sha256(_data_section(blob)).hexdigest()
    if actual != recorded:
        raise CheckpointError(
            f"{path}: sha256 of the tensor data {actual} does not match {recorded!r} recorded "
            "in its header; the file was modified or is corrupted"
        )
    try:
        structure = json.loads(meta.get(_TS_STATE_KEY, ""), parse_constant=_reject_constant)
    except ValueError as err:
        raise CheckpointError(
            f"{path}: the training-state header is not valid JSON: {err}"
        ) from err
    if not isinstance(structure, dict) or set(structure) != {
        "step",
        "optimizer_state",
        "rng_state",
        "extra",
    }:
        raise CheckpointError(
            f"{path}: malformed training state: expected the keys step, optimizer_state, "
            "rng_state and extra"
        )
    used: set[str] = set()
    out = {key: _decode(structure[key], tensors, used, path) for key in structure}
    if not isinstance(out["step"], int) or isinstance(out["step"], bool):
        raise CheckpointError(f"{path}: malformed training state: step is {out['step']!r}")
    unused = sorted(set(tensors) - used)
    if unused:
        raise CheckpointError(
            f"{path}: malformed training state: tensors not referenced: {_listing(unused)}"
        )
    return {key: out[key] for key in ("step", "optimizer_state", "rng_state", "extra")}
