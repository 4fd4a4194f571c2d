"""The safe file primitives of policy checkpoints and training states.

Nothing here ever unpickles: tensors are written and read with :mod:`safetensors` (a JSON
header plus raw tensor bytes) and everything else with :mod:`json`, so loading a file from an
untrusted source can fail but cannot execute code. A checkpoint and a training state are both
a *pinned pair*: a safetensors file and a JSON document that records its sha256, written
tensors first and JSON last (:func:`write_pinned_pair`, atomic writes from
:mod:`geoaac_gym.utils.io_utils`), so an interrupted save never leaves a mix that loads. Every
problem with a file raises a :class:`CheckpointError` that names the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from geoaac_gym.utils.io_utils import atomic_write_bytes

if TYPE_CHECKING:  # torch is imported lazily so that importing this module stays cheap
    import torch

__all__ = [
    "CheckpointError",
    "deserialize_tensors",
    "dtype_name",
    "listing",
    "prepare_tensors",
    "read_bytes",
    "read_json",
    "read_pinned_tensors",
    "serialize_tensors",
    "to_json",
    "write_pinned_pair",
]

# At most this many names are listed per kind of problem; the rest are counted.
_MAX_LISTED = 20


class CheckpointError(ValueError):
    """A checkpoint or training-state file is missing, malformed or does not match.

    The message names the file and what is wrong with it.

    >>> try:
    ...     read_json(Path("/nonexistent/config.json"))
    ... except CheckpointError as err:
    ...     print(str(err).split(":")[0])
    could not read /nonexistent/config.json
    """


def to_json(
    value: Any, path: str, *, lenient: bool = False, _open: frozenset[int] = frozenset()
) -> Any:
    """``value`` as JSON (tuples as lists), or a :class:`CheckpointError` naming ``path``.

    Stricter than :func:`json.dumps` on purpose: non-str keys (silently turned into strings),
    NaN/inf (not JSON) and NumPy/torch values would not come back as they went in.
    ``lenient`` (training state) turns NumPy numbers and arrays into Python values (RNG
    states hold them) and keeps nan/inf, which Python's JSON reads back. ``_open`` holds the
    ids of the containers being visited, to report cycles.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    module = type(value).__module__.split(".")[0]
    if lenient and module == "numpy" and getattr(value, "dtype", None) is not None:
        if value.dtype.kind in "biuf":
            return value.tolist()
    if module in ("numpy", "torch"):
        # np.float64 subclasses float and would pass below; refuse every array library value
        # alike so that what is loaded is always what was saved.
        ndim = getattr(value, "ndim", None)
        how = "str(...)" if ndim is None else ".item()" if ndim == 0 else ".tolist()"
        raise CheckpointError(
            f"{path} is a {module}.{type(value).__name__}, which is not JSON; "
            f"convert it to a Python value first (e.g. with {how})"
        )
    if isinstance(value, (int, float)):
        if isinstance(value, float) and not (lenient or math.isfinite(value)):
            raise CheckpointError(
                f"{path} is {value!r}, which is not JSON; store None or a string instead"
            )
        return value
    if isinstance(value, (Mapping, list, tuple)):
        if id(value) in _open:
            raise CheckpointError(f"{path} contains itself (a reference cycle)")
        _open = _open | {id(value)}
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise CheckpointError(
                    f"{path} has the key {key!r} of type {type(key).__name__}; "
                    "JSON object keys must be str"
                )
            out[key] = to_json(item, f"{path}[{key!r}]", lenient=lenient, _open=_open)
        return out
    if isinstance(value, (list, tuple)):
        return [
            to_json(item, f"{path}[{i}]", lenient=lenient, _open=_open)
            for i, item in enumerate(value)
        ]
    raise CheckpointError(
        f"{path} has type {type(value).__name__}, which is not JSON; use dict (str keys), "
        "list, str, int, float, bool or None"
    )


def dtype_name(dtype: torch.dtype) -> str:
    """``torch.float32`` -> ``"float32"``."""
    return str(dtype).removeprefix("torch.")


def listing(names: list[str]) -> str:
    """A bounded, readable list of names for an error message."""
    shown = ", ".join(names[:_MAX_LISTED])
    if len(names) > _MAX_LISTED:
        shown += f", ... ({len(names) - _MAX_LISTED} more)"
    return shown


def prepare_tensors(tensors: Mapping[str, Any], what: str) -> dict[str, torch.Tensor]:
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


def serialize_tensors(
    tensors: dict[str, torch.Tensor], metadata: dict[str, str], what: str
) -> bytes:
    from safetensors.torch import save

    try:
        return save(tensors, metadata=metadata)
    except Exception as err:  # e.g. a dtype safetensors cannot store
        raise CheckpointError(
            f"{what}: safetensors could not serialise the tensors: {err}"
        ) from err


def deserialize_tensors(blob: bytes, source: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load

    try:
        return load(blob)
    except (SafetensorError, ValueError, TypeError, RuntimeError) as err:
        raise CheckpointError(
            f"{source} is not a valid safetensors file (truncated or not written by "
            f"safetensors?): {err}"
        ) from err


def read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as err:
        raise CheckpointError(f"could not read {path}: {err}") from err


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def read_json(path: Path, *, allow_nan: bool = False) -> Any:
    data = read_bytes(path)
    try:
        return json.loads(
            data.decode("utf-8"), parse_constant=None if allow_nan else _reject_constant
        )
    except (UnicodeDecodeError, ValueError) as err:
        raise CheckpointError(f"{path} is not valid JSON: {err}") from err


def read_pinned_tensors(path: Path, recorded: str, pinned_by: str) -> dict[str, torch.Tensor]:
    """The tensors of ``path`` if its sha256 is the one ``pinned_by`` recorded."""
    blob = read_bytes(path)
    actual = hashlib.sha256(blob).hexdigest()
    if actual != recorded:
        raise CheckpointError(
            f"{path}: sha256 {actual} does not match {recorded!s:.80} recorded in {pinned_by}; "
            "the file was modified or is corrupted"
        )
    return deserialize_tensors(blob, path)


def write_pinned_pair(
    directory: Path, blob: bytes, tensors_file: str, text: str, json_file: str
) -> None:
    """Replace a tensors file and the JSON file that pins it: the old JSON goes first, the
    tensors next and the new JSON last, so a crash leaves a directory reported incomplete."""
    if directory.exists() and not directory.is_dir():
        raise CheckpointError(f"checkpoint path {directory} exists and is not a directory")
    directory.mkdir(parents=True, exist_ok=True)
    (directory / json_file).unlink(missing_ok=True)
    atomic_write_bytes(directory / tensors_file, blob)
    atomic_write_bytes(directory / json_file, text.encode("utf-8"))
